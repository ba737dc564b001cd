"""The long runs of issues 14, 15 and 18, then a held-out seed, as one queue: what a core runs next.

Start one worker per core in a session's first minutes; each runs one piece of work at a time (a
tuning trial, a 100k run, a fine-tuning run) as a child process, then asks the queue again, so both
workers share the queue and a stopped session loses only the steps since each run's last checkpoint:

    python benchmarks/campaign.py --start --minari-path ../shared/minari

``--start`` freezes the checkout's HEAD in a worktree (``logs/worktrees/<commit>``, so that edits to the
checkout do not reach running workers), starts one worker per core from it, each in its own session
(it outlives the shell, like ``nohup``) with one thread and its output appended to
``logs/campaign-<n>.log``, and returns. By hand, per core, the same is:

    OMP_NUM_THREADS=1 PYTHONPATH=<worktree> setsid nohup python <worktree>/benchmarks/campaign.py \\
        --minari-path ../shared/minari --root <checkout> --checkpoint-stop >> logs/campaign-1.log 2>&1 &

The queue, first ready job first (``--dry-run`` prints what would run next and why the rest waits, and
changes nothing):

1. the tuning studies (``run_tuning.py``: 4 studies × 8 trials of 10k steps, seeds 0–1);
2. ``run_tuning.py --write-zoo`` whenever a study is full (atomic, the same text from either worker);
3. the 100k comparison (``run_quality.py --budget 100000 --eval-freq 5000``, fp32, compiled,
   checkpointed every 5,000 steps, into ``benchmarks/results/long``): CQL and RCQL on hopper-medium and
   hopper-random, seeds 0 and 1 (CQL and RCQL of a seed side by side); the untuned CQL (η = 5) on
   hopper-random, seeds 0 and 1, whose tuned critic diverged; the untuned RCQL on hopper-medium;
   CQL and RCQL on halfcheetah-medium; BC on hopper-medium, hopper-random and halfcheetah-medium (short
   runs, so that those tiers' tables and plots have their reference row); CQL and RCQL on
   halfcheetah-random and BC there. A CQL
   or RCQL run waits until ``zoo_configs/`` holds its algorithm's tuned values for its dataset (a
   ``# tuned:`` entry): never a 100k run on untuned values;
4. issue 15's 100k bf16 twin of RCQL on hopper-medium, seed 0 (tuned values, as its fp32 run), left
   to a machine with AVX-512 (with AVX2 only a bf16 step is ~15x slower than fp32, FINDINGS §7);
5. issue 18's offline → online benchmark (``bench_finetune.py``, CQL and RCQL, seeds 0–1; its offline
   phase and its online phase resume from their checkpoints);
6. the untuned CQL (η = 5) on halfcheetah-random, seeds 0 and 1, whose tuned CQL takes hopper-random's
   η (after the fine-tuning runs: its tuned pair's seed 0 settled that tier's verdict,
   ``cheetah_untuned_cells``);
7. RCQL at its defaults on halfcheetah-medium, seeds 0 and 1 (into ``benchmarks/results/long``): does
   the defaults' lead over CQL on hopper-medium hold on another medium tier?
8. a held-out seed (2) of the hopper verdicts' runs, into ``benchmarks/results/heldout``: the tuning
   studies tuned on hopper with seeds 0 and 1, so the hopper verdicts rest on the seeds that chose the
   values; seed 2 ran no trial (halfcheetah's runs need none: no study ran on halfcheetah). RCQL, CQL
   and CQL at η = 5 on hopper-random, then CQL and RCQL on hopper-medium, then RCQL at its defaults
   on hopper-medium (a third seed for its lead over CQL);
9. RCQL's two additions one at a time on halfcheetah-medium, seed 0 (``rcql-relax-only``: w ≡ 1;
   ``rcql-weight-only``: k ≡ 1), into ``benchmarks/results/long``: which of them costs RCQL its points
   against CQL on that tier (``ablation_cells``, FINDINGS §8).

Right after a 100k or fine-tuning run writes its record, its worker evaluates the run's models again
for 100 episodes (``reevaluate.py`` into ``results/<folder>_reevaluation.json``; ``bench_finetune.py
--reevaluate`` into the record), while they are still in ``logs/``, which the commits leave out.

A worker with nothing ready (the other worker is running the last trial of a study that the next
runs wait for) sleeps and asks again; it exits when every job is done or held by a live worker.

Each worker raises its session's CPU priority (``--autogroup-nice``, default −5; Linux, root): with
scheduler autogroups (Linux's default), ``nice`` ranks processes only inside one session, so a niced
test run started from another shell took as large a share of a core as a worker did (each 100k run
fell from 9 to 5 steps/s beside the tests and two probes). With the workers' sessions at −5, work
started beside them gets about a quarter of a core while both cores are busy.

Stopping at a session's end: ``python benchmarks/campaign.py --stop`` sends SIGUSR1 to each worker
started by ``--start`` (they run with ``--checkpoint-stop``) and to its run: the run writes a checkpoint
of its next gradient step (``rcql_sb3.stop_signal.stop_signal_checkpoints``; after that step's
evaluation, if it has one) and exits, and the worker with it, so a stop takes seconds and loses no step
(but for the one phase without checkpoints, which starts again: a run's behavior pre-training; a
fine-tuning cell's online phase checkpoints like its offline one). A worker started otherwise (by an
older ``--start``) has its process group (the worker and its run; workers start their own with
``setsid``) killed right after its run wrote its next scheduled checkpoint
(``benchmarks/results/**/checkpoints/*/step-N``, complete once ``meta.json`` is there; the meta names
the writing process), up to one checkpoint interval later. A worker with no run stops at once, and any
worker still there after ``--max-wait`` seconds is killed (Linux: it reads ``/proc``). Then ``--stage``
checks the studies' database, remakes RESULTS.md and stages the results with ``git add``, the
checkpoints too (git ignores them: ``-f``); commit them.
The next session's workers resume them; a trial whose process died is failed and retried at once.

A session that is cut off (its machine shut down) keeps only what it committed: its checkpoints since
the last commit are gone, and the next session resumes from older ones. ``--snapshot``, every hour or so
while the workers run, stages what ``--stage`` would (the checkpoints complete so far; one still being
written is left out) and leaves the workers running; commit it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from run_quality import check_minari_path, claim, lock_holder_alive, task_slug  # noqa: E402
from run_tuning import TUNED_MARK, entry_span, pick_study, write_zoo  # noqa: E402

from rcql_sb3 import hardware  # noqa: E402
from rcql_sb3.stop_signal import STOP_SIGNAL  # noqa: E402

HOPPER = ["bench/hopper/medium-v0", "bench/hopper/random-v0"]
HALFCHEETAH = ["bench/halfcheetah/medium-v0", "bench/halfcheetah/random-v0"]
SEEDS = [0, 1]
# a seed no tuning trial ran: the check of the hopper verdicts, which rest on the tuning seeds
HELDOUT_SEED = 2
LONG = dict(budget=100_000, eval_freq=5_000, checkpoint_freq=5_000)
# failed runs of a 100k or fine-tuning cell after which a worker leaves it (to the next session's workers)
MAX_FAILURES = 2
# A worker started with it takes STOP_SIGNAL (SIGUSR1) as "stop once the run has stopped": --stop sends
# the signal to such a worker and its run, which checkpoints its next step and exits (seconds), and
# kills the others right after their next scheduled checkpoint (up to one checkpoint interval).
STOP_FLAG = "--checkpoint-stop"
# one thread per run: two runs of two threads each on two cores made a step 10x slower here
THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TORCHINDUCTOR_COMPILE_THREADS": "1"}
#: episodes per model of the re-evaluation each finished run gets (``reevaluate_cell``)
REEVALUATE_EPISODES = 100
# the config of each run_quality algorithm whose tuned entry a run waits for (None: waits for nothing)
TUNED_CONFIG = {
    "cql": "cql",
    "rcql": "rcql",
    "rcql-bf16": "rcql",
    "rcql-untuned": None,
    "rcql-relax-only": "rcql",
    "rcql-weight-only": "rcql",
    "cql-untuned": None,
    "bc": None,
}


@dataclass(frozen=True)
class Cell:
    """One run of the queue."""

    kind: str  # "tuning", "long", "finetune" or "heldout" (a 100k run of the held-out seed)
    algo: str = ""
    task: str = ""
    seed: int = 0

    @property
    def name(self) -> str:
        if self.kind == "tuning":
            return "a tuning trial"
        if self.kind == "finetune":
            return f"finetune {self.algo} seed {self.seed}"
        held_out = " (held out)" if self.kind == "heldout" else ""
        return f"{self.algo} {self.task} seed {self.seed}{held_out}"


def long_cells() -> list[Cell]:
    """
    Issue 14's 100k runs, then issue 15's twin, in the order they are worth having. CQL and RCQL
    alternate seed by seed, so that the two workers run a matched pair side by side (the same load on
    the machine for both, comparable steps/s) and a grid stopped half-way leaves pairs, not one
    algorithm's seeds.
    """
    cells = [Cell("long", algo, task, seed) for task in HOPPER for seed in SEEDS for algo in ("cql", "rcql")]
    # the tuned CQL's critic diverged on hopper-random (eta = 0.54, FINDINGS §8): CQL at its default
    # too, both seeds, so that the tier's verdict can be read against the better of CQL's two settings
    cells += [Cell("long", "cql-untuned", "bench/hopper/random-v0", seed) for seed in SEEDS]
    cells += [Cell("long", "rcql-untuned", "bench/hopper/medium-v0", seed) for seed in SEEDS]
    cheetah_medium, cheetah_random = HALFCHEETAH
    cells += [Cell("long", algo, cheetah_medium, seed) for seed in SEEDS for algo in ("cql", "rcql")]
    # BC (10 minutes a run here, 175-220 steps/s) on the tiers whose CQL and RCQL rows are done, before
    # the ~16 core-hours of halfcheetah-random: their tables and plots get their reference row (moved
    # here on 2026-12-24)
    cells += [Cell("long", "bc", task, seed) for task in [*HOPPER, cheetah_medium] for seed in SEEDS]
    cells += [Cell("long", algo, cheetah_random, seed) for seed in SEEDS for algo in ("cql", "rcql")]
    cells += [Cell("long", "bc", cheetah_random, seed) for seed in SEEDS]
    return [*cells, Cell("long", "rcql-bf16", "bench/hopper/medium-v0", 0)]


def finetune_cells() -> list[Cell]:
    task = "bench/hopper/medium-v0"
    return [Cell("finetune", algo, task, seed) for seed in SEEDS for algo in ("cql", "rcql")]


def cheetah_untuned_cells() -> list[Cell]:
    """
    CQL at its default eta = 5 on halfcheetah-random, seeds 0 and 1, after the fine-tuning runs.
    Halfcheetah-random's CQL takes hopper-random's eta = 0.54, so the tier was to be judged against CQL
    at its default as well (decided before any halfcheetah run reported, FINDINGS §8). Moved here from
    the comparison's cells on 2026-12-24, when seed 0 of the tuned pair had settled the tier's verdict
    (RCQL − CQL last-3 −16.0, below +10 in one seed, so "no" whatever the other runs say): these runs
    can no longer change it, and issue 18's runs, which nothing else gives, go first.
    """
    return [Cell("long", "cql-untuned", HALFCHEETAH[1], seed) for seed in SEEDS]


def defaults_cells() -> list[Cell]:
    """
    RCQL at its defaults on halfcheetah-medium, seeds 0 and 1, after everything the issues ask for.
    Queued on 2026-12-23, when the untuned RCQL on hopper-medium had finished (last-3 +41.2 and +34.3
    over CQL, whose tuned values there are its defaults) and before any of these runs started, with
    their reading fixed in FINDINGS §8: does the defaults' lead over CQL hold on another medium tier,
    whose tuned RCQL took hopper-medium's values?
    """
    return [Cell("long", "rcql-untuned", "bench/halfcheetah/medium-v0", seed) for seed in SEEDS]


def heldout_cells() -> list[Cell]:
    """
    Seed 2 of the runs behind the hopper verdicts, after everything the issues ask for. Queued on
    2026-12-23, before any of these runs started, with its reading fixed in FINDINGS §8: hopper-random
    first (its "yes" rests on the tuning seeds), RCQL and CQL side by side, then CQL at η = 5, then
    the hopper-medium pair.
    """
    random_tier, medium = HOPPER[1], HOPPER[0]
    cells = [Cell("heldout", algo, random_tier, HELDOUT_SEED) for algo in ("cql", "rcql", "cql-untuned")]
    cells += [Cell("heldout", algo, medium, HELDOUT_SEED) for algo in ("cql", "rcql")]
    # added on 2026-12-23, when the untuned RCQL's two seeds had finished, before any held-out run: a
    # third seed for its lead over CQL (the same held-out CQL run), read by the same rule
    return [*cells, Cell("heldout", "rcql-untuned", medium, HELDOUT_SEED)]


def ablation_cells() -> list[Cell]:
    """
    RCQL's two additions one at a time on halfcheetah-medium, seed 0, last of all. Queued on 2026-12-24,
    when both seeds of the tier had finished with RCQL below CQL (last-3 −23.1 and −1.8) and its
    diagnostics had shown k ≈ 0 on the clipped data and ≈ 1 inside the box, so that the relaxation
    cannot act as the thesis says (FINDINGS §8): is the cost the optimality weights or the relaxed
    penalty with its compensation term? Seed 0, where the gap is large (seed 1's is within noise). The
    tuned entry (hopper-medium's values) with one switch off: ``rcql-relax-only`` has w ≡ 1,
    ``rcql-weight-only`` has k ≡ 1 (CQL's penalty and the weights). Their reading is fixed in FINDINGS §8.
    """
    task = HALFCHEETAH[0]
    return [Cell("long", algo, task, 0) for algo in ("rcql-relax-only", "rcql-weight-only")]


def is_tuned(zoo: Path, config: str, task: str) -> bool:
    """Whether ``zoo/<config>.yml``'s entry for ``task`` holds a study's values (``# tuned:``)."""
    lines = (zoo / f"{config}.yml").read_text().splitlines()
    span = entry_span(lines, task)
    return span is not None and any(
        line.strip().startswith(TUNED_MARK) for line in lines[span[0] + 1 : span[1]]
    )


def all_cells() -> list[Cell]:
    """The queue after the tuning studies, in its order (the module's docstring, 3.-9.)."""
    return (
        long_cells()
        + finetune_cells()
        + cheetah_untuned_cells()
        + defaults_cells()
        + heldout_cells()
        + ablation_cells()
    )


@dataclass
class Queue:
    """
    Where the queue's state lives: ``root`` is the checkout that holds the studies, the result
    folders, the logs and the zoo configs (the main one, also when the code runs from a frozen one).
    """

    root: Path = ROOT
    trials: int = 8
    #: why the cells skipped by the last :meth:`next_cell` wait (held elsewhere, or not tuned yet)
    waiting: list[str] = field(default_factory=list)
    #: the studies whose values are not written yet, as ``write_zoo`` says it
    studies: list[str] = field(default_factory=list)
    #: failed runs of this worker per cell; a cell that failed ``MAX_FAILURES`` times is left alone
    failures: dict[Cell, int] = field(default_factory=dict)
    #: the cells left alone after failing, as the last :meth:`next_cell` found them
    parked: list[str] = field(default_factory=list)
    #: the cells this machine leaves to another (the bf16 twin on a CPU without AVX-512)
    held: list[str] = field(default_factory=list)

    @property
    def tuning(self) -> Path:
        return self.root / "benchmarks" / "results" / "tuning"

    @property
    def long(self) -> Path:
        return self.root / "benchmarks" / "results" / "long"

    @property
    def finetune(self) -> Path:
        return self.root / "benchmarks" / "results" / "finetune"

    @property
    def heldout(self) -> Path:
        return self.root / "benchmarks" / "results" / "heldout"

    @property
    def zoo(self) -> Path:
        return self.root / "zoo_configs"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def storage(self) -> str:
        return f"sqlite:///{self.tuning.resolve() / 'studies.db'}"

    def record(self, cell: Cell) -> Path:
        if cell.kind == "finetune":
            return self.finetune / f"{cell.algo}__s{cell.seed}.json"
        results = self.heldout if cell.kind == "heldout" else self.long
        return results / f"{cell.algo}__{task_slug(cell.task)}__s{cell.seed}.json"

    def next_cell(self, dry_run: bool = False) -> Cell | None:
        """
        :param dry_run: change nothing: no dead trial failed (and retried), no study's values written
        :return: the first cell that is ready, not done and not held by a live worker (None: none)
        """
        self.waiting, self.studies, self.parked, self.held = [], [], [], []
        if pick_study(self.storage, self.trials, settle=not dry_run) is not None:
            return Cell("tuning")
        # a study that filled meanwhile gets its values written; the others say how far they are
        said = write_zoo(self.storage, self.trials, self.zoo, write=not dry_run)
        self.studies = [line for line in said if "->" not in line]
        for cell in all_cells():
            state = self.state(cell)
            if state is None:
                return cell
            kind, line = state
            if kind != "done":
                {"parked": self.parked, "held": self.held, "waiting": self.waiting}[kind].append(line)
        return None

    def state(self, cell: Cell) -> tuple[str, str] | None:
        """
        :return: None for a cell that is ready to run, else (``done``, ``parked``, ``held`` or ``waiting``,
            a line saying why)
        """
        path = self.record(cell)
        if path.exists():
            return "done", f"{cell.name}: done ({path.name})"
        if self.failures.get(cell, 0) >= MAX_FAILURES:
            # a failure that repeats (the run's traceback is in <record>.failed.txt) would take the
            # core for nothing; a new worker tries it again
            return "parked", f"{cell.name}: failed {self.failures[cell]} times in this worker"
        if lock_holder_alive(path.with_suffix(".lock")):
            return "waiting", f"{cell.name}: running in another worker"
        if cell.algo == "rcql-bf16" and hardware.cpu_lacks_avx512():
            # AVX2 only: bf16 matrix products take a scalar path, a 100k run would take ~3 days
            return "held", (
                f"{cell.name}: left for a CPU with AVX-512 ({hardware.cpu_model()} has AVX2 only, where "
                "a bf16 step is ~15x slower than fp32, FINDINGS §7)"
            )
        config = cell.algo if cell.kind == "finetune" else TUNED_CONFIG[cell.algo]
        if config is not None and not is_tuned(self.zoo, config, cell.task):
            return "waiting", f"{cell.name}: waits for {config}'s tuned values on {cell.task}"
        return None

    def survey(self) -> list[str]:
        """:return: every cell not done after the tuning, in queue order, each with its state (--dry-run)"""
        lines = []
        for cell in all_cells():
            state = self.state(cell)
            if state is None or state[0] != "done":
                lines.append(f"{cell.name}: ready" if state is None else state[1])
        return lines

    def command(self, cell: Cell, minari_path: str | None) -> list[str]:
        """:return: the child process's command line: the scripts of this checkout, the state of ``root``."""
        minari = ["--minari-path", minari_path] if minari_path else []
        if cell.kind == "tuning":
            return [
                sys.executable, str(HERE / "run_tuning.py"), *minari, "--max-trials-here", "1",
                "--results", str(self.tuning), "--logs", str(self.logs / "tuning"),
            ]  # fmt: skip
        if cell.kind == "finetune":
            return [
                sys.executable, str(HERE / "bench_finetune.py"), *minari, "--algos", cell.algo,
                "--seeds", str(cell.seed), "--results", str(self.finetune), "--zoo", str(self.zoo),
                "--logs", str(self.logs / "bench_finetune"),
            ]  # fmt: skip
        results = self.record(cell).parent  # results/long, or results/heldout for the held-out seed
        return [
            sys.executable, str(HERE / "run_quality.py"), *minari, "--tasks", cell.task, "--algos", cell.algo,
            "--seeds", str(cell.seed), "--budget", str(LONG["budget"]), "--eval-freq", str(LONG["eval_freq"]),
            "--checkpoint-freq", str(LONG["checkpoint_freq"]), "--precision", "fp32", "--compile",
            "--results", str(results), "--logs", str(self.logs / results.name), "--zoo", str(self.zoo),
            "--max-runs", "1",
        ]  # fmt: skip


def run_cell(queue: Queue, cell: Cell, minari_path: str | None) -> int:
    """
    Run one cell as a child process (the finetune runner has no locks of its own: one is taken here),
    then, once its record is written, re-evaluate its models (:func:`reevaluate_cell`).
    """
    lock = queue.record(cell).with_suffix(".lock") if cell.kind == "finetune" else None
    if lock is not None:
        lock.parent.mkdir(parents=True, exist_ok=True)
        if not claim(lock):
            return 0
    try:
        env = dict(os.environ, **THREADS)
        code = subprocess.run(queue.command(cell, minari_path), cwd=ROOT, env=env, check=False).returncode
    finally:
        if lock is not None:
            lock.unlink(missing_ok=True)
    # reevaluate.py takes CQL/RCQL runs only (it leaves BC's records out); a tuning trial has no record
    if code == 0 and cell.kind != "tuning" and cell.algo != "bc" and queue.record(cell).is_file():
        reevaluate_cell(queue, cell, minari_path)
    return code


def reevaluate_cell(queue: Queue, cell: Cell, minari_path: str | None, poll: float = 10.0) -> int:
    """
    Evaluate a finished cell's models again for :data:`REEVALUATE_EPISODES` episodes, right away: they
    live in ``logs/``, which the results' commits leave out, so a later session may no longer have them
    (the session of 2026-12-25, 09:13 found an earlier one's ``logs/`` gone). A 100k run's final model
    goes into ``results/<folder>_reevaluation.json`` (``reevaluate.py``), a fine-tuning run's curve into
    its record (``bench_finetune.py --reevaluate``); each script skips what it has done before.

    The two workers share those files, so one re-evaluation runs at a time (a lock beside them, waited
    for). The child ignores the stop signal: ``--stop`` lets it finish (its ``--max-wait`` still bounds
    it), as the evaluated models may not outlive the session.

    :return: the child's exit code (a failure is printed; the cell stays done)
    """
    minari = ["--minari-path", minari_path] if minari_path else []
    results = queue.record(cell).parent  # results/finetune, results/long or results/heldout
    if cell.kind == "finetune":
        argv = [
            sys.executable, str(HERE / "bench_finetune.py"), *minari,
            "--reevaluate", str(REEVALUATE_EPISODES), "--results", str(results),
            "--logs", str(queue.logs / "bench_finetune"), "--threads", "1",
        ]  # fmt: skip
    else:
        argv = [
            sys.executable, str(HERE / "reevaluate.py"), "--results", str(results),
            "--out", str(results.parent / f"{results.name}_reevaluation.json"),
            "--episodes", str(REEVALUATE_EPISODES), "--threads", "1",
        ]  # fmt: skip
    lock = results / "reevaluation.lock"
    while not claim(lock):
        time.sleep(poll)

    def ignore_stop() -> None:
        if STOP_SIGNAL is not None:
            signal.signal(STOP_SIGNAL, signal.SIG_IGN)

    try:
        print(f"[{time.strftime('%H:%M:%S')}] {cell.name}: re-evaluating", flush=True)
        env = dict(os.environ, **THREADS)
        code = subprocess.run(argv, cwd=ROOT, env=env, check=False, preexec_fn=ignore_stop).returncode
    finally:
        lock.unlink(missing_ok=True)
    if code:
        print(f"[{time.strftime('%H:%M:%S')}] {cell.name}: re-evaluation exit code {code}", flush=True)
    return code


def process_table() -> dict[int, tuple[int, int]]:
    """:return: pid → (parent pid, process group id) of every live process, from ``/proc`` (Linux)."""
    table = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            # the command name (field 2) may hold spaces: the fields after its closing paren are fixed
            fields = stat.read_text().rsplit(")", 1)[1].split()
            table[int(stat.parent.name)] = (int(fields[1]), int(fields[2]))
        except (OSError, IndexError, ValueError):
            continue
    return table


def descendants(pid: int, table: dict[int, tuple[int, int]]) -> set[int]:
    """:return: ``pid`` and every process below it."""
    found, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, (ppid, _) in table.items() if ppid == parent and p not in found]
        found.update(children)
        frontier.extend(children)
    return found


def process_argv(pid: int | str) -> list[str]:
    """:return: the command line of process ``pid`` (read from ``/proc``; empty when it has gone)."""
    try:
        return [
            a
            for a in (Path("/proc") / str(pid) / "cmdline").read_bytes().decode(errors="replace").split("\0")
            if a
        ]
    except OSError:
        return []


def workers(root: Path) -> list[int]:
    """
    :return: the pids of this machine's campaign workers on ``root`` (their ``--root``, else the
        checkout of their script); a ``--stop``, ``--start``, ``--stage`` or ``--dry-run`` is none
    """
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        argv = process_argv(cmdline.parent.name)
        script = next((a for a in argv if a.endswith("campaign.py")), None)
        if script is None:
            continue
        if {"--stop", "--dry-run", "--start", "--stage"} & set(argv):
            continue
        cwd = cmdline.parent / "cwd"
        try:
            base = Path(os.readlink(cwd))
        except OSError:
            continue
        theirs = argv[argv.index("--root") + 1] if "--root" in argv[:-1] else (base / script).parent.parent
        if (base / theirs).resolve() == root.resolve():
            found.append(int(cmdline.parent.name))
    return sorted(found)


def git(root: Path, *args: str) -> str:
    """:return: the output of ``git <args>`` in ``root``; a failure ends the command with git's message."""
    done = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"git {' '.join(args)} in {root} failed: {done.stderr.strip()}")
    return done.stdout.strip()


def frozen_worktree(root: Path) -> Path:
    """
    A detached worktree of ``root``'s HEAD at ``root/logs/worktrees/<commit>`` (made if missing), for
    workers whose code must not change under them; the other worktrees there are removed (the caller
    has made sure no worker runs from them).

    :return: the worktree's folder
    """
    commit = git(root, "rev-parse", "HEAD")
    folder = root / "logs" / "worktrees"
    tree = folder / commit[:12]
    for old in folder.glob("*"):
        if old != tree:
            shutil.rmtree(old)  # git forgets a worktree whose folder is gone at the prune
    git(root, "worktree", "prune")
    if not (tree / "benchmarks" / "campaign.py").is_file():
        folder.mkdir(parents=True, exist_ok=True)
        git(root, "worktree", "add", "--detach", str(tree), commit)
    return tree


def start_workers(root: Path, count: int, minari_path: str | None, stagger: float = 15.0) -> list[int]:
    """
    Start ``count`` workers on ``root`` from a frozen worktree of its HEAD (:func:`frozen_worktree`),
    each in a session of its own (``setsid``: it outlives this process and its terminal, and ``--stop``
    kills its process group), one thread each, output appended to ``root/logs/campaign-<n>.log``.

    :param root: the checkout holding the studies, the results and the zoo configs
    :param count: workers to start, one per core
    :param minari_path: passed on as ``--minari-path`` (None: the workers use ``MINARI_DATASETS_PATH``)
    :param stagger: seconds between two starts, so that the first has taken its work from the queue
    :return: the workers' pids
    """
    running = workers(root)
    if running:
        raise SystemExit(
            f"workers {running} already run on {root}: leave them, or stop them first with "
            f"`python benchmarks/campaign.py --stop`"
        )
    uncommitted = git(
        root, "status", "--porcelain", "--untracked-files=no", "--", "rcql_sb3", "benchmarks/*.py"
    )
    if uncommitted:
        print(f"uncommitted changes the workers will not run (they run HEAD):\n{uncommitted}", flush=True)
    tree = frozen_worktree(root)
    path = os.pathsep.join(p for p in (str(tree), os.environ.get("PYTHONPATH", "")) if p)
    env = dict(os.environ, PYTHONPATH=path, **THREADS)
    minari = ["--minari-path", minari_path] if minari_path else []
    command = [
        sys.executable, str(tree / "benchmarks" / "campaign.py"), *minari, "--root", str(root), STOP_FLAG,
    ]  # fmt: skip
    (root / "logs").mkdir(exist_ok=True)
    pids = []
    for n in range(1, count + 1):
        if n > 1:
            time.sleep(stagger)
        with open(root / "logs" / f"campaign-{n}.log", "ab") as log:
            worker = subprocess.Popen(
                command, cwd=root, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        print(f"[{time.strftime('%H:%M:%S')}] worker {worker.pid}: logs/campaign-{n}.log", flush=True)
        pids.append(worker.pid)
    print(f"from {tree} (commit {tree.name}); stop them with `python benchmarks/campaign.py --stop`")
    return pids


# what a session's runs change, for --stage: the studies, records and checkpoints, the report made from
# them, and the zoo configs that write_zoo fills
RESULTS = [
    "benchmarks/results/tuning",
    "benchmarks/results/long",
    "benchmarks/results/finetune",
    "benchmarks/results/heldout",
]
REPORT = ["benchmarks/RESULTS.md", "benchmarks/plots", "zoo_configs"]


def stage_results(
    root: Path, make_results: Callable[[Path], None] | None = None, live: bool = False, tries: int = 3
) -> str:
    """
    After the workers stopped: check the studies' database, remake RESULTS.md, and ``git add`` what the
    runs changed, the checkpoints too (git ignores them: ``-f``). Nothing is committed.

    :param root: the checkout the workers ran on
    :param make_results: remakes the report in ``root`` (default: ``benchmarks/make_results.py``)
    :param live: the workers may still run (``--snapshot``): stage their complete checkpoints so far, so
        that a commit keeps them should the machine stop before ``--stop`` does (a session cut off loses
        its uncommitted files); a checkpoint still being written is left out
    :param tries: with ``live``, how often to ask git again when a checkpoint a run replaced meanwhile
        vanished under it
    :return: ``git diff --cached --stat`` of what is staged
    """
    import sqlite3

    running = workers(root)
    if running and not live:
        raise SystemExit(f"workers {running} still run on {root}: stop them first (--stop)")
    db = root / "benchmarks" / "results" / "tuning" / "studies.db"
    if db.is_file():
        try:
            with contextlib.closing(sqlite3.connect(db)) as connection:
                verdict = connection.execute("pragma integrity_check").fetchone()[0]
        except sqlite3.DatabaseError as e:
            verdict = str(e)
        if verdict != "ok":
            raise SystemExit(f"{db} is damaged ({verdict}): nothing staged; restore it from git first")
    if make_results is None:
        script = HERE / "make_results.py"
        subprocess.run([sys.executable, str(script)], cwd=root, check=True, stdout=subprocess.DEVNULL)
    else:
        make_results(root)
    tracked = [path for path in RESULTS + REPORT if (root / path).exists()]
    # -A stages the checkpoints git tracks already, deletions too; new ones are ignored files: -f
    git(root, "add", "-A", "--", *tracked)
    checkpoints = sorted(
        str(path.relative_to(root))
        for pattern in ("benchmarks/results/*/checkpoints", "benchmarks/results/*/*/checkpoints")
        for path in root.glob(pattern)
    )
    attempts = tries if live else 1
    for attempt in range(attempts):
        try:
            if checkpoints:
                # the tracked ones (deletions too); then the complete new ones by name, as git cannot
                # force-add an ignored folder less an excluded part (a ':(exclude)' pathspec adds nothing)
                git(root, "add", "-u", "--", *checkpoints)
                complete = sorted(
                    str(step.relative_to(root))
                    for folder in checkpoints
                    for pattern in ("*/step-*", "*/finetune/step-*")  # a fine-tuning's online phase's too
                    for step in (root / folder).glob(pattern)
                )
                if complete:
                    git(root, "add", "-f", "--", *complete)
            break
        except SystemExit:
            if attempt + 1 >= attempts:
                raise
            time.sleep(1.0)  # a run rotated its checkpoints while git read them
    return git(root, "diff", "--cached", "--stat", "--no-renames")


def checkpoint_writers(results: Path, since: float) -> set[int]:
    """:return: the pids that wrote a complete checkpoint under ``results`` after ``since`` (epoch s)."""
    pids = set()
    metas = [
        *results.glob("**/checkpoints/*/step-*/meta.json"),
        *results.glob("**/checkpoints/*/finetune/step-*/meta.json"),
    ]
    for meta in metas:
        try:
            if meta.stat().st_mtime > since:
                pids.add(int(json.loads(meta.read_text()).get("pid", -1)))
        except (OSError, ValueError):
            continue  # replaced or removed meanwhile: a newer one follows
    return pids


def kill(worker: int, members: set[int], table: dict[int, tuple[int, int]]) -> None:
    """SIGTERM a worker and its runs: its process group when it leads one (``setsid``), else each."""
    leads = table.get(worker, (0, 0))[1] == worker
    for pid in [worker] if leads else sorted(members, reverse=True):
        try:
            (os.killpg if leads else os.kill)(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass


def takes_stop_signal(pid: int) -> bool:
    """:return: whether worker ``pid`` was started with :data:`STOP_FLAG` (read from ``/proc``)."""
    return STOP_FLAG in process_argv(pid) and STOP_SIGNAL is not None


def alive(pid: int) -> bool:
    """:return: whether process ``pid`` runs (a zombie, exited but not yet reaped, does not)."""
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def signal_stop(worker: int, table: dict[int, tuple[int, int]], sent: set[int]) -> None:
    """
    Send STOP_SIGNAL to a worker and its runs (its children; theirs, if any, are left), each once: a run
    the worker started as the signal came is signalled at the next call.

    :param sent: the pids signalled so far (updated)
    """
    for pid in [worker, *(p for p, (ppid, _) in table.items() if ppid == worker)]:
        if pid not in sent:
            sent.add(pid)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, STOP_SIGNAL)


def stop_workers(queue: Queue, max_wait: float, poll: float = 5.0) -> None:
    """
    Stop each worker of ``queue.root`` without losing its run's steps. A worker started with
    :data:`STOP_FLAG` is sent STOP_SIGNAL: its run checkpoints its next step and exits, and so does the
    worker (seconds; an evaluation going on is finished first). Any other worker, and its runs, is sent
    SIGTERM right after one of its runs writes its next scheduled checkpoint. A worker that runs nothing
    (idle, or between cells) is stopped at once, and every one still there after ``max_wait`` seconds
    is sent SIGTERM.
    """
    start = time.time()
    todo = set(workers(queue.root))
    results = queue.root / "benchmarks" / "results"
    signalled, sent = {w for w in todo if takes_stop_signal(w)}, set()
    table = process_table()
    for worker in sorted(signalled):
        signal_stop(worker, table, sent)
    print(
        f"[{time.strftime('%H:%M:%S')}] stopping workers {sorted(todo)}: "
        f"{sorted(signalled) or 'none'} checkpoint at their next step, "
        f"{sorted(todo - signalled) or 'none'} at their next scheduled checkpoint",
        flush=True,
    )
    while todo:
        table, wrote = process_table(), checkpoint_writers(results, start)
        for worker in sorted(todo):
            members = descendants(worker, table) if worker in table else set()
            why = None
            if worker in signalled and not alive(worker):
                print(f"[{time.strftime('%H:%M:%S')}] worker {worker}: stopped", flush=True)
                todo.discard(worker)
                continue
            if worker in signalled:
                signal_stop(worker, table, sent)
                if time.time() - start > max_wait:
                    why = f"still running after {max_wait:.0f} s"
            elif len(members) <= 1:
                why = "no run going"
            elif members & wrote:
                why = "its run wrote a checkpoint"
            elif time.time() - start > max_wait:
                why = f"no checkpoint in {max_wait:.0f} s"
            if why is not None:
                print(f"[{time.strftime('%H:%M:%S')}] worker {worker}: {why}: stopping", flush=True)
                kill(worker, members, table)
                todo.discard(worker)
        if todo:
            time.sleep(poll)


def set_autogroup_nice(value: int, path: Path = Path("/proc/self/autogroup")) -> bool:
    """
    Set the scheduler priority of this process's session (its autogroup; the runs it starts share it).

    :param value: the nice value, −20 (most CPU) to 19
    :param path: the autogroup file (Linux's ``/proc/self/autogroup``)
    :return: whether it was set (False without autogroups, or without the right to lower a nice value)
    """
    try:
        path.write_text(f"{value}\n")
    except OSError:
        return False
    return True


class StopFlag:
    """
    Set by a signal handler, read by the worker's loop. Not a ``threading.Event``: its ``set`` takes a
    lock that ``wait`` may hold at the moment the signal comes, in the same thread.
    """

    def __init__(self) -> None:
        self._set = False

    def set(self, *signal_args: object) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set

    def wait(self, seconds: float) -> None:
        """Sleep ``seconds``, or until the flag is set (checked every second)."""
        end = time.monotonic() + seconds
        while not self._set and (left := end - time.monotonic()) > 0:
            time.sleep(min(1.0, left))


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minari-path", default=None, help="folder holding bench/... (../shared/minari)")
    parser.add_argument("--dry-run", action="store_true", help="print the next cell and what waits; exit")
    parser.add_argument(
        "--stop",
        action="store_true",
        help="stop this machine's workers, each once its run has checkpointed (see above); exit",
    )
    parser.add_argument(
        "--start",
        action="store_true",
        help="start --workers workers from a frozen worktree of HEAD, each in a session of its own; exit",
    )
    parser.add_argument(
        "--stage",
        action="store_true",
        help="once the workers stopped: check studies.db, remake RESULTS.md, git add the results and the "
        "checkpoints (-f); commits nothing; exit",
    )
    parser.add_argument(
        "--snapshot",
        action="store_true",
        help="while the workers run: as --stage, but with the complete checkpoints so far and the workers "
        "left running, so that a commit keeps them should the machine stop first; commits nothing; exit",
    )
    parser.add_argument("--workers", type=int, default=2, help="with --start: how many (one per core)")
    parser.add_argument("--max-wait", type=float, default=1500.0, help="with --stop: stop anyway after this")
    parser.add_argument("--idle-seconds", type=float, default=120.0, help="wait between asks (none ready)")
    parser.add_argument(
        "--autogroup-nice",
        type=int,
        default=-5,
        help="a worker's session priority (see above; needs root to go below 0)",
    )
    parser.add_argument(
        STOP_FLAG,
        dest="checkpoint_stop",
        action="store_true",
        help="SIGUSR1 stops this worker once its run has checkpointed its next step and stopped (what "
        "--stop sends to workers started with this flag; --start passes it); none: SIGUSR1 ends it",
    )
    parser.add_argument(
        "--root",
        default=str(ROOT),
        help="the checkout holding benchmarks/results, logs and zoo_configs (default: this one; a worker "
        "run from a frozen worktree names the main checkout)",
    )
    args = parser.parse_args()
    check_minari_path(parser, args.minari_path)
    minari_path = str(Path(args.minari_path).resolve()) if args.minari_path else None
    queue = Queue(root=Path(args.root).resolve())
    if args.stop:
        stop_workers(queue, args.max_wait)
        return 0
    if args.start:
        start_workers(queue.root, args.workers, minari_path)
        return 0
    if args.stage or args.snapshot:
        print(stage_results(queue.root, live=args.snapshot) or "nothing to stage")
        print("then: git commit (FINDINGS.md and the README are hand-written: update them first)")
        return 0
    if not args.dry_run and not set_autogroup_nice(args.autogroup_nice):
        print(f"note: could not set the session's priority to {args.autogroup_nice}", flush=True)
    stopping, code = StopFlag(), None
    if args.checkpoint_stop and STOP_SIGNAL is not None:
        # only a flag: the run (sent the signal too) stops itself; this worker must not start another
        signal.signal(STOP_SIGNAL, stopping.set)
    while not stopping.is_set():
        cell = queue.next_cell(dry_run=args.dry_run)
        if args.dry_run:
            print(f"next: {cell.name if cell else 'nothing ready'}")
            left = [*(f"tuning: {s}" for s in queue.studies), *queue.survey()]
            print(f"not done, in queue order ({len(left)}):")
            print("\n".join(f"  {line}" for line in left))
            return 0
        if cell is None:
            if not queue.waiting:
                left = f"; left alone after failing: {queue.parked}" if queue.parked else ""
                left += f"; left for another machine: {queue.held}" if queue.held else ""
                print(f"the queue is done{left}", flush=True)
                return 1 if queue.parked else 0
            print(f"[{time.strftime('%H:%M:%S')}] nothing ready: {queue.waiting[:3]}", flush=True)
            stopping.wait(args.idle_seconds)
            continue
        if stopping.is_set():  # signalled while asking the queue
            break
        print(f"[{time.strftime('%H:%M:%S')}] {cell.name}", flush=True)
        code = run_cell(queue, cell, minari_path)
        if code and not stopping.is_set():
            print(f"[{time.strftime('%H:%M:%S')}] {cell.name}: exit code {code}", flush=True)
            if cell.kind != "tuning":  # a study's failed trial is failed and retried by Optuna
                queue.failures[cell] = queue.failures.get(cell, 0) + 1
            stopping.wait(args.idle_seconds)  # a failing cell is retried, not spun on
    print(
        f"[{time.strftime('%H:%M:%S')}] stopped by a signal (exit code of the last run: {code})", flush=True
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
