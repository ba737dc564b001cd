"""A replay buffer saved by SB3's ``save_replay_buffer`` (an online training run: D4RL's "replay" tier) as
a Minari dataset (``rcql-collect --from-replay-buffer``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rcql_sb3.experiment.collect import (
    check_env_storable,
    check_new_dataset,
    default_reference_scores,
    write_new_dataset,
)
from rcql_sb3.experiment.errors import UserError


def convert_replay_buffer(
    dataset_id: str,
    buffer_path: str | Path,
    env_id: str,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    max_episode_steps: int | None = None,
    overwrite: bool = False,
    compress: bool = False,
    verbose: int = 1,
) -> dict[str, Any]:
    """
    Write the transitions of a saved SB3 replay buffer as a Minari dataset in the local Minari root.

    Episodes are split at terminations and time-limit truncations (SB3's ``timeouts``); the episode still
    running when the buffer was saved is marked truncated; next observations are the stored ones; actions
    are mapped back to the env's units. See :func:`rcql_sb3.online_buffers.replay_buffer_episodes` for
    SB3's ``optimize_memory_usage`` layout, which does not keep the observation after an episode's end.

    :param dataset_id: Minari id of the new dataset, e.g. ``"mine/hopper/replay-v0"``
    :param buffer_path: the pickle written by ``model.save_replay_buffer``
    :param env_id: the env the buffer was collected in (its spaces must be the buffer's)
    :param ref_min_score: random-policy return (default: D4RL's for the env)
    :param ref_max_score: expert return (default: D4RL's for the env)
    :param author: metadata author
    :param author_email: metadata author e-mail
    :param code_permalink: metadata link to the code that made the data (the training script)
    :param description: metadata description (default: generated)
    :param max_episode_steps: the time limit, to tell truncations from terminations in buffers saved with
        ``handle_timeout_termination=False`` (default: the env's)
    :param overwrite: replace an existing local dataset with the same id
    :param compress: gzip the HDF5 file
    :param verbose: 0 silent, 1 notes
    :return: summary with ``dataset_id``, ``path``, ``n_steps``, ``n_episodes``, ``mean_return``,
        ``normalized_score``, ``ref_min_score``, ``ref_max_score``, ``n_dropped``, ``n_placeholder_obs``,
        ``n_inferred_truncations``, ``n_cut`` (episodes cut where the env was reset without an end)
    """
    path = Path(buffer_path)
    if not path.is_file():
        raise UserError(
            f"no replay buffer at {buffer_path}: give the .pkl written by model.save_replay_buffer"
        )
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise UserError(f"cannot make env {env_id}: {e}") from e
    # SB3 imports torch (seconds): after the checks above, which are the commonest mistakes
    from stable_baselines3.common.buffers import BaseBuffer
    from stable_baselines3.common.save_util import load_from_pkl

    from rcql_sb3.online_buffers import replay_buffer_episodes

    try:
        check_env_storable(env, env_id)
        try:
            buffer = load_from_pkl(path)
        except Exception as e:  # a truncated file or another pickle: say which file, not a traceback
            raise UserError(f"cannot read {buffer_path} as a pickled SB3 replay buffer: {e}") from e
        if not isinstance(buffer, BaseBuffer):
            raise UserError(
                f"{buffer_path} holds a {type(buffer).__name__}, not an SB3 replay buffer: give the .pkl "
                "written by model.save_replay_buffer"
            )
        for kind in ("observation", "action"):
            buffer_space, env_space = getattr(buffer, f"{kind}_space", None), getattr(env, f"{kind}_space")
            if buffer_space is None or getattr(buffer_space, "shape", None) != env_space.shape:
                raise UserError(
                    f"the replay buffer's {kind} space {buffer_space} does not match {env_id}'s {env_space}: "
                    "give the env the buffer was collected in with --env"
                )
        buffer_space, env_space = buffer.action_space, env.action_space
        boxes = isinstance(buffer_space, gym.spaces.Box) and isinstance(env_space, gym.spaces.Box)
        # the buffer holds SAC's actions scaled to [-1, 1]: other bounds would unscale them wrongly
        if boxes and not (
            np.array_equal(buffer_space.low, env_space.low)
            and np.array_equal(buffer_space.high, env_space.high)
        ):
            raise UserError(
                f"the replay buffer's action bounds {buffer_space} differ from {env_id}'s {env_space}: "
                "give the env the buffer was collected in with --env"
            )
        if max_episode_steps is None and env.spec is not None:
            max_episode_steps = env.spec.max_episode_steps
        try:
            converted = replay_buffer_episodes(
                buffer, action_space=env.action_space, max_episode_steps=max_episode_steps
            )
        except (TypeError, ValueError) as e:
            raise UserError(f"{buffer_path}: {e}") from e
        if not converted.episodes:
            raise UserError(f"{buffer_path} holds no complete transition to write")

        ref_min_score, ref_max_score = default_reference_scores(env_id, ref_min_score, ref_max_score, verbose)
        exists = check_new_dataset(dataset_id, overwrite)
        episodes = converted.episodes
        layout = "optimize_memory_usage" if buffer.optimize_memory_usage else "standard"
        notes = []
        if converted.n_dropped:
            notes.append(f"{converted.n_dropped} truncated episode ends without a next observation dropped")
        if converted.n_placeholder_obs:
            notes.append(
                f"{converted.n_placeholder_obs} terminated episodes end on a copy of their last observation"
            )
        if converted.n_cut:
            notes.append(
                f"{converted.n_cut} episodes cut (truncated) where the env was reset without an episode end"
            )
        if converted.n_inferred_truncations:
            notes.append(
                f"{converted.n_inferred_truncations} truncations inferred from the time limit "
                f"({max_episode_steps} steps)"
            )
        if verbose >= 1:
            for note in notes:
                print(f"note: {note} ({layout} layout)")
        metadata = dict(
            algorithm_name=f"SB3 replay buffer ({path.name})",
            author=author,
            author_email=author_email,
            code_permalink=code_permalink,
            description=description
            or (
                f"{env_id}, {converted.n_transitions} transitions in {len(episodes)} episodes from the SB3 "
                f"replay buffer {path.name} ({layout} layout{'; ' if notes else ''}{'; '.join(notes)}); "
                "converted by rcql_sb3.collect --from-replay-buffer"
            ),
        )
        summary = write_new_dataset(
            dataset_id, episodes, env, ref_min_score, ref_max_score, exists, compress, **metadata
        )
    finally:
        env.close()
    summary.update(
        n_steps=converted.n_transitions,
        n_dropped=converted.n_dropped,
        n_placeholder_obs=converted.n_placeholder_obs,
        n_inferred_truncations=converted.n_inferred_truncations,
        n_cut=converted.n_cut,
    )
    return summary
