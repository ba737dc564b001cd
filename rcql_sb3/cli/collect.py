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
import sys
from collections.abc import Sequence

from rcql_sb3.cli.common import CLIError, OneLineArgumentParser, run_cli, terminate_as_interrupt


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
    parser.add_argument(
        "--seed", type=int, default=None,
        help="seed of the env and the policies (default 0: a collection is reproducible; collections to "
        "merge need different seeds, or their episodes repeat)",
    )  # fmt: skip
    parser.add_argument("--ref-min-score", type=float, default=None, help="random return (default: D4RL's)")
    parser.add_argument("--ref-max-score", type=float, default=None, help="expert return (default: D4RL's)")
    parser.add_argument("--author", default=None, help="metadata author (default: rcql-sb3 collect)")
    parser.add_argument("--author-email", default=None, help="metadata author_email")
    parser.add_argument(
        "--code-permalink", default=None, help="metadata code_permalink: the code that made it"
    )
    parser.add_argument("--description", default=None)
    parser.add_argument("--device", default=None, help="torch device of a zip policy (default: cpu)")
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
        from rcql_sb3.experiment.collect import collect_dataset  # torch and SB3: not for --help

        summary = collect_dataset(
            args.dataset_id,
            args.env,
            policies=args.policy or ["random"],
            n_steps=args.n_steps or [100_000],
            algos=args.algo,
            vecnorms=args.vecnorm,
            deterministic=args.deterministic,
            seed=0 if args.seed is None else args.seed,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            author=args.author,
            author_email=args.author_email,
            code_permalink=args.code_permalink,
            description=args.description,
            device=args.device or "cpu",
            overwrite=args.overwrite,
            compress=args.compress,
        )
        return report(summary)

    def report(summary: dict) -> int:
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
                ("--seed", args.seed is not None),  # a conversion draws nothing
                ("--device", args.device is not None),
            )
            if value
        ]
        if given:
            verb = "does" if len(given) == 1 else "do"
            raise CLIError(
                f"--from-replay-buffer converts a saved buffer: {', '.join(given)} {verb} not apply"
            )
        from rcql_sb3.experiment.replay_to_minari import convert_replay_buffer  # imports SB3

        summary = convert_replay_buffer(
            args.dataset_id,
            args.from_replay_buffer,
            args.env,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            author=args.author,
            author_email=args.author_email,
            code_permalink=args.code_permalink,
            description=args.description,
            max_episode_steps=args.max_episode_steps,
            overwrite=args.overwrite,
            compress=args.compress,
        )
        return report(summary)

    def run_stoppable(args: argparse.Namespace) -> int:
        # SIGTERM stops a collection as Ctrl-C does: the dataset is written whole or not at all
        with terminate_as_interrupt():
            return run(args)

    return run_cli(parser, run_stoppable, argv)


if __name__ == "__main__":
    sys.exit(main())
