"""``python -m rcql_sb3.evaluate`` / ``rcql-evaluate``: run a saved model and print its normalized score.

The model is given by path (``--model PATH.zip``) or, as in rl-zoo's ``enjoy.py``, by
``-f LOG_FOLDER --algo ALGO --dataset ID [--exp-id N] [--load-best | --load-checkpoint STEPS |
--load-last-checkpoint]``; enjoy.py's ``--deterministic`` (the default here) and ``--no-render`` (this
tool never opens a window) are accepted, so its command lines run unchanged.
The D4RL-normalized score uses the reference scores saved with the model (from the dataset's
Minari metadata) unless ``--ref-min-score/--ref-max-score`` are given, and is printed next to the
score of the dataset's own episodes (the behavior policy) when the dataset is available locally.

``--video`` records episodes with gymnasium's ``RecordVideo``: MuJoCo renders offscreen with
``MUJOCO_GL=egl`` (GPU/EGL) or ``MUJOCO_GL=osmesa`` (CPU); without a working renderer it says so
and evaluates without video.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rcql_sb3.cli.common import CLIError, OneLineArgumentParser, run_cli
from rcql_sb3.datasets import DEFAULT_DATASET_ID
from rcql_sb3.experiment.algos import ALGOS, detect_algo, get_algo_class
from rcql_sb3.experiment.folder import find_model


def load_model(path: str | Path, algo: str | None = None, device: str = "auto") -> Any:
    """
    :param path: a model zip saved by RCQL or BC
    :param algo: ``rcql``, ``cql`` or ``bc`` (default: read from the zip)
    :param device: torch device
    :return: the model, without its dataset (enough for ``predict``)
    """
    if not Path(path).is_file() and Path(f"{path}.zip").is_file():
        path = f"{path}.zip"  # as SB3's load: a path without its .zip
    if not Path(path).is_file():
        raise CLIError(f"no model at {path}")
    saved_by = detect_algo(path)  # also: a file that is not a model zip
    name = ALGOS[algo][0] if algo in ALGOS else (algo or saved_by)
    if name != saved_by:
        raise CLIError(
            f"{path} was saved by {saved_by}, not {name}: pass --algo {saved_by} or leave --algo out"
        )
    try:
        return get_algo_class(name).load(path, device=device)
    except ImportError as e:  # rl-zoo's zips pickle the old gym's spaces
        raise CLIError(
            f"cannot load {path}: {e}, which it was saved with (rl-zoo's agents were): rcql-evaluate "
            "evaluates the models of rcql-train; rcql-collect --policy acts with rl-zoo agents"
        ) from e
    except (KeyError, ValueError, EOFError, RuntimeError, zipfile.BadZipFile) as e:
        raise CLIError(f"cannot load {path}: {' '.join(str(e).split())} (the zip looks damaged)") from e


def check_spaces(model: Any, env: Any, model_path: str | Path, env_id: str) -> None:
    """Fail in one line when the model was trained in other spaces than the env's."""
    for kind in ("observation", "action"):
        ours, theirs = getattr(model, f"{kind}_space"), getattr(env, f"{kind}_space")
        if ours != theirs:
            from rcql_sb3.evaluation import model_dataset_info

            trained = model_dataset_info(model).env_id
            hint = f"--env {trained}" if trained else "the env it was trained in"
            raise CLIError(
                f"{model_path} was trained with {kind} space {ours}, but {env_id} has {theirs}: "
                f"evaluate it on {hint}"
            )


def behavior_returns(dataset_id: str) -> np.ndarray | None:
    """
    Returns of the dataset's own episodes, or None when the dataset is not available locally.

    :param dataset_id: Minari dataset id
    """
    from rcql_sb3.data import DatasetError, is_local, load_dataset
    from rcql_sb3.datasets import ensure_dataset
    from rcql_sb3.evaluation import dataset_episode_returns
    from rcql_sb3.experiment.run import open_dataset

    ensure_dataset(dataset_id)
    if not is_local(dataset_id):
        return None
    no_behavior = "Or pass --no-behavior to evaluate without the dataset's own score."
    try:
        return dataset_episode_returns(load_dataset(open_dataset(dataset_id)))
    except (CLIError, DatasetError) as e:
        raise CLIError(f"{e}. {no_behavior}".replace(".. ", ". ")) from e


def probe_renderer(env_id: str) -> str | None:
    """
    Try offscreen rendering of ``env_id`` in a child process: a missing GL backend can make even
    ``import mujoco`` fail, which must not take this process down with it.

    :param env_id: gymnasium env id
    :return: None when a frame could be rendered, else the last line of the error
    """
    code = (
        "import gymnasium as gym\n"
        f"env = gym.make({env_id!r}, render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "assert env.render() is not None, 'render() returned no frame'\n"
    )
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return "rendering timed out"
    if proc.returncode == 0:
        return None
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {proc.returncode}"


def make_video_env(env_id: str, video_folder: str | Path, name_prefix: str, n_videos: int) -> Any:
    """
    The env wrapped in ``RecordVideo`` for the first ``n_videos`` episodes, or None (with the reason
    printed) when rendering or video writing does not work here.
    """
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless: GLFW cannot open a window
    error = probe_renderer(env_id)
    if error is not None:
        gl = os.environ.pop("MUJOCO_GL", "unset")  # a broken backend would also break `import mujoco` here
        print(
            f"--video: no renderer available (MUJOCO_GL={gl}: {error}). Set MUJOCO_GL=egl (needs libEGL) "
            "or MUJOCO_GL=osmesa (needs libosmesa6); evaluating without video."
        )
        return None
    import gymnasium as gym

    env = gym.make(env_id, render_mode="rgb_array")
    existed = Path(video_folder).exists()
    try:
        return gym.wrappers.RecordVideo(
            env, str(video_folder), episode_trigger=lambda i: i < n_videos, name_prefix=name_prefix
        )
    except gym.error.DependencyNotInstalled as e:
        # gymnasium names its own extra; this package's is `video`
        print(f'--video: {e} (or pip install "rcql-sb3[video]"); evaluating without video.')
        env.close()
        if not existed and Path(video_folder).is_dir() and not any(Path(video_folder).iterdir()):
            Path(video_folder).rmdir()  # RecordVideo made it before finding moviepy missing
        return None


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="rcql-evaluate", description="Evaluate a saved RCQL / CQL / BC model: return, normalized score."
    )
    parser.add_argument("--model", default=None, help="model .zip (else found from -f/--algo/--dataset)")
    parser.add_argument("--algo", default=None, choices=list(ALGOS), help="algorithm of the run / model")
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder of the runs (default: logs)")
    parser.add_argument(
        "--dataset", default=None,
        help=f"dataset id of the run (default: the model's; with --algo, rcql-train's: {DEFAULT_DATASET_ID})",
    )  # fmt: skip
    parser.add_argument("--env", default=None, help="env id (default: the model's dataset env)")
    parser.add_argument("--exp-id", type=int, default=0, help="run number (default: 0, the latest)")
    load = parser.add_mutually_exclusive_group()
    load.add_argument("--load-best", action="store_true", help="load best_model.zip of the run")
    load.add_argument("--load-checkpoint", type=int, default=None, help="load the checkpoint of this step")
    load.add_argument(
        "--load-last-checkpoint", action="store_true", help="load the run's checkpoint of the most steps"
    )
    parser.add_argument("-n", "--n-episodes", type=int, default=10, help="episodes (default: 10)")
    actions = parser.add_mutually_exclusive_group()
    actions.add_argument("--stochastic", action="store_true", help="sample actions (default: deterministic)")
    # rl-zoo's enjoy.py flags, so that its command lines run here unchanged
    actions.add_argument("--deterministic", action="store_true", help="the mean action (the default)")
    parser.add_argument(
        "--no-render",
        action="store_true",
        help="accepted for rl-zoo's enjoy.py: rcql-evaluate never opens a window (--video records)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the evaluation env (default 0, as rl-zoo's enjoy)"
    )
    parser.add_argument(
        "--ref-min-score", type=float, default=None, help="random return (default: the model's)"
    )
    parser.add_argument(
        "--ref-max-score", type=float, default=None, help="expert return (default: the model's)"
    )
    parser.add_argument(
        "--no-behavior", action="store_true", help="do not load the dataset for its own score"
    )
    parser.add_argument("--video", action="store_true", help="record videos with gymnasium's RecordVideo")
    parser.add_argument("--video-folder", default=None, help="video folder (default: <model folder>/videos)")
    parser.add_argument("--n-videos", type=int, default=1, help="episodes to record (default: 1)")
    parser.add_argument("--device", default="auto")
    return parser


def run_evaluation(args: argparse.Namespace) -> dict[str, Any]:
    """
    Evaluate as the command line says and print the summary.

    :param args: parsed ``rcql-evaluate`` arguments
    :return: ``evaluate_model``'s dict plus ``behavior_returns`` (None when the dataset is unavailable)
    """
    if args.n_episodes <= 0:
        raise CLIError("-n/--n-episodes must be positive")
    if args.ref_min_score is not None and args.ref_min_score == args.ref_max_score:
        raise CLIError("--ref-min-score and --ref-max-score must differ (the normalized score divides by it)")
    if args.model is not None:
        model_path = Path(args.model)
    else:
        if args.algo is None:
            raise CLIError("give --model PATH.zip, or --algo and --dataset (with -f LOG_FOLDER) of a run")
        args.dataset = args.dataset or DEFAULT_DATASET_ID  # as rcql-train's default
        model_path = find_model(
            args.log_folder,
            args.algo,
            args.dataset,
            args.exp_id,
            args.load_best,
            args.load_checkpoint,
            args.load_last_checkpoint,
        )
    import gymnasium as gym

    if args.env is not None:  # a mistyped --env fails before the model (and torch) is loaded
        try:
            gym.spec(args.env)
        except gym.error.Error as e:
            raise CLIError(f"unknown env '{args.env}': {e}") from e
    model = load_model(model_path, args.algo, args.device)
    # torch and SB3, seconds of imports: past the checks of the flags and the model's path
    from rcql_sb3.evaluation import evaluate_model, model_dataset_info, normalized_score

    info = model_dataset_info(model)
    dataset_id = args.dataset or info.dataset_id
    env_id = args.env or info.env_id
    if env_id is None:
        raise CLIError(f"{model_path} does not record its env: pass --env ENV_ID")

    env = None
    if args.video:
        video_folder = args.video_folder or str(model_path.parent / "videos")
        env = make_video_env(env_id, video_folder, model_path.stem, args.n_videos)
    if env is None:
        try:
            env = gym.make(env_id)
        except gym.error.Error as e:
            raise CLIError(f"unknown env '{env_id}': {e}") from e
    check_spaces(model, env, model_path, env_id)
    # the dataset first: a dataset that cannot be read stops the command before the episodes run
    behavior = None
    if dataset_id is not None and not args.no_behavior:
        behavior = behavior_returns(dataset_id)
        if behavior is None and args.dataset is not None:
            print(f"note: dataset {dataset_id} is not in the local Minari root: no behavior score")
    env.reset(seed=args.seed)
    result = evaluate_model(
        model,
        env,
        n_eval_episodes=args.n_episodes,
        deterministic=not args.stochastic,
        ref_min_score=args.ref_min_score,
        ref_max_score=args.ref_max_score,
    )
    env.close()
    result["behavior_returns"] = behavior

    print(f"model:   {model_path}")
    mode = "stochastic" if args.stochastic else "deterministic"
    print(f"env:     {env_id}, {args.n_episodes} episodes, {mode} actions")
    line = f"return:  {result['mean_return']:.1f} +/- {result['std_return']:.1f}"
    refs = (result["ref_min_score"], result["ref_max_score"])
    if "mean_normalized_score" in result:
        mean, std = result["mean_normalized_score"], result["std_normalized_score"]
        line += f"   normalized score: {mean:.1f} +/- {std:.1f}"
    print(line)
    if behavior is not None:
        text = f"dataset: {dataset_id}, {len(behavior)} behavior episodes: return {np.mean(behavior):.1f}"
        if None not in refs:
            text += f"   normalized score: {normalized_score(float(np.mean(behavior)), *refs):.1f}"
        print(text)
    if None in refs:
        print("no reference scores for a normalized score: pass --ref-min-score and --ref-max-score")
    if args.video and isinstance(env, gym.wrappers.RecordVideo):
        print(f"videos:  {env.video_folder}")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-evaluate`` / ``python -m rcql_sb3.evaluate``."""

    def run(args: argparse.Namespace) -> int:
        run_evaluation(args)
        return 0

    return run_cli(build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
