"""benchmarks/campaign.py: the queue hands out the first ready cell, never a 100k run on untuned values."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import signal
from pathlib import Path

import pytest

from rcql_sb3.experiment.process import boot_id

ROOT = Path(__file__).resolve().parents[1]


def untuned_zoo(folder: Path) -> None:
    """The shipped zoo configs with no entry marked tuned (the queue's state before any study is full)."""
    folder.mkdir(parents=True)
    for path in (ROOT / "zoo_configs").glob("*.yml"):
        lines = path.read_text().splitlines(keepends=True)
        (folder / path.name).write_text("".join(x for x in lines if not x.strip().startswith("# tuned:")))


@pytest.fixture()
def campaign(benchmark_script):
    return benchmark_script("campaign")


@pytest.fixture()
def run_quality(benchmark_script):
    return benchmark_script("run_quality")


@pytest.fixture()
def queue(campaign, tmp_path, monkeypatch):
    untuned_zoo(tmp_path / "zoo_configs")
    for folder in ("tuning", "long", "finetune", "heldout"):
        (tmp_path / "benchmarks" / "results" / folder).mkdir(parents=True)
    # the studies are full and no study's values are written unless a test writes them
    monkeypatch.setattr(campaign, "pick_study", lambda storage, trials, settle: None)
    said = ["a study: 3 of 8 trials complete, nothing written"]
    monkeypatch.setattr(campaign, "write_zoo", lambda storage, trials, zoo, write: said)
    return campaign.Queue(root=tmp_path)


def tune(queue, algo: str, task: str) -> None:
    """Write a study's values for ``task`` into the queue's zoo config, as run_tuning --write-zoo does."""
    from run_tuning import replace_entry  # benchmarks/ is on sys.path once campaign.py is loaded

    path = queue.zoo / f"{algo}.yml"
    text = replace_entry(path.read_text(), task, f"{algo}-default", "a test study", {"cql_alpha": 3.0})
    path.write_text(text)


def test_tuning_trials_come_first(campaign, queue, monkeypatch):
    monkeypatch.setattr(
        campaign, "pick_study", lambda storage, trials, settle: ("rcql", "bench/hopper/medium-v0")
    )
    cell = queue.next_cell()
    assert cell.kind == "tuning"
    command = queue.command(cell, "/data/minari")
    assert command[1].endswith("benchmarks/run_tuning.py") and "--max-trials-here" in command
    assert command[command.index("--results") + 1] == str(queue.tuning)  # the root's studies


def test_untuned_cql_and_rcql_runs_wait_and_the_rest_goes_on(campaign, queue):
    cell = queue.next_cell()
    # the untuned CQL run needs no study: it is the first cell that is ready
    assert (cell.algo, cell.task, cell.seed) == ("cql-untuned", "bench/hopper/random-v0", 0)
    assert "cql bench/hopper/medium-v0 seed 0: waits for cql's tuned values on bench/hopper/medium-v0" in (
        queue.waiting
    )
    assert not campaign.is_tuned(queue.zoo, "cql", "bench/hopper/medium-v0")


def test_tuned_runs_go_in_order_skipping_done_and_running_ones(campaign, queue, run_quality):
    for algo in ("cql", "rcql"):
        tune(queue, algo, "bench/hopper/medium-v0")
    assert campaign.is_tuned(queue.zoo, "cql", "bench/hopper/medium-v0")
    assert not campaign.is_tuned(queue.zoo, "cql", "bench/hopper/random-v0")
    cell = queue.next_cell()
    assert (cell.kind, cell.algo, cell.task, cell.seed) == ("long", "cql", "bench/hopper/medium-v0", 0)
    queue.record(cell).write_text("{}")  # done
    cell = queue.next_cell()
    assert (cell.algo, cell.seed) == ("rcql", 0)  # seed 0's pair before seed 1
    # held by a live worker of this machine (this test's own process)
    queue.record(cell).with_suffix(".lock").write_text(f"{os.getpid()} {platform.node()} {boot_id()}\n")
    cell = queue.next_cell()
    assert (cell.algo, cell.task, cell.seed) == ("cql", "bench/hopper/medium-v0", 1)
    assert "rcql bench/hopper/medium-v0 seed 0: running in another worker" in queue.waiting
    # --dry-run's survey: every cell not done, in queue order, the ready ones beyond the next too
    survey = queue.survey()
    assert len(survey) == len(campaign.all_cells()) - 1  # cql seed 0 is done
    assert survey[:3] == [
        "rcql bench/hopper/medium-v0 seed 0: running in another worker",
        "cql bench/hopper/medium-v0 seed 1: ready",
        "rcql bench/hopper/medium-v0 seed 1: ready",
    ]
    assert (
        "cql bench/hopper/random-v0 seed 0: waits for cql's tuned values on bench/hopper/random-v0" in survey
    )
    command = queue.command(cell, None)
    assert command[1].endswith("benchmarks/run_quality.py")
    for flag, value in [
        ("--budget", "100000"), ("--eval-freq", "5000"), ("--precision", "fp32"), ("--max-runs", "1"),
        ("--zoo", str(queue.zoo)), ("--results", str(queue.long)), ("--algos", "cql"), ("--seeds", "1"),
    ]:  # fmt: skip
        assert command[command.index(flag) + 1] == value


def test_a_cell_that_keeps_failing_is_left_alone_and_the_queue_goes_on(campaign, queue):
    first = queue.next_cell()  # the untuned CQL run (the others wait for tuned values)
    queue.failures[first] = campaign.MAX_FAILURES - 1
    assert queue.next_cell() == first  # one more try
    queue.failures[first] = campaign.MAX_FAILURES
    cell = queue.next_cell()
    assert cell != first and (cell.algo, cell.seed) == (first.algo, 1)
    assert queue.parked == [f"{first.name}: failed {campaign.MAX_FAILURES} times in this worker"]


def test_the_bf16_twin_is_left_for_a_cpu_with_avx512(campaign, queue, monkeypatch):
    for algo in ("cql", "rcql"):
        tune(queue, algo, "bench/hopper/medium-v0")
    twin = next(c for c in campaign.long_cells() if c.algo == "rcql-bf16")
    for cell in campaign.long_cells():
        if cell != twin:
            queue.record(cell).write_text("{}")  # done
    monkeypatch.setattr(campaign.hardware, "cpu_lacks_avx512", lambda: True)
    cell = queue.next_cell()
    assert cell.kind == "finetune" and len(queue.held) == 1 and queue.held[0].startswith(twin.name)
    monkeypatch.setattr(campaign.hardware, "cpu_lacks_avx512", lambda: False)
    assert queue.next_cell() == twin and not queue.held


def test_a_finished_run_is_re_evaluated_at_once_and_a_stopped_or_failed_one_is_not(
    campaign, queue, monkeypatch, capfd
):
    import subprocess
    import sys
    import threading

    real_run = subprocess.run
    calls = []

    def fake_run(argv, **kwargs):
        calls.append(argv)
        script = Path(argv[1]).name
        if script in ("run_quality.py", "bench_finetune.py") and "--reevaluate" not in argv:
            if finish:  # the cell's run: a finished one writes its record
                queue.record(cell).write_text("{}")
            return subprocess.CompletedProcess(argv, 0 if finish else 3)
        # the re-evaluation: a real child with the worker's preexec_fn says how it takes the stop signal
        probe = (
            "import signal; print('stop signal ignored:', signal.getsignal(signal.SIGUSR1) == signal.SIG_IGN)"
        )
        return real_run([sys.executable, "-c", probe], preexec_fn=kwargs["preexec_fn"], check=False)

    monkeypatch.setattr(campaign.subprocess, "run", fake_run)
    long_cell = campaign.Cell("long", "rcql", "bench/hopper/medium-v0", 0)
    finetune_cell = campaign.Cell("finetune", "cql", "bench/hopper/medium-v0", 1)
    heldout_cell = next(c for c in campaign.heldout_cells())
    for cell, script, out in [
        (long_cell, "reevaluate.py", queue.long.parent / "long_reevaluation.json"),
        (heldout_cell, "reevaluate.py", queue.heldout.parent / "heldout_reevaluation.json"),
        (finetune_cell, "bench_finetune.py", None),
    ]:
        calls.clear()
        finish = False  # stopped at a checkpoint, or failed: no record, nothing to re-evaluate
        assert campaign.run_cell(queue, cell, "/data/minari") == 3 and len(calls) == 1
        finish = True
        assert campaign.run_cell(queue, cell, "/data/minari") == 0 and len(calls) == 3
        again = calls[2]
        assert Path(again[1]).name == script and again[again.index("--threads") + 1] == "1"
        if out is None:
            assert again[again.index("--reevaluate") + 1] == str(campaign.REEVALUATE_EPISODES)
            assert again[again.index("--logs") + 1] == str(queue.logs / "bench_finetune")
        else:
            assert again[again.index("--out") + 1] == str(out)
            assert again[again.index("--results") + 1] == str(queue.record(cell).parent)
        assert not list(queue.record(cell).parent.glob("reevaluation.lock"))  # released
    if hasattr(signal, "SIGUSR1"):
        assert capfd.readouterr().out.count("stop signal ignored: True") == 3
    cell = campaign.Cell("long", "bc", "bench/hopper/medium-v0", 0)  # reevaluate.py takes no BC run
    calls.clear()
    assert campaign.run_cell(queue, cell, None) == 0 and len(calls) == 1

    # the other worker's re-evaluation of the same folder goes first: this one waits for its lock
    lock = queue.long / "reevaluation.lock"
    assert campaign.claim(lock)  # held by a live process (this one)
    threading.Timer(0.3, lock.unlink).start()
    calls.clear()
    assert campaign.reevaluate_cell(queue, long_cell, None, poll=0.05) == 0
    assert len(calls) == 1 and "--minari-path" not in calls[0]


def test_a_lock_of_another_boot_or_a_dead_process_is_stale(run_quality, tmp_path):
    lock = tmp_path / "run.lock"
    alive = run_quality.lock_holder_alive
    assert not alive(lock)  # none
    lock.write_text(f"{os.getpid()} {platform.node()} another-boot\n")
    assert not alive(lock)
    lock.write_text(f"{os.getpid()} {platform.node()}\n")  # written before locks named the boot
    assert alive(lock)
    lock.write_text(f"999999999 {platform.node()} {boot_id()}\n")
    assert not alive(lock)
    assert run_quality.claim(lock) and alive(lock)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the racers are forked")
def test_runners_that_find_one_stale_lock_at_once_take_it_over_one_at_a_time(run_quality, tmp_path):
    import multiprocessing

    lock = tmp_path / "run.lock"
    lock.write_text(f"999999999 {platform.node()} {boot_id()}\n")  # its runner is gone
    racers = 8
    fork = multiprocessing.get_context("fork")
    ready, done, won = fork.Barrier(racers), fork.Barrier(racers), fork.Queue()

    def race() -> None:
        ready.wait()
        won.put(run_quality.claim(lock))
        done.wait()  # the winner lives until every racer has looked, so its lock stays live

    procs = [fork.Process(target=race) for _ in range(racers)]
    for proc in procs:
        proc.start()
    results = [won.get(timeout=30) for _ in procs]
    for proc in procs:
        proc.join(30)
    assert sorted(results) == [False] * (racers - 1) + [True]
    assert not list(tmp_path.glob("run.lock.*"))  # no half-written lock left behind


def test_the_queue_ends_with_the_twin_and_the_finetuning_runs(campaign):
    cells = campaign.long_cells() + campaign.finetune_cells()
    assert campaign.HELDOUT_SEED not in {c.seed for c in cells}
    names = [c.name for c in cells]
    assert names[:4] == [
        f"{algo} bench/hopper/medium-v0 seed {seed}" for seed in (0, 1) for algo in ("cql", "rcql")
    ]
    assert len(cells) == len(set(names)) == 2 * (4 * 2 + 1 + 1 + 4) + 1 + 4
    # the untuned CQL check of hopper-random (both seeds) follows the hopper pairs, then untuned RCQL
    check = names.index("cql-untuned bench/hopper/random-v0 seed 0")
    assert names[check - 1] == "rcql bench/hopper/random-v0 seed 1"
    assert names[check + 1 : check + 4] == [
        "cql-untuned bench/hopper/random-v0 seed 1",
        "rcql-untuned bench/hopper/medium-v0 seed 0",
        "rcql-untuned bench/hopper/medium-v0 seed 1",
    ]
    assert names[check + 4 : check + 8] == [
        f"{algo} bench/halfcheetah/medium-v0 seed {seed}" for seed in (0, 1) for algo in ("cql", "rcql")
    ]
    # then BC on the three tiers whose pairs are done (short runs), before halfcheetah-random's pairs
    bc = [
        f"bc {task} seed {seed}"
        for task in [*campaign.HOPPER, "bench/halfcheetah/medium-v0"]
        for seed in (0, 1)
    ]
    assert names[check + 8 : check + 14] == bc
    assert names[check + 14] == "cql bench/halfcheetah/random-v0 seed 0"
    # then halfcheetah-random's BC
    assert names[check + 18 : check + 20] == [f"bc bench/halfcheetah/random-v0 seed {s}" for s in (0, 1)]
    assert names[-5] == "rcql-bf16 bench/hopper/medium-v0 seed 0"
    assert all(c.kind == "finetune" for c in cells[-4:])
    # halfcheetah-random's CQL shares hopper-random's tuned value, so it gets the same check at η = 5,
    # right after the fine-tuning runs (its tuned pair's seed 0 settled the tier's verdict)
    later = campaign.cheetah_untuned_cells()
    assert [c.name for c in later] == [f"cql-untuned bench/halfcheetah/random-v0 seed {s}" for s in (0, 1)]
    assert [c.name for c in campaign.all_cells()][len(cells) : len(cells) + 2] == [c.name for c in later]
    assert all(c.kind == "long" for c in later)


def test_the_held_out_seed_runs_last_into_its_own_folder_with_the_verdicts_settings(campaign, queue):
    for algo in ("cql", "rcql"):
        for task in campaign.HOPPER:
            tune(queue, algo, task)
    heldout = campaign.heldout_cells()
    # hopper-random's yes is checked first, against both CQL settings, then hopper-medium's pair
    assert [c.name for c in heldout] == [
        "cql bench/hopper/random-v0 seed 2 (held out)",
        "rcql bench/hopper/random-v0 seed 2 (held out)",
        "cql-untuned bench/hopper/random-v0 seed 2 (held out)",
        "cql bench/hopper/medium-v0 seed 2 (held out)",
        "rcql bench/hopper/medium-v0 seed 2 (held out)",
        "rcql-untuned bench/hopper/medium-v0 seed 2 (held out)",  # a third seed for the defaults' row
    ]
    # every algorithm of a hopper verdict row runs at the held-out seed: none is left out
    verdict_algos = {(c.algo, c.task) for c in campaign.long_cells() if c.task in campaign.HOPPER}
    verdict_algos -= {(a, t) for a, t in verdict_algos if a in ("bc", "rcql-untuned", "rcql-bf16")}
    assert {(c.algo, c.task) for c in heldout[:-1]} == verdict_algos
    # RCQL at its defaults on halfcheetah-medium comes after the issues' cells, before the held-out seed
    defaults = campaign.defaults_cells()
    assert [c.name for c in defaults] == [
        f"rcql-untuned bench/halfcheetah/medium-v0 seed {s}" for s in (0, 1)
    ]
    assert all(queue.record(c).parent == queue.long for c in defaults)
    done = campaign.long_cells() + campaign.finetune_cells() + campaign.cheetah_untuned_cells() + defaults
    for cell in done[:-1]:
        queue.record(cell).write_text("{}")
    assert queue.next_cell() == done[-1]  # the issues' cells first, then the defaults' halfcheetah runs
    queue.record(done[-1]).write_text("{}")
    cell = queue.next_cell()
    assert cell == heldout[0]
    record = queue.record(cell)
    assert record == queue.heldout / "cql__hopper-random-v0__s2.json"
    command = queue.command(cell, None)
    for flag, value in [
        ("--results", str(queue.heldout)), ("--logs", str(queue.logs / "heldout")), ("--seeds", "2"),
        ("--budget", "100000"), ("--algos", "cql"), ("--tasks", "bench/hopper/random-v0"),
    ]:  # fmt: skip
        assert command[command.index(flag) + 1] == value
    record.write_text("{}")
    assert queue.next_cell() == heldout[1]
    # seed 2's records never land among the comparison's (its tables are for seeds 0 and 1)
    assert not list(queue.long.glob("*__s2.json"))


def test_the_halfcheetah_ablations_run_last_with_the_tuned_entry_and_one_switch_off(
    campaign, run_quality, queue, monkeypatch
):
    ablations = campaign.ablation_cells()
    assert [c.name for c in ablations] == [
        f"{algo} bench/halfcheetah/medium-v0 seed 0" for algo in ("rcql-relax-only", "rcql-weight-only")
    ]
    assert run_quality.ALGOS["rcql-relax-only"] == ("rcql", {"optimality_weighting": False})
    assert run_quality.ALGOS["rcql-weight-only"] == ("rcql", {"relaxation": False})
    monkeypatch.setattr(campaign.hardware, "cpu_lacks_avx512", lambda: False)
    before = (
        campaign.long_cells()
        + campaign.finetune_cells()
        + campaign.cheetah_untuned_cells()
        + campaign.defaults_cells()
    )
    for cell in before + campaign.heldout_cells():
        queue.record(cell).write_text("{}")
    # they wait for RCQL's tuned values on the tier, as the RCQL run there did
    assert queue.next_cell() is None
    assert queue.waiting == [f"{c.name}: waits for rcql's tuned values on {c.task}" for c in ablations]
    tune(queue, "rcql", "bench/halfcheetah/medium-v0")
    cell = queue.next_cell()
    assert cell == ablations[0] and queue.record(cell).parent == queue.long
    command = queue.command(cell, None)
    assert command[command.index("--algos") + 1] == "rcql-relax-only"
    assert command[command.index("--tasks") + 1] == "bench/halfcheetah/medium-v0"
    # the runner's grid runs an algorithm it is given by name on any task (its default grid keeps the
    # ablations to the hopper tiers of the 10k table)
    assert run_quality.grid([0], ["bench/halfcheetah/medium-v0"], ["rcql-relax-only"]) == [
        ("rcql-relax-only", "bench/halfcheetah/medium-v0", 0)
    ]
    default = run_quality.grid([0], ["bench/halfcheetah/medium-v0", "bench/hopper/medium-v0"])
    assert ("rcql-relax-only", "bench/halfcheetah/medium-v0", 0) not in default
    assert ("rcql-relax-only", "bench/hopper/medium-v0", 0) in default


def test_a_dry_run_changes_neither_the_studies_nor_the_zoo_configs(campaign, tmp_path):
    """``--dry-run`` only reads: a dead trial stays as it is, a full study's values are not written."""
    optuna = pytest.importorskip("optuna")
    untuned_zoo(tmp_path / "zoo_configs")
    (tmp_path / "benchmarks" / "results" / "tuning").mkdir(parents=True)
    queue = campaign.Queue(root=tmp_path, trials=2)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    dist = {"cql_alpha": optuna.distributions.FloatDistribution(0.5, 20.0, log=True)}
    full = optuna.create_study(study_name="cql-hopper-medium", storage=queue.storage, direction="maximize")
    for value in (40.0, 50.0):
        full.add_trial(
            optuna.trial.create_trial(params={"cql_alpha": value / 10}, distributions=dist, value=value)
        )
    # rcql-hopper-medium: one trial, whose worker died; the study still needs another
    study = optuna.create_study(study_name="rcql-hopper-medium", storage=queue.storage, direction="maximize")
    dead = study.ask(dist)
    dead.set_user_attr("worker", f"999999999 {platform.node()} {boot_id()}")
    zoo_before = (queue.zoo / "cql.yml").read_text()

    assert queue.next_cell(dry_run=True).kind == "tuning"
    assert [t.state.name for t in study.get_trials()] == ["RUNNING"]
    said = campaign.write_zoo(queue.storage, queue.trials, queue.zoo, write=False)
    assert any(line.startswith("cql-hopper-medium: trial #1 (50.0) ->") for line in said)
    assert (queue.zoo / "cql.yml").read_text() == zoo_before

    # the real ask settles the dead trial (failed, its retry waits) and writes the full study's values
    assert queue.next_cell().kind == "tuning"
    assert [t.state.name for t in study.get_trials()] == ["FAIL", "WAITING"]
    campaign.write_zoo(queue.storage, queue.trials, queue.zoo)
    assert campaign.is_tuned(queue.zoo, "cql", "bench/hopper/medium-v0")


WORKER = """
import json, os, subprocess, sys, time
from pathlib import Path
# a run that writes a complete checkpoint after a moment, then trains on (the stop must not wait for more)
run = '''
import json, os, time
from pathlib import Path
time.sleep(2.0)
step = Path(%r) / "benchmarks/results/long/checkpoints/cql__hopper-medium-v0__s0/step-5000"
step.mkdir(parents=True)
(step / "meta.json").write_text(json.dumps({"step": 5000, "pid": os.getpid()}))
time.sleep(120)
'''
if sys.argv[1] == "busy":
    subprocess.run([sys.executable, "-c", run % sys.argv[3]])
else:
    time.sleep(120)
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="the stop reads /proc (Linux)")
def test_stop_kills_a_worker_right_after_its_run_checkpoints_and_an_idle_one_at_once(campaign, tmp_path):
    import subprocess
    import sys
    import time

    script = tmp_path / "benchmarks" / "campaign.py"  # a stand-in worker, found by its script's name
    script.parent.mkdir(parents=True)
    script.write_text(WORKER)
    root = tmp_path / "main"
    busy, idle = (
        subprocess.Popen(
            [sys.executable, str(script), kind, "--root", str(root)], cwd=tmp_path, start_new_session=True
        )
        for kind in ("busy", "idle")
    )
    try:
        time.sleep(1.0)  # the busy one has started its run
        assert campaign.workers(root) == sorted([busy.pid, idle.pid])  # this machine's others are not
        began = time.time()
        campaign.stop_workers(campaign.Queue(root=root), max_wait=60, poll=0.1)
        assert time.time() - began < 30
        assert busy.wait(10) == -15 and idle.wait(10) == -15  # SIGTERM
        meta = root / "benchmarks/results/long/checkpoints/cql__hopper-medium-v0__s0/step-5000/meta.json"
        assert meta.is_file()  # the busy one was stopped after its checkpoint
        run = json.loads(meta.read_text())["pid"]
        for _ in range(50):  # its run went with it (reaped by init once its worker is gone)
            if run not in campaign.process_table():
                break
            time.sleep(0.1)
        assert run not in campaign.process_table()
    finally:
        for p in (busy, idle):
            p.kill()


SIGNALLED_WORKER = """
import os, signal, subprocess, sys, threading, time
from pathlib import Path
# a worker started with --checkpoint-stop: its run checkpoints the step it is at when signalled and exits,
# and the worker, told by the same signal, starts nothing more
run = '''
import json, os, signal, sys, time
from pathlib import Path
def stop(signum, frame):
    step = Path(%r) / "benchmarks/results/long/checkpoints/rcql__hopper-medium-v0__s0/step-5123"
    step.mkdir(parents=True)
    (step / "meta.json").write_text(json.dumps({"step": 5123, "pid": os.getpid()}))
    sys.exit(1)
signal.signal(signal.SIGUSR1, stop)
time.sleep(120)  # its next scheduled checkpoint would come long after the test
'''
stopping = threading.Event()
signal.signal(signal.SIGUSR1, lambda *_: stopping.set())
child = subprocess.Popen([sys.executable, "-c", run % sys.argv[sys.argv.index("--root") + 1]])
child.wait()
sys.exit(0 if stopping.is_set() else 3)
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="the stop reads /proc (Linux)")
def test_stop_signals_a_worker_started_to_take_it_and_its_run_checkpoints_the_step_it_is_at(
    campaign, tmp_path
):
    import subprocess
    import sys
    import time

    script = tmp_path / "benchmarks" / "campaign.py"
    script.parent.mkdir(parents=True)
    script.write_text(SIGNALLED_WORKER)
    root = tmp_path / "main"
    argv = [sys.executable, str(script), "--root", str(root), campaign.STOP_FLAG]
    worker = subprocess.Popen(argv, cwd=tmp_path, start_new_session=True)
    try:
        time.sleep(1.0)  # its run has started
        assert campaign.workers(root) == [worker.pid] and campaign.takes_stop_signal(worker.pid)
        began = time.time()
        campaign.stop_workers(campaign.Queue(root=root), max_wait=60, poll=0.1)
        assert time.time() - began < 10
        assert worker.wait(10) == 0  # it stopped by itself, not killed
        step = root / "benchmarks/results/long/checkpoints/rcql__hopper-medium-v0__s0/step-5123"
        assert (step / "meta.json").is_file()
    finally:
        worker.kill()


@pytest.mark.skipif(not hasattr(signal, "SIGUSR1"), reason="no SIGUSR1 on this platform")
def test_a_workers_stop_flag_ends_its_idle_wait_when_the_signal_comes(campaign):
    import threading
    import time

    flag = campaign.StopFlag()
    previous = signal.signal(signal.SIGUSR1, flag.set)
    try:
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGUSR1)).start()
        began = time.monotonic()
        flag.wait(30)
        assert flag.is_set() and time.monotonic() - began < 5
    finally:
        signal.signal(signal.SIGUSR1, previous)


STAND_IN = """
import json, os, sys, time
from pathlib import Path
# a stand-in worker: says how it was started, then works on until killed
out = Path(sys.argv[sys.argv.index("--root") + 1]) / "logs" / f"started-{os.getpid()}.json"
out.write_text(json.dumps({"argv": sys.argv, "cwd": os.getcwd(), "env": dict(os.environ)}))
print("working", flush=True)
time.sleep(120)
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finding workers reads /proc (Linux)")
def test_start_runs_one_worker_per_core_from_a_frozen_worktree_and_refuses_a_second_start(campaign, tmp_path):
    import signal
    import subprocess
    import time

    root = tmp_path / "main"
    (root / "benchmarks").mkdir(parents=True)
    (root / "benchmarks" / "campaign.py").write_text(STAND_IN)

    def commit(message: str) -> str:
        git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(root)]
        subprocess.run([*git, "add", "-A"], check=True, capture_output=True)
        subprocess.run([*git, "commit", "-qm", message], check=True, capture_output=True)
        return subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout

    subprocess.run(["git", "init", "-q", str(root)], check=True)
    (root / ".gitignore").write_text("/logs/\n")
    first = commit("one").strip()
    pids = campaign.start_workers(root, 2, "/data/minari", stagger=0.0)
    try:
        tree = root / "logs" / "worktrees" / first[:12]
        for _ in range(100):
            if len(list((root / "logs").glob("started-*.json"))) == 2:
                break
            time.sleep(0.1)
        started = {int(p.stem.split("-")[1]): json.loads(p.read_text()) for p in root.glob("logs/started-*")}
        assert sorted(started) == sorted(pids) == campaign.workers(root)
        for pid, how in started.items():
            assert how["argv"][1:] == [
                "--minari-path",
                "/data/minari",
                "--root",
                str(root),
                campaign.STOP_FLAG,
            ]
            assert Path(how["argv"][0]) == tree / "benchmarks" / "campaign.py"  # HEAD's code, frozen
            assert how["env"]["PYTHONPATH"].split(os.pathsep)[0] == str(tree)
            assert how["env"]["OMP_NUM_THREADS"] == how["env"]["MKL_NUM_THREADS"] == "1"
            assert os.getsid(pid) == pid  # a session of its own: outlives the shell, --stop kills its group
        assert sorted(p.name for p in (root / "logs").glob("campaign-*.log")) == [
            "campaign-1.log",
            "campaign-2.log",
        ]
        with pytest.raises(SystemExit, match="already run"):
            campaign.start_workers(root, 2, None, stagger=0.0)
    finally:
        for pid in pids:
            os.killpg(pid, signal.SIGKILL)
    for _ in range(100):
        if not campaign.workers(root):
            break
        time.sleep(0.1)

    # the next start, after a commit, runs the new HEAD and leaves no old worktree behind
    (root / "benchmarks" / "campaign.py").write_text(STAND_IN + "\n# changed\n")
    second = commit("two").strip()
    pids = campaign.start_workers(root, 1, None, stagger=0.0)
    for pid in pids:
        os.killpg(pid, signal.SIGKILL)
    assert [p.name for p in (root / "logs" / "worktrees").iterdir()] == [second[:12]]
    listed = subprocess.run(
        ["git", "-C", str(root), "worktree", "list"], check=True, capture_output=True, text=True
    ).stdout
    assert first[:7] not in listed and second[:7] in listed


def test_stage_adds_the_results_and_the_ignored_checkpoints_and_commits_nothing(campaign, tmp_path):
    import sqlite3
    import subprocess

    root = tmp_path / "main"
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(root)]
    subprocess.run(["git", "init", "-q", str(root)], check=True)
    shutil.copy(ROOT / ".gitignore", root / ".gitignore")
    tuning = root / "benchmarks/results/tuning"
    old = tuning / "rcql-x/checkpoints/trial_001_s0/step-2000"
    old.mkdir(parents=True)
    (old / "meta.json").write_text("{}")
    with contextlib.closing(sqlite3.connect(tuning / "studies.db")) as db:
        db.execute("create table t (x)")
        db.commit()
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "add", "-f", "-A", str(old)], check=True)
    subprocess.run([*git, "commit", "-qm", "before"], check=True)

    # the session: its trial's checkpoint moved on, a 100k run checkpointed and recorded, a lock is left
    shutil.rmtree(old.parent)
    new = tuning / "rcql-x/checkpoints/trial_002_s0/step-4000"
    new.mkdir(parents=True)
    (new / "meta.json").write_text("{}")
    long = root / "benchmarks/results/long"
    (long / "checkpoints/cql__hopper-medium-v0__s0/step-5000").mkdir(parents=True)
    (long / "checkpoints/cql__hopper-medium-v0__s0/step-5000/model.zip").write_bytes(b"zip")
    (long / "bc__hopper-medium-v0__s0.json").write_text("{}")
    (long / "cql__hopper-medium-v0__s0.lock").write_text("1 host boot\n")
    # a fine-tuning cell's online phase checkpoints inside its run's folder, one still being written
    online = root / "benchmarks/results/finetune/checkpoints/cql__s0/finetune"
    (online / "step-4000").mkdir(parents=True)
    (online / "step-4000/online_buffer.npz").write_bytes(b"npz")
    (online / ".step-6000.tmp").mkdir()
    (online / ".step-6000.tmp/online_buffer.npz").write_bytes(b"half")

    def staged_files() -> list[str]:
        done = subprocess.run([*git, "diff", "--cached", "--name-status", "--no-renames"], check=True,
                              capture_output=True, text=True)  # fmt: skip
        return done.stdout.splitlines()

    made = []
    stat = campaign.stage_results(root, make_results=lambda r: made.append(r))
    assert made == [root]
    staged = staged_files()
    assert sorted(staged) == [
        "A\tbenchmarks/results/finetune/checkpoints/cql__s0/finetune/step-4000/online_buffer.npz",
        "A\tbenchmarks/results/long/bc__hopper-medium-v0__s0.json",
        "A\tbenchmarks/results/long/checkpoints/cql__hopper-medium-v0__s0/step-5000/model.zip",
        "A\tbenchmarks/results/tuning/rcql-x/checkpoints/trial_002_s0/step-4000/meta.json",
        "D\tbenchmarks/results/tuning/rcql-x/checkpoints/trial_001_s0/step-2000/meta.json",
    ]  # no lock, nothing half-written
    assert "5 files changed" in stat
    log = subprocess.run([*git, "log", "--oneline"], check=True, capture_output=True, text=True).stdout
    assert len(log.splitlines()) == 1  # nothing committed

    # --snapshot, workers running: a newer checkpoint is staged, the one being written is not
    subprocess.run([*git, "commit", "-qm", "stopped"], check=True)
    run = long / "checkpoints/cql__hopper-medium-v0__s0"
    shutil.rmtree(run / "step-5000")
    (run / "step-10000").mkdir()
    (run / "step-10000/model.zip").write_bytes(b"zip2")
    (run / ".step-15000.tmp").mkdir()
    (run / ".step-15000.tmp/model.zip").write_bytes(b"half")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(campaign, "workers", lambda r: [4242])
        with pytest.raises(SystemExit, match="still run"):
            campaign.stage_results(root, make_results=lambda r: None)
        campaign.stage_results(root, make_results=lambda r: None, live=True)
    staged = staged_files()
    assert sorted(staged) == [
        "A\tbenchmarks/results/long/checkpoints/cql__hopper-medium-v0__s0/step-10000/model.zip",
        "D\tbenchmarks/results/long/checkpoints/cql__hopper-medium-v0__s0/step-5000/model.zip",
    ]
    subprocess.run([*git, "commit", "-qm", "snapshot"], check=True)

    with open(tuning / "studies.db", "r+b") as f:  # a damaged database stages nothing
        f.seek(100)
        f.write(b"\xff" * 4000)
    subprocess.run([*git, "reset", "-q"], check=True)
    with pytest.raises(SystemExit, match="damaged|not a database|malformed"):
        campaign.stage_results(root, make_results=lambda r: None)
    assert not subprocess.run([*git, "diff", "--cached"], check=True, capture_output=True, text=True).stdout


def test_workers_raise_their_sessions_priority_where_they_may(campaign, tmp_path):
    autogroup = tmp_path / "autogroup"
    autogroup.write_text("/autogroup-7 nice 0\n")
    assert campaign.set_autogroup_nice(-5, autogroup) and autogroup.read_text() == "-5\n"
    assert not campaign.set_autogroup_nice(-5, tmp_path / "no" / "autogroup")  # no autogroups here
