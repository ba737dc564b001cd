"""Datasets the way D4RL built its tiers: behavior policies (saved SB3 / sb3-contrib / rl-zoo agents, an
untrained SAC policy, uniform actions, mixtures) run in a gymnasium env, written as a Minari dataset with
D4RL reference scores (see ``rcql-collect``)."""

from __future__ import annotations

import pickle
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rcql_sb3.data import check_dataset_id, dataset_path, is_local, minari_root, write_minari_dataset
from rcql_sb3.data.info import d4rl_reference_scores, episode_returns, normalized_score
from rcql_sb3.experiment.algos import OWN_ALGOS, detect_algo, get_algo_class, read_model_zip
from rcql_sb3.experiment.errors import UserError
from rcql_sb3.saved_zip import saved_space_shapes


def default_reference_scores(
    env_id: str, ref_min_score: float | None, ref_max_score: float | None, verbose: int = 1
) -> tuple[float | None, float | None]:
    """:return: the given reference scores, D4RL's for the env where one is missing (a note when none)."""
    if ref_min_score is None or ref_max_score is None:
        refs = d4rl_reference_scores(env_id)
        if refs is not None:
            ref_min_score = refs[0] if ref_min_score is None else ref_min_score
            ref_max_score = refs[1] if ref_max_score is None else ref_max_score
        elif verbose >= 1:
            print(f"note: no D4RL reference scores for {env_id}; give --ref-min-score/--ref-max-score")
    return ref_min_score, ref_max_score


def check_new_dataset(dataset_id: str, overwrite: bool) -> bool:
    """
    Check the id of a dataset to write, before anything is collected (:func:`rcql_sb3.data.check_dataset_id`).

    :return: whether the local root holds ``dataset_id`` already (an error unless ``overwrite``)
    """
    check_dataset_id(dataset_id)
    exists = is_local(dataset_id)
    if exists and not overwrite:
        raise UserError(f"dataset {dataset_id} already exists in {minari_root()}: pass --overwrite")
    return exists


def check_env_storable(env: gym.Env, env_id: str) -> None:
    """
    Fail before collecting for an env whose spec Minari cannot store (an ``entry_point`` that is a
    Python callable, not a ``"module:Class"`` string): gymnasium refuses to serialise it only when the
    dataset is written, after the whole collection or conversion.
    """
    if env.spec is None:
        return
    try:
        env.spec.to_json()
    except ValueError as e:
        raise UserError(
            f"Minari cannot store the spec of {env_id} ({e}): register the env with its entry_point as a "
            "'module:Class' string (gymnasium.register(id=..., entry_point='my_pkg.envs:MyEnv'))"
        ) from e


def write_new_dataset(
    dataset_id: str,
    episodes: Sequence[dict[str, np.ndarray]],
    env: gym.Env,
    ref_min_score: float | None,
    ref_max_score: float | None,
    replace: bool = False,
    compress: bool = False,
    **metadata: Any,
) -> dict[str, Any]:
    """
    Write episodes as a new Minari dataset in the local root and summarise it.

    :param replace: replace the dataset of the same id (it stays whole until the new one is written)
    :param compress: gzip its data file
    :param metadata: ``algorithm_name``, ``author`` (default: rcql-sb3 collect), ``author_email``,
        ``code_permalink`` and ``description``
    :return: ``dataset_id``, ``path``, ``n_steps``, ``n_episodes``, ``mean_return``, ``ref_min_score``,
        ``ref_max_score``, ``normalized_score`` (of the behavior data; None without reference scores)
    """
    metadata["author"] = metadata.get("author") or "rcql-sb3 collect"
    write_minari_dataset(
        dataset_id,
        episodes,
        env,
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        overwrite=replace,
        compress=compress,
        **metadata,
    )
    rewards = np.concatenate([ep["rewards"] for ep in episodes])
    ends = np.concatenate([ep["terminations"] | ep["truncations"] for ep in episodes])
    summary: dict[str, Any] = {
        "dataset_id": dataset_id,
        "path": str(dataset_path(dataset_id)),
        "n_steps": int(len(rewards)),
        "n_episodes": len(episodes),
        "mean_return": float(np.mean(episode_returns(rewards, ends))),
        "ref_min_score": ref_min_score,
        "ref_max_score": ref_max_score,
        "normalized_score": None,
    }
    if ref_min_score is not None and ref_max_score is not None:
        summary["normalized_score"] = normalized_score(summary["mean_return"], ref_min_score, ref_max_score)
    return summary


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
    # the env's spaces replace the zip's below: with other shapes, loading would fail on the networks'
    # weights in a torch traceback
    for kind, shape in saved_space_shapes(read_model_zip(path)).items():
        ours = getattr(env, f"{kind}_space").shape
        if shape is not None and shape != ours:
            env_id = env.spec.id if env.spec is not None else "the env"
            raise UserError(
                f"{path} acts in an {kind} space of shape {shape}, {env_id}'s has shape {ours}: use an "
                f"agent trained in {env_id}, or collect in the env the agent was trained in"
            )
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


def no_model_message(spec: str) -> str:
    """:return: the error for a behavior policy that is neither a model zip nor a named policy."""
    return f"no model at {spec}: give a saved SB3/sb3-contrib model zip, 'random' or 'uniform'"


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
        raise UserError(no_model_message(spec))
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
    author_email: str | None = None,
    code_permalink: str | None = None,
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
    :param author_email: metadata author e-mail
    :param code_permalink: metadata link to the code that made the data
    :param description: metadata description (default: generated from the policies)
    :param device: torch device for loaded models
    :param overwrite: replace an existing local dataset with the same id
    :param env_kwargs: keyword arguments for ``gym.make``
    :param compress: gzip the HDF5 file (smaller, a little slower to load)
    :param verbose: 0 silent, 1 progress lines
    :return: summary with ``dataset_id``, ``n_steps``, ``n_episodes``, ``mean_return``,
        ``normalized_score`` (of the behavior data), ``ref_min_score``, ``ref_max_score``, ``path``
    """
    policies = list(policies)
    n_steps = list(n_steps)
    if len(n_steps) == 1 and len(policies) > 1:
        total = n_steps[0]
        if total < len(policies):
            raise UserError(
                f"-n/--n-steps {total} is split over {len(policies)} policies: give at least one step each"
            )
        # the remainder goes to the first policies, so the steps add up to the total asked for
        share, rest = divmod(total, len(policies))
        n_steps = [share + (i < rest) for i in range(len(policies))]
    if len(n_steps) != len(policies):
        raise UserError(
            f"give one -n/--n-steps value or one per policy ({len(policies)}), not {len(n_steps)}"
        )
    if any(n <= 0 for n in n_steps):
        raise UserError("-n/--n-steps must be positive")
    algos = list(algos) if algos else [None] * len(policies)
    vecnorms = list(vecnorms) if vecnorms else [None] * len(policies)
    if len(algos) not in (1, len(policies)) or len(vecnorms) not in (1, len(policies)):
        raise UserError("give one --algo / --vecnorm value or one per policy")
    algos = algos * len(policies) if len(algos) == 1 else algos
    vecnorms = vecnorms * len(policies) if len(vecnorms) == 1 else vecnorms

    ref_min_score, ref_max_score = default_reference_scores(env_id, ref_min_score, ref_max_score, verbose)
    exists = check_new_dataset(dataset_id, overwrite)
    for spec in policies:  # here too, so that a mistyped path fails before torch is imported
        if spec not in ("random", "uniform") and not Path(spec).is_file():
            raise UserError(no_model_message(spec))
    try:
        env = gym.make(env_id, **(env_kwargs or {}))
    except gym.error.Error as e:
        raise UserError(f"cannot make env {env_id}: {e}") from e
    check_env_storable(env, env_id)
    if not isinstance(env.action_space, gym.spaces.Box):
        raise UserError(
            f"RCQL needs a continuous (Box) action space, so rcql-collect writes only those; "
            f"{env_id} has {env.action_space}"
        )
    from stable_baselines3.common.utils import set_random_seed  # imports torch

    set_random_seed(seed)  # stochastic policies sample with torch's global generator
    behavior = [
        make_behavior_policy(
            p, n, env, algo=a, vecnorm=v, deterministic=deterministic, seed=seed, device=device
        )
        for p, n, a, v in zip(policies, n_steps, algos, vecnorms, strict=True)
    ]
    episodes = collect_episodes(env, behavior, seed=seed, verbose=verbose)

    n_steps_total = sum(len(ep["rewards"]) for ep in episodes)
    mode = "deterministic" if deterministic else "stochastic"
    mixture = ", ".join(f"{p.name}: {p.n_steps}" for p in behavior)
    algorithm_name = " + ".join(sorted({p.algo for p in behavior}))
    metadata = dict(
        algorithm_name=f"{algorithm_name} ({mode} actions)",
        author=author,
        author_email=author_email,
        code_permalink=code_permalink,
        description=description
        or f"{env_id}, {n_steps_total} steps from [{mixture}]; actions {mode}; collected by rcql_sb3.collect",
    )
    summary = write_new_dataset(
        dataset_id, episodes, env, ref_min_score, ref_max_score, exists, compress, **metadata
    )
    env.close()
    return summary
