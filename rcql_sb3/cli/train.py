"""``python -m rcql_sb3.train`` / ``rcql-train``: train RCQL, CQL or BC on a Minari dataset, rl-zoo style.

Flags follow rl_zoo3's ``train.py``; hyperparameters come from ``zoo_configs/<algo>.yml`` (an entry
per task: the dataset id, else the env id, else ``default``) with ``-params key:value`` overrides.
Each run writes ``<log-folder>/<algo>/<task>_<N>/``::

    <task>.zip            the final model            best_model.zip   best evaluation so far
    evaluations.npz       SB3's keys + normalized_scores
    progress.csv          training statistics        rl_model_<steps>_steps.zip  checkpoints
    <task>/config.yml     resolved hyperparameters   <task>/args.yml  the command-line arguments

where ``<task>`` is the dataset id with ``/`` replaced by ``-``. Offline, a timestep is one gradient step.
With ``--finetune-steps N`` the model then fine-tunes online for N env steps (``RCQL.finetune`` with the
config's ``finetune:`` block) and writes the same files, counted in env steps, to ``<run>/finetune/``.
Hyperparameters are checked (rcql_sb3/params.py) before the folder is made; a run that fails once it
exists gets a ``FAILED`` file (the error, then its traceback), and ``rcql-evaluate``, ``rcql-plot`` and
the benchmark runner skip it. Ctrl-C or SIGTERM saves the model trained so far as ``<task>.zip`` (as
rl_zoo3 does) and writes an ``INTERRUPTED`` file saying at which step. With ``--checkpoint-dir``,
SIGUSR1 does the same after writing a checkpoint of the next gradient step, so that rerunning the
command resumes with no step lost.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from rcql_sb3.cli.common import NoteRepeated, OneLineArgumentParser, run_cli, terminate_as_interrupt
from rcql_sb3.datasets import DEFAULT_DATASET_ID
from rcql_sb3.experiment.algos import ALGOS
from rcql_sb3.experiment.config import parse_params
from rcql_sb3.experiment.records import jsonable
from rcql_sb3.lazy import lazy_exports

__all__ = ["build_parser", "main", "run_training"]
# run_training, the library function, stays importable from here; it loads on first use (it imports torch)
__getattr__, __dir__ = lazy_exports(__name__, {"run_training": "rcql_sb3.experiment.run"})

if TYPE_CHECKING:
    from rcql_sb3.experiment.run import run_training


#: rl-zoo train.py flags without a place here, and where their job is done instead
_SEARCH = "hyperparameter search is rcql-sweep --optimize (it takes --n-trials too)"
RL_ZOO_ELSEWHERE = {
    "-optimize": _SEARCH,
    "--optimize-hyperparameters": _SEARCH,
    "--n-trials": _SEARCH,
    "--n-eval-envs": "evaluations run one env, --eval-episodes sets how many episodes",
}


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="rcql-train",
        description="Train RCQL / CQL / BC on a Minari dataset (rl-zoo style).",
        elsewhere=RL_ZOO_ELSEWHERE,
    )
    parser.add_argument("--algo", default="rcql", choices=list(ALGOS), help="algorithm (default: rcql)")
    parser.add_argument(
        "--dataset",
        default=None,
        help=f"Minari dataset id, e.g. mujoco/hopper/medium-v0 (default: the shipped {DEFAULT_DATASET_ID})",
    )
    parser.add_argument("--env", default=None, help="evaluation env id (default: the dataset's env)")
    parser.add_argument(
        "-n",
        "--n-timesteps",
        type=int,
        default=-1,
        action=NoteRepeated,
        help="gradient steps (default -1: the config's n_timesteps)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=-1,
        help="random seed (default: -1: a random one, drawn and recorded in config.yml and args.yml, as "
        "rl_zoo3 does)",
    )
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder (default: logs)")
    parser.add_argument(
        "-conf", "--conf-file", default=None, help="hyperparameter YAML (default: zoo_configs/<algo>.yml)"
    )
    parser.add_argument(
        "-params",
        "--hyperparams",
        nargs="+",
        default=None,
        action=NoteRepeated,
        metavar="KEY:VALUE",
        help='override hyperparameters, e.g. -params cql_alpha:10 policy_kwargs:"dict(net_arch=[64, 64])"',
    )
    parser.add_argument(
        "--eval-freq",
        type=int,
        default=5000,
        help="evaluate every N gradient steps, env steps while fine-tuning, and at the last step (so that "
        "a run's final score is its final model's); <= 0: never; default: 5000",
    )
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation (default: 10)")
    parser.add_argument(
        "--save-freq",
        type=int,
        default=-1,
        help="save the model as rl_model_<N>_steps.zip every N gradient steps, env steps while fine-tuning "
        "(SB3's CheckpointCallback; <= 0: never, the default). Resumable checkpoints: --checkpoint-dir",
    )
    parser.add_argument(
        "--checkpoint-dir",
        default=None,
        help="write resumable checkpoints here; rerunning with the same folder resumes the stopped run",
    )
    parser.add_argument(
        "--checkpoint-freq",
        type=int,
        default=10_000,
        help="gradient steps between resumable checkpoints (default: 10000)",
    )
    parser.add_argument("-tb", "--tensorboard-log", default=None, help="TensorBoard log folder")
    parser.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda (default: auto)")
    parser.add_argument("-P", "--progress", action="store_true", help="show a progress bar")
    parser.add_argument("-i", "--trained-agent", default=None, help="model .zip to continue training from")
    parser.add_argument(
        "--log-interval",
        type=int,
        default=1000,
        help="log training stats every N gradient steps (default: 1000; -1: the default, as in rl_zoo3; "
        "0: none)",
    )
    parser.add_argument(
        "--num-threads", type=int, default=-1, help="torch CPU threads (default: -1, torch's choice)"
    )
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: info (default: 1)")
    parser.add_argument(
        "--finetune-steps",
        type=int,
        default=-1,
        help="then fine-tune online for N env steps (RCQL.finetune with the config's finetune: block; "
        "default: its n_timesteps, else none); written to <run>/finetune/",
    )
    parser.add_argument(
        "--save-replay-buffer",
        action="store_true",
        help="with fine-tuning: also save its online buffer as <run>/finetune/replay_buffer.pkl, at the end "
        "and with each --save-freq model (rl_zoo3's flag); rcql-collect --from-replay-buffer makes it a "
        "Minari dataset",
    )
    parser.add_argument(
        "--ref-min-score",
        type=float,
        default=None,
        help="return of a random policy, for the normalized score (default: the dataset's metadata; with "
        "--ref-max-score; the saved model keeps them)",
    )
    parser.add_argument(
        "--ref-max-score",
        type=float,
        default=None,
        help="return of an expert policy, for the normalized score",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-train`` / ``python -m rcql_sb3.train``."""
    parser = build_parser()

    def run(args: argparse.Namespace) -> int:
        if args.n_timesteps < -1:  # a typo, not rl-zoo's -1 (or 0): the config's n_timesteps
            parser.error(
                f"-n {args.n_timesteps}: give a positive number of gradient steps, or leave it out (-1, as "
                "rl-zoo) for the config's n_timesteps"
            )
        hyperparams = parse_params(args.hyperparams)
        # args.yml keeps -params as the mapping they mean, as rl-zoo's does, not as the typed strings
        cli_args = {**vars(args), "hyperparams": jsonable(hyperparams)}
        # a killed job saves its model so far, as Ctrl-C does
        from rcql_sb3.experiment import run as experiment_run  # torch and SB3: not for --help

        with terminate_as_interrupt():
            experiment_run.run_training(
                algo=args.algo,
                dataset=args.dataset,
                n_timesteps=args.n_timesteps,
                seed=None if args.seed < 0 else args.seed,
                log_folder=args.log_folder,
                hyperparams=hyperparams,
                env=args.env,
                conf_file=args.conf_file,
                eval_freq=args.eval_freq,
                eval_episodes=args.eval_episodes,
                save_freq=args.save_freq,
                tensorboard_log=args.tensorboard_log,
                device=args.device,
                progress=args.progress,
                trained_agent=args.trained_agent,
                log_interval=1000 if args.log_interval < 0 else args.log_interval,
                num_threads=args.num_threads,
                verbose=args.verbose,
                cli_args=cli_args,
                checkpoint_dir=args.checkpoint_dir,
                checkpoint_freq=args.checkpoint_freq,
                finetune_steps=args.finetune_steps,
                save_replay_buffer=args.save_replay_buffer,
                ref_min_score=args.ref_min_score,
                ref_max_score=args.ref_max_score,
            )
        return 0

    return run_cli(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
