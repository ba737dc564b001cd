"""``python -m rcql_sb3.collect``: build a Minari dataset the way D4RL built its tiers.

Runs one or more behavior policies in a gymnasium env and writes the transitions as a Minari dataset
(through ``rcql_sb3.data.write_minari_dataset``), with D4RL reference scores in its metadata:

- a saved SB3 / sb3-contrib model zip, rl-zoo agents included (their zips pickle old ``gym`` spaces,
  which are replaced by the env's; ``VecNormalize`` statistics are applied to the observations the
  policy sees, while the dataset keeps raw observations),
- ``random``: D4RL's random tier, actions sampled from a randomly initialised (untrained) SB3 SAC
  policy (``SAC("MlpPolicy", env, seed=seed)``: 2x256, tanh-Gaussian), so they are state-dependent
  and broader than uniform,
- ``uniform``: uniform random actions (the behavior density is then the uniform one, ρ, everywhere),
- a mixture: several policies, one after the other, each for its own number of steps (D4RL's
  medium-expert is medium + expert).

Actions are sampled from the policy (D4RL's way) unless ``--deterministic``.

``--from-replay-buffer buffer.pkl`` instead turns a replay buffer saved by SB3's ``save_replay_buffer``
(an online training run: D4RL's "replay" tier) into a Minari dataset; see :func:`convert_replay_buffer`.

Example (the dataset shipped with the package)::

    python -m rcql_sb3.collect --env Hopper-v5 --policy sac-Hopper.zip -n 30000 \\
        --dataset-id rcql/hopper/medium-v0
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rcql_sb3.cli.common import (
    OWN_ALGOS,
    CLIError,
    OneLineArgumentParser,
    detect_algo,
    get_algo_class,
    run_cli,
)
from rcql_sb3.evaluation import d4rl_reference_scores, episode_returns, normalized_score


def load_agent(path: str | Path, env: gym.Env, algo: str | None = None, device: str = "cpu") -> Any:
    """
    Load an SB3 / sb3-contrib / rl-zoo model zip for acting in ``env``.

    rl-zoo zips pickle old ``gym`` spaces and schedules that do not unpickle with gymnasium; the
    env's spaces and constant schedules are passed instead (they are only needed for training).

    :param path: model zip
    :param env: the env the dataset is collected in (its spaces must match the model's)
    :param algo: algorithm name; detected from the zip when None
    :param device: torch device
    :return: the loaded model
    """
    algo = algo or detect_algo(path)
    custom_objects = {
        "observation_space": env.observation_space,
        "action_space": env.action_space,
        "lr_schedule": lambda _: 0.0,
        "learning_rate": 0.0,
        "clip_range": lambda _: 0.0,
        "exploration_schedule": lambda _: 0.0,
    }
    algo_class = get_algo_class(algo)
    if algo in OWN_ALGOS:
        return algo_class.load(path, env=env, device=device)
    return algo_class.load(path, device=device, custom_objects=custom_objects)


def load_vecnormalize(path: str | Path) -> Any:
    """
    Unpickle a ``VecNormalize`` (e.g. rl-zoo's ``vecnormalize.pkl``) to normalise observations with it.

    :param path: the pickle
    :return: the ``VecNormalize`` object (without a venv; only ``normalize_obs`` is used)
    """
    # rl-zoo pickles reference `gym.spaces...`: resolve those names to gymnasium while unpickling
    aliases = {
        "gym" + name[len("gymnasium") :]: module
        for name, module in list(sys.modules.items())
        if name == "gymnasium" or name.startswith("gymnasium.")
    }
    added = [name for name in aliases if name not in sys.modules]
    sys.modules.update({name: aliases[name] for name in added})
    try:
        with open(path, "rb") as f:
            vec_normalize = pickle.load(f)
    finally:
        for name in added:
            sys.modules.pop(name, None)
    vec_normalize.training = False
    return vec_normalize


def find_vecnormalize(model_path: str | Path) -> Path | None:
    """
    The ``VecNormalize`` statistics saved beside a model, in the layouts in use:
    ``<name>.vecnorm.pkl`` next to ``<name>.zip``, or rl-zoo's ``<run>/<env>/vecnormalize.pkl``.

    :param model_path: model zip
    :return: the pickle's path, or None
    """
    model_path = Path(model_path)
    candidates = [model_path.with_suffix(".vecnorm.pkl"), model_path.parent / "vecnormalize.pkl"]
    candidates += sorted(model_path.parent.glob("*/vecnormalize.pkl"))
    return next((c for c in candidates if c.is_file()), None)


@dataclass
class BehaviorPolicy:
    """
    One behavior policy of a collection run.

    :param name: label for the metadata (``random``, ``uniform`` or the model file's name)
    :param n_steps: env steps to collect with it
    :param act: ``act(obs, episode_start) -> action`` for one raw observation
    :param algo: its algorithm name (``random``: an untrained SAC policy; ``uniform``: uniform actions)
    """

    name: str
    n_steps: int
    act: Callable[[np.ndarray, bool], np.ndarray]
    algo: str = "random"


def make_behavior_policy(
    spec: str,
    n_steps: int,
    env: gym.Env,
    algo: str | None = None,
    vecnorm: str | None = None,
    deterministic: bool = False,
    seed: int = 0,
    device: str = "cpu",
) -> BehaviorPolicy:
    """
    :param spec: ``random`` (an untrained SAC policy, sampled), ``uniform`` or a model zip path
    :param n_steps: env steps to collect with this policy
    :param env: the collection env
    :param algo: algorithm of the model (detected when None)
    :param vecnorm: VecNormalize pickle (looked for beside the model when None; ``none`` disables)
    :param deterministic: use the policy's deterministic action instead of sampling
    :param seed: seed of the random policy's initialisation, of uniform actions
    :param device: torch device for the model
    :return: the behavior policy
    """
    if spec == "uniform":
        space = env.action_space
        space.seed(seed)
        return BehaviorPolicy("uniform", n_steps, lambda obs, start: space.sample(), algo="uniform")
    if spec == "random":
        from stable_baselines3 import SAC

        # D4RL's random tier: the policy of a SAC agent before any training; buffer_size=1 because
        # it is never trained (its 1M-transition buffer would only take memory)
        untrained = SAC("MlpPolicy", env, buffer_size=1, seed=seed, device=device)
        return BehaviorPolicy(
            "random", n_steps, lambda obs, start: untrained.predict(obs, deterministic=deterministic)[0]
        )
    path = Path(spec)
    if not path.is_file():
        raise CLIError(f"no model at {spec}: give a saved SB3/sb3-contrib model zip, 'random' or 'uniform'")
    model = load_agent(path, env, algo=algo, device=device)
    algo = algo or detect_algo(path)
    vecnorm_path = None if vecnorm == "none" else (Path(vecnorm) if vecnorm else find_vecnormalize(path))
    normalizer = load_vecnormalize(vecnorm_path) if vecnorm_path is not None else None
    state: list[Any] = [None]  # recurrent policies (RecurrentPPO) carry a hidden state

    def act(obs: np.ndarray, episode_start: bool) -> np.ndarray:
        policy_obs = obs if normalizer is None else normalizer.normalize_obs(obs[None])[0]
        action, state[0] = model.predict(
            policy_obs, state=state[0], episode_start=np.array([episode_start]), deterministic=deterministic
        )
        return action

    return BehaviorPolicy(path.name, n_steps, act, algo=algo)


def collect_episodes(
    env: gym.Env, policies: Sequence[BehaviorPolicy], seed: int = 0, verbose: int = 1
) -> list[dict[str, np.ndarray]]:
    """
    Run each policy for its number of steps; an episode still running when a policy's steps are
    used up is cut there and marked truncated (it is not a real ending: bootstrap through it).

    :param env: the collection env (with its time limit)
    :param policies: behavior policies, run one after the other
    :param seed: seed of the first ``reset``; later resets continue the env's RNG
    :param verbose: print one line per policy
    :return: episodes as dicts of ``observations`` (T+1, obs_dim), ``actions`` (T, act_dim),
        ``rewards``, ``terminations``, ``truncations`` (T,)
    """
    episodes: list[dict[str, np.ndarray]] = []
    first_reset = True
    for policy in policies:
        start = time.perf_counter()
        steps = 0
        n_before = len(episodes)
        while steps < policy.n_steps:
            obs, _ = env.reset(seed=seed if first_reset else None)
            first_reset = False
            observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
            done = False
            while not done and steps < policy.n_steps:
                action = np.asarray(policy.act(obs, len(actions) == 0), dtype=np.float32)
                obs, reward, terminated, truncated, _ = env.step(action)
                steps += 1
                cut = steps >= policy.n_steps
                observations.append(obs)
                actions.append(action)
                rewards.append(reward)
                terminations.append(terminated)
                truncations.append(truncated or (cut and not terminated))
                done = terminated or truncated
            episodes.append(
                {
                    "observations": np.asarray(observations),
                    "actions": np.asarray(actions, dtype=np.float32),
                    "rewards": np.asarray(rewards, dtype=np.float64),
                    "terminations": np.asarray(terminations, dtype=bool),
                    "truncations": np.asarray(truncations, dtype=bool),
                }
            )
        if verbose >= 1:
            returns = [float(ep["rewards"].sum()) for ep in episodes[n_before:]]
            print(
                f"{policy.name}: {steps} steps, {len(returns)} episodes, mean return {np.mean(returns):.1f} "
                f"({time.perf_counter() - start:.0f} s)"
            )
    return episodes


def collect_dataset(
    dataset_id: str,
    env_id: str,
    policies: Sequence[str] = ("random",),
    n_steps: Sequence[int] = (1000,),
    algos: Sequence[str | None] | None = None,
    vecnorms: Sequence[str | None] | None = None,
    deterministic: bool = False,
    seed: int = 0,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    author: str | None = None,
    description: str | None = None,
    device: str = "cpu",
    overwrite: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    compress: bool = False,
    verbose: int = 1,
) -> dict[str, Any]:
    """
    Collect a dataset and write it to the local Minari root (``MINARI_DATASETS_PATH``).

    :param dataset_id: Minari id of the new dataset, e.g. ``"mine/hopper/medium-v0"``
    :param env_id: gymnasium env id, e.g. ``"Hopper-v5"``
    :param policies: behavior policies, run in order: ``random`` or model zip paths
    :param n_steps: steps per policy (one value: split evenly over the policies)
    :param algos: algorithm per policy (None entries: detected from the zip)
    :param vecnorms: VecNormalize pickle per policy (None: looked for beside the zip; ``none``: off)
    :param deterministic: deterministic actions instead of sampling
    :param seed: seed of the env, of random actions and of the policies' action sampling
    :param ref_min_score: return of a random policy for normalized scores (default: D4RL's for the env)
    :param ref_max_score: return of an expert policy (default: D4RL's for the env)
    :param author: metadata author
    :param description: metadata description (default: generated from the policies)
    :param device: torch device for loaded models
    :param overwrite: replace an existing local dataset with the same id
    :param env_kwargs: keyword arguments for ``gym.make``
    :param compress: gzip the HDF5 file (smaller, a little slower to load)
    :param verbose: 0 silent, 1 progress lines
    :return: summary with ``dataset_id``, ``n_steps``, ``n_episodes``, ``mean_return``,
        ``normalized_score`` (of the behavior data), ``ref_min_score``, ``ref_max_score``, ``path``
    """
    from minari.storage import get_dataset_path

    from rcql_sb3.data import write_minari_dataset

    policies = list(policies)
    n_steps = list(n_steps)
    if len(n_steps) == 1 and len(policies) > 1:
        n_steps = [n_steps[0] // len(policies)] * len(policies)
    if len(n_steps) != len(policies):
        raise CLIError(f"give one -n/--n-steps value or one per policy ({len(policies)}), not {len(n_steps)}")
    if any(n <= 0 for n in n_steps):
        raise CLIError("-n/--n-steps must be positive")
    algos = list(algos) if algos else [None] * len(policies)
    vecnorms = list(vecnorms) if vecnorms else [None] * len(policies)
    if len(algos) not in (1, len(policies)) or len(vecnorms) not in (1, len(policies)):
        raise CLIError("give one --algo / --vecnorm value or one per policy")
    algos = algos * len(policies) if len(algos) == 1 else algos
    vecnorms = vecnorms * len(policies) if len(vecnorms) == 1 else vecnorms

    if ref_min_score is None or ref_max_score is None:
        refs = d4rl_reference_scores(env_id)
        if refs is not None:
            ref_min_score = refs[0] if ref_min_score is None else ref_min_score
            ref_max_score = refs[1] if ref_max_score is None else ref_max_score
        elif verbose >= 1:
            print(f"note: no D4RL reference scores for {env_id}; give --ref-min-score/--ref-max-score")
    exists = (get_dataset_path(dataset_id) / "data").exists()
    if exists and not overwrite:
        raise CLIError(f"dataset {dataset_id} already exists in {get_dataset_path()}: pass --overwrite")

    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(seed)  # stochastic policies sample with torch's global generator
    try:
        env = gym.make(env_id, **(env_kwargs or {}))
    except gym.error.Error as e:
        raise CLIError(f"cannot make env {env_id}: {e}") from e
    if not isinstance(env.action_space, gym.spaces.Box):
        raise CLIError(
            f"RCQL needs a continuous (Box) action space, so rcql-collect writes only those; "
            f"{env_id} has {env.action_space}"
        )
    behavior = [
        make_behavior_policy(
            p, n, env, algo=a, vecnorm=v, deterministic=deterministic, seed=seed, device=device
        )
        for p, n, a, v in zip(policies, n_steps, algos, vecnorms, strict=True)
    ]
    episodes = collect_episodes(env, behavior, seed=seed, verbose=verbose)

    rewards = np.concatenate([ep["rewards"] for ep in episodes])
    ends = np.concatenate([ep["terminations"] | ep["truncations"] for ep in episodes])
    returns = episode_returns(rewards, ends)
    mode = "deterministic" if deterministic else "stochastic"
    mixture = ", ".join(f"{p.name}: {p.n_steps}" for p in behavior)
    algorithm_name = " + ".join(sorted({p.algo for p in behavior}))
    if exists:  # only now: a collection that fails keeps the old dataset
        import shutil

        shutil.rmtree(get_dataset_path(dataset_id))
    write_minari_dataset(
        dataset_id,
        episodes,
        env,
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        algorithm_name=f"{algorithm_name} ({mode} actions)",
        author=author or "rcql-sb3 collect",
        description=description
        or f"{env_id}, {len(rewards)} steps from [{mixture}]; actions {mode}; collected by rcql_sb3.collect",
    )
    env.close()
    if compress:
        compress_minari_dataset(get_dataset_path(dataset_id))
    summary: dict[str, Any] = {
        "dataset_id": dataset_id,
        "path": str(get_dataset_path(dataset_id)),
        "n_steps": int(len(rewards)),
        "n_episodes": len(episodes),
        "mean_return": float(np.mean(returns)),
        "ref_min_score": ref_min_score,
        "ref_max_score": ref_max_score,
        "normalized_score": None,
    }
    if ref_min_score is not None and ref_max_score is not None:
        summary["normalized_score"] = normalized_score(summary["mean_return"], ref_min_score, ref_max_score)
    return summary


def convert_replay_buffer(
    dataset_id: str,
    buffer_path: str | Path,
    env_id: str,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    author: str | None = None,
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
    :param description: metadata description (default: generated)
    :param max_episode_steps: the time limit, to tell truncations from terminations in buffers saved with
        ``handle_timeout_termination=False`` (default: the env's)
    :param overwrite: replace an existing local dataset with the same id
    :param compress: gzip the HDF5 file
    :param verbose: 0 silent, 1 notes
    :return: summary with ``dataset_id``, ``path``, ``n_steps``, ``n_episodes``, ``mean_return``,
        ``normalized_score``, ``ref_min_score``, ``ref_max_score``, ``n_dropped``, ``n_placeholder_obs``,
        ``n_inferred_truncations``
    """
    from minari.storage import get_dataset_path
    from stable_baselines3.common.save_util import load_from_pkl

    from rcql_sb3.data import write_minari_dataset
    from rcql_sb3.online_buffers import replay_buffer_episodes

    path = Path(buffer_path)
    if not path.is_file():
        raise CLIError(
            f"no replay buffer at {buffer_path}: give the .pkl written by model.save_replay_buffer"
        )
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise CLIError(f"cannot make env {env_id}: {e}") from e
    try:
        try:
            buffer = load_from_pkl(path)
        except Exception as e:  # a truncated file or another pickle: say which file, not a traceback
            raise CLIError(f"cannot read {buffer_path} as a pickled SB3 replay buffer: {e}") from e
        for kind in ("observation", "action"):
            buffer_space, env_space = getattr(buffer, f"{kind}_space", None), getattr(env, f"{kind}_space")
            if buffer_space is None or getattr(buffer_space, "shape", None) != env_space.shape:
                raise CLIError(
                    f"the replay buffer's {kind} space {buffer_space} does not match {env_id}'s {env_space}: "
                    "give the env the buffer was collected in with --env"
                )
        if max_episode_steps is None and env.spec is not None:
            max_episode_steps = env.spec.max_episode_steps
        try:
            converted = replay_buffer_episodes(
                buffer, action_space=env.action_space, max_episode_steps=max_episode_steps
            )
        except (TypeError, ValueError) as e:
            raise CLIError(f"{buffer_path}: {e}") from e
        if not converted.episodes:
            raise CLIError(f"{buffer_path} holds no complete transition to write")

        if ref_min_score is None or ref_max_score is None:
            refs = d4rl_reference_scores(env_id)
            if refs is not None:
                ref_min_score = refs[0] if ref_min_score is None else ref_min_score
                ref_max_score = refs[1] if ref_max_score is None else ref_max_score
            elif verbose >= 1:
                print(f"note: no D4RL reference scores for {env_id}; give --ref-min-score/--ref-max-score")
        if (get_dataset_path(dataset_id) / "data").exists():
            if not overwrite:
                raise CLIError(
                    f"dataset {dataset_id} already exists in {get_dataset_path()}: pass --overwrite"
                )
            import shutil

            shutil.rmtree(get_dataset_path(dataset_id))
        episodes = converted.episodes
        layout = "optimize_memory_usage" if buffer.optimize_memory_usage else "standard"
        notes = []
        if converted.n_dropped:
            notes.append(f"{converted.n_dropped} truncated episode ends without a next observation dropped")
        if converted.n_placeholder_obs:
            notes.append(
                f"{converted.n_placeholder_obs} terminated episodes end on a copy of their last observation"
            )
        if converted.n_inferred_truncations:
            notes.append(
                f"{converted.n_inferred_truncations} truncations inferred from the time limit "
                f"({max_episode_steps} steps)"
            )
        if verbose >= 1:
            for note in notes:
                print(f"note: {note} ({layout} layout)")
        write_minari_dataset(
            dataset_id,
            episodes,
            env,
            ref_min_score=ref_min_score,
            ref_max_score=ref_max_score,
            algorithm_name=f"SB3 replay buffer ({path.name})",
            author=author or "rcql-sb3 collect",
            description=description
            or (
                f"{env_id}, {converted.n_transitions} transitions in {len(episodes)} episodes from the SB3 "
                f"replay buffer {path.name} ({layout} layout{'; ' if notes else ''}{'; '.join(notes)}); "
                "converted by rcql_sb3.collect --from-replay-buffer"
            ),
        )
    finally:
        env.close()
    if compress:
        compress_minari_dataset(get_dataset_path(dataset_id))
    rewards = np.concatenate([ep["rewards"] for ep in episodes])
    ends = np.concatenate([ep["terminations"] | ep["truncations"] for ep in episodes])
    summary: dict[str, Any] = {
        "dataset_id": dataset_id,
        "path": str(get_dataset_path(dataset_id)),
        "n_steps": converted.n_transitions,
        "n_episodes": len(episodes),
        "mean_return": float(np.mean(episode_returns(rewards, ends))),
        "ref_min_score": ref_min_score,
        "ref_max_score": ref_max_score,
        "normalized_score": None,
        "n_dropped": converted.n_dropped,
        "n_placeholder_obs": converted.n_placeholder_obs,
        "n_inferred_truncations": converted.n_inferred_truncations,
    }
    if ref_min_score is not None and ref_max_score is not None:
        summary["normalized_score"] = normalized_score(summary["mean_return"], ref_min_score, ref_max_score)
    return summary


def compress_minari_dataset(dataset_path: str | Path, level: int = 9) -> int:
    """
    Rewrite a Minari dataset's ``main_data.hdf5`` with gzip (and byte shuffling, which helps floats);
    Minari reads it unchanged. Used for the dataset shipped inside the package.

    :param dataset_path: the dataset folder (``<root>/<id>``, holding ``data/``)
    :param level: gzip level 1-9
    :return: the new file size in bytes
    """
    import h5py

    data_dir = Path(dataset_path) / "data"
    source = data_dir / "main_data.hdf5"
    tmp = data_dir / "main_data.hdf5.tmp"

    def copy_group(src: Any, dst: Any) -> None:
        dst.attrs.update(src.attrs)
        for name, item in src.items():
            if isinstance(item, h5py.Group):
                copy_group(item, dst.create_group(name))
            elif item.shape == ():  # scalars cannot be chunked or compressed
                dst.create_dataset(name, data=item[()])
                dst[name].attrs.update(item.attrs)
            else:
                dst.create_dataset(
                    name, data=item[()], compression="gzip", compression_opts=level, shuffle=True
                )
                dst[name].attrs.update(item.attrs)

    with h5py.File(source, "r") as src, h5py.File(tmp, "w") as dst:
        copy_group(src, dst)
    tmp.replace(source)
    size = source.stat().st_size
    meta_path = data_dir / "metadata.json"
    metadata = json.loads(meta_path.read_text())
    metadata["dataset_size"] = round(size / 1e6, 1)  # Minari records MB
    meta_path.write_text(json.dumps(metadata))
    return size


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="rcql-collect",
        description="Create a Minari dataset D4RL-style from saved SB3/sb3-contrib/rl-zoo agents "
        "or random actions, or from a saved SB3 replay buffer (--from-replay-buffer).",
    )
    parser.add_argument("--env", required=True, help="gymnasium env id, e.g. Hopper-v5")
    parser.add_argument(
        "--dataset-id", required=True, help="id of the new Minari dataset, e.g. mine/hopper/medium-v0"
    )
    parser.add_argument(
        "--policy",
        nargs="+",
        default=None,
        help="behavior policies, run one after the other (a mixture): model zip paths, 'random' "
        "(an untrained SAC policy, D4RL's random tier) or 'uniform' (uniform random actions); "
        "default: random",
    )
    parser.add_argument(
        "-n",
        "--n-steps",
        type=int,
        nargs="+",
        default=None,
        help="steps per policy, or one total split evenly (default: 100000)",
    )
    parser.add_argument(
        "--from-replay-buffer",
        default=None,
        metavar="PKL",
        help="convert a replay buffer saved by SB3's save_replay_buffer instead of running policies",
    )
    parser.add_argument(
        "--max-episode-steps",
        type=int,
        default=None,
        help="with --from-replay-buffer: the time limit, for buffers without timeouts (default: the env's)",
    )
    parser.add_argument(
        "--algo", nargs="+", default=None, help="algorithm per policy (default: read from the zip)"
    )
    parser.add_argument(
        "--vecnorm",
        nargs="+",
        default=None,
        help="VecNormalize pickle per policy (default: <model>.vecnorm.pkl or rl-zoo's vecnormalize.pkl "
        "beside the zip; 'none' to disable)",
    )
    parser.add_argument(
        "--deterministic", action="store_true", help="deterministic actions (default: sampled)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ref-min-score", type=float, default=None, help="random return (default: D4RL's)")
    parser.add_argument("--ref-max-score", type=float, default=None, help="expert return (default: D4RL's)")
    parser.add_argument("--author", default=None)
    parser.add_argument("--description", default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset with this id")
    parser.add_argument("--compress", action="store_true", help="gzip the dataset's HDF5 file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-collect`` / ``python -m rcql_sb3.collect``."""
    parser = build_parser()

    def run(args: argparse.Namespace) -> int:
        if args.from_replay_buffer is not None:
            return run_conversion(args)
        if args.max_episode_steps is not None:
            raise CLIError("--max-episode-steps applies to --from-replay-buffer only")
        summary = collect_dataset(
            args.dataset_id,
            args.env,
            policies=args.policy or ["random"],
            n_steps=args.n_steps or [100_000],
            algos=args.algo,
            vecnorms=args.vecnorm,
            deterministic=args.deterministic,
            seed=args.seed,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            author=args.author,
            description=args.description,
            device=args.device,
            overwrite=args.overwrite,
            compress=args.compress,
        )
        score = summary["normalized_score"]
        score_text = "" if score is None else f", normalized score {score:.1f}"
        print(
            f"wrote {summary['dataset_id']} to {summary['path']}: {summary['n_steps']} steps, "
            f"{summary['n_episodes']} episodes, mean return {summary['mean_return']:.1f}{score_text}"
        )
        return 0

    def run_conversion(args: argparse.Namespace) -> int:
        given = [
            flag
            for flag, value in (
                ("--policy", args.policy),
                ("-n/--n-steps", args.n_steps),
                ("--algo", args.algo),
                ("--vecnorm", args.vecnorm),
                ("--deterministic", args.deterministic),
            )
            if value
        ]
        if given:
            raise CLIError(f"--from-replay-buffer converts a saved buffer: {', '.join(given)} do not apply")
        summary = convert_replay_buffer(
            args.dataset_id,
            args.from_replay_buffer,
            args.env,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            author=args.author,
            description=args.description,
            max_episode_steps=args.max_episode_steps,
            overwrite=args.overwrite,
            compress=args.compress,
        )
        score = summary["normalized_score"]
        score_text = "" if score is None else f", normalized score {score:.1f}"
        print(
            f"wrote {summary['dataset_id']} to {summary['path']}: {summary['n_steps']} steps, "
            f"{summary['n_episodes']} episodes, mean return {summary['mean_return']:.1f}{score_text}"
        )
        return 0

    return run_cli(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
