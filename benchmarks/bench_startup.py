"""How long the command-line tools take to print ``--help``, against importing torch and SB3.

The tools import this package on their way to argparse; torch and Stable-Baselines3 take seconds to
import (more on a loaded machine), so ``--help`` and a mistyped flag wait on them unless the tools import
them only once they run a command (``rcql_sb3/lazy.py``, docs/ARCHITECTURE.md). Each round runs, in
fresh interpreters, ``main(["--help"])`` of every tool and ``import torch, stable_baselines3`` (the
reference: what ``--help`` cost before), in turn. A run is timed in wall-clock seconds and in the
child's CPU seconds (user + system, from ``getrusage``: time spent waiting for a core while other jobs
run is left out); the table gives medians over the rounds and which heavy modules the child imported.

    python benchmarks/bench_startup.py --rounds 5
    cd <another checkout> && python <this checkout>/benchmarks/bench_startup.py   # that checkout's tools

Results: a table on stdout and ``--out`` (JSON, default results/startup.json).
"""

from __future__ import annotations

import argparse
import ast
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
TOOLS = ("train", "evaluate", "plot", "collect", "sweep")
HEAVY = ("torch", "stable_baselines3", "sb3_contrib", "minari", "gymnasium")

# the child prints which heavy modules it imported and where its rcql_sb3 is, on stderr's last line
# (stdout holds the help text): run from another checkout, the tools are that checkout's (-c puts the
# working directory first on the path). find_spec, not import: the reference run must not import the
# package, whose import was torch's and SB3's before the lazy exports
_REPORT = (
    f"import sys, os, importlib.util; print(repr([sorted(m for m in {HEAVY!r} if m in sys.modules), "
    "os.path.dirname(importlib.util.find_spec('rcql_sb3').origin)]), file=sys.stderr)"
)
_HELP = (
    "import contextlib, importlib\n"
    "with contextlib.suppress(SystemExit):\n"
    "    importlib.import_module('rcql_sb3.cli.{tool}').main(['--help'])\n"
)
REFERENCE = "torch + SB3 import"


def child_code(name: str) -> str:
    """:return: the program a fresh interpreter runs for ``name`` (a tool, or :data:`REFERENCE`)."""
    body = "import torch, stable_baselines3\n" if name == REFERENCE else _HELP.format(tool=name)
    return body + _REPORT


def timed_run(code: str) -> dict:
    """:return: wall and CPU seconds of ``python -c code``, and the heavy modules it imported."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"python -c {code!r} failed: {proc.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    imported, package = ast.literal_eval(proc.stderr.strip().splitlines()[-1])
    return {"wall_s": wall, "cpu_s": cpu, "imported": imported, "package": package}


def measure(names: list[str], rounds: int) -> dict[str, dict]:
    """Every name once per round, in turn, so that a change in the machine's load reaches all of them."""
    runs: dict[str, list[dict]] = {name: [] for name in names}
    for _ in range(rounds):
        for name in names:
            runs[name].append(timed_run(child_code(name)))
    return {
        name: {
            "wall_s": statistics.median(r["wall_s"] for r in rs),
            "cpu_s": statistics.median(r["cpu_s"] for r in rs),
            "wall_s_all": [r["wall_s"] for r in rs],
            "cpu_s_all": [r["cpu_s"] for r in rs],
            "imported": rs[-1]["imported"],
            "package": rs[-1]["package"],
        }
        for name, rs in runs.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=5, help="runs of each, in turn (default: 5)")
    parser.add_argument("--tools", nargs="+", choices=TOOLS, default=list(TOOLS), help="which tools' --help")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "startup.json", help="JSON output")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")

    results = measure([REFERENCE, *args.tools], args.rounds)
    reference = results[REFERENCE]
    print(f"{'run':<20} {'wall s':>8} {'CPU s':>8} {'CPU vs ref':>11}  heavy modules imported")
    for name, r in results.items():
        label = name if name == REFERENCE else f"rcql-{name} --help"
        ratio = r["cpu_s"] / reference["cpu_s"]
        print(
            f"{label:<20} {r['wall_s']:>8.2f} {r['cpu_s']:>8.2f} {ratio:>10.2f}x  {', '.join(r['imported'])}"
        )
    from rcql_sb3.experiment.records import git_commit, machine_info

    package = results[args.tools[0]]["package"]  # the tools' package: the working directory's, if it has one
    record = {
        "rounds": args.rounds,
        "package": package,
        "commit": git_commit(package),
        "machine": machine_info(),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
