"""Resumable checkpoints: a run stopped after a checkpoint and resumed equals a run never stopped."""

from __future__ import annotations

import csv
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stopping import Kill, Signal

from rcql_sb3 import BC, RCQL
from rcql_sb3.checkpoint import CheckpointStop, latest_checkpoint
from rcql_sb3.cli.common import CLIError
from rcql_sb3.experiment import run_training
from rcql_sb3.stop_signal import STOP_SIGNAL, StopRequests, stop_signal_checkpoints

TINY = {
    "policy_kwargs": "dict(net_arch=[16, 16])",
    "batch_size": 16,
    "n_action_samples": 2,
    "behavior_pretrain_steps": 5,
    # refits off the checkpoint grid: between a checkpoint and the next refit the weights come from
    # stored Q that only the checkpoint holds
    "behavior_refit_freq": 7,
}
VARIANTS = {
    "rcql": ("rcql", {**TINY, "relax_log_c": "auto"}),
    "rcql-bf16": ("rcql", {**TINY, "precision": "bf16"}),
    "cql-warm": ("cql", {**TINY, "init_from_behavior": True}),
    # the 100k runs' step: the compiled graph is built again for the loaded model (one case: it compiles)
    "cql-compiled": ("cql", {**TINY, "compile": True}),
    "bc": ("bc", {"policy_kwargs": "dict(net_arch=[16, 16])", "batch_size": 16}),
}


def train(variant: str, dataset: str, root: Path, **kwargs):
    algo, params = VARIANTS[variant]
    return run_training(
        algo=algo,
        dataset=dataset,
        n_timesteps=30,
        seed=3,
        log_folder=root / "logs",
        hyperparams=dict(params),
        eval_freq=10,
        eval_episodes=2,
        log_interval=5,
        device="cpu",
        checkpoint_dir=root / "checkpoints",
        checkpoint_freq=10,
        **{"verbose": 0, **kwargs},
    )


def progress(run_path: str) -> list[dict[str, str]]:
    """The rows of progress.csv without the wall-clock columns (time/, and the compile time)."""
    with open(Path(run_path) / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [
        {
            k: v
            for k, v in row.items()
            if (not k.startswith("time/") or k == "time/total_timesteps") and k != "train/compile_time_s"
        }
        for row in rows
    ]


def parameters(model_path: str, variant: str) -> dict[str, th.Tensor]:
    cls = BC if variant == "bc" else RCQL
    model = cls.load(model_path, device="cpu")
    state = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    if variant != "bc":
        state["log_ent_coef"] = model.log_ent_coef.detach()
    return state


@pytest.mark.parametrize(
    "variant,lose_run_folder",
    [
        *((v, lose) for v in VARIANTS if v != "cql-compiled" for lose in (False, True)),
        ("cql-compiled", False),
    ],
)
def test_stop_and_resume_equals_an_uninterrupted_run(variant, lose_run_folder, tiny_dataset_id, tmp_path):
    th.set_num_threads(1)  # one thread: CPU kernels are then deterministic, so equality is exact
    whole = train(variant, tiny_dataset_id, tmp_path / "whole")
    with pytest.raises(KeyboardInterrupt):
        train(variant, tiny_dataset_id, tmp_path / "stopped", callbacks=[Kill(25)])
    checkpoint = latest_checkpoint(tmp_path / "stopped" / "checkpoints")
    assert checkpoint is not None and checkpoint.step == 20  # the steps since (21-25) are lost
    assert [p.name for p in (tmp_path / "stopped" / "checkpoints").iterdir()] == ["step-20"]
    if lose_run_folder:  # a fresh checkout: only the committed checkpoint is left
        shutil.rmtree(tmp_path / "stopped" / "logs")
    resumed = train(variant, tiny_dataset_id, tmp_path / "stopped")
    assert resumed["resumed_from"] == 20 and whole["resumed_from"] is None
    assert Path(resumed["run_path"]).name == Path(whole["run_path"]).name

    # the same parameters (all networks, the entropy coefficient) ...
    a, b = parameters(whole["model_path"], variant), parameters(resumed["model_path"], variant)
    assert a.keys() == b.keys()
    for key in a:
        assert th.equal(a[key], b[key]), key
    # ... and optimizer states (the saved zips hold them) ...
    with zipfile.ZipFile(whole["model_path"]) as za, zipfile.ZipFile(resumed["model_path"]) as zb:
        opt_a = th.load(za.open("actor.optimizer.pth" if variant != "bc" else "policy.optimizer.pth"))
        opt_b = th.load(zb.open("actor.optimizer.pth" if variant != "bc" else "policy.optimizer.pth"))
    for sa, sb in zip(opt_a["state"].values(), opt_b["state"].values(), strict=True):
        assert all(th.equal(sa[k], sb[k]) for k in sa)
    # ... the same evaluations, with the ones before the stop kept ...
    with np.load(whole["evaluations_path"]) as ea, np.load(resumed["evaluations_path"]) as eb:
        assert ea["timesteps"].tolist() == [10, 20, 30]
        for key in ea.files:
            np.testing.assert_array_equal(ea[key], eb[key])
    assert resumed["last_normalized_score"] == whole["last_normalized_score"]
    assert resumed["best_mean_return"] == whole["best_mean_return"]
    # ... and the same training log, continued in the same progress.csv
    assert progress(resumed["run_path"]) == progress(whole["run_path"])
    assert (Path(resumed["run_path"]) / "best_model.zip").is_file()


@pytest.mark.skipif(STOP_SIGNAL is None, reason="no SIGUSR1 on this platform")
def test_the_stop_signal_checkpoints_the_next_step_so_resuming_loses_nothing(tiny_dataset_id, tmp_path):
    th.set_num_threads(1)
    whole = train("rcql", tiny_dataset_id, tmp_path / "whole", save_freq=10)
    # between two checkpoints (20, 30): a kill would lose steps 21-23; the signal writes step 23's
    with stop_signal_checkpoints(), pytest.raises(KeyboardInterrupt) as stopped:
        train(
            "rcql", tiny_dataset_id, tmp_path / "stopped", callbacks=[Signal(23, STOP_SIGNAL)], save_freq=10
        )
    assert isinstance(stopped.value.__cause__, CheckpointStop)
    assert "its checkpoint is of this step" in str(stopped.value)
    assert [p.name for p in (tmp_path / "stopped" / "checkpoints").iterdir()] == ["step-23"]
    run_path = Path(stopped.value.__cause__.checkpoint.path).parents[1] / "logs"
    assert any((run_path / "rcql").glob("*/INTERRUPTED"))  # not taken for a finished run
    resumed = train("rcql", tiny_dataset_id, tmp_path / "stopped", save_freq=10)
    assert resumed["resumed_from"] == 23
    # SB3's --save-freq files stay at multiples of 10 (its call count goes on from the resumed step)
    assert sorted(p.name for p in Path(resumed["run_path"]).glob("rl_model_*")) == [
        f"rl_model_{n}_steps.zip" for n in (10, 20, 30)
    ]
    a, b = parameters(whole["model_path"], "rcql"), parameters(resumed["model_path"], "rcql")
    for key in a:
        assert th.equal(a[key], b[key]), key
    with np.load(whole["evaluations_path"]) as ea, np.load(resumed["evaluations_path"]) as eb:
        assert eb["timesteps"].tolist() == [10, 20, 30]
        for key in ea.files:
            np.testing.assert_array_equal(ea[key], eb[key])
    # (progress.csv differs at the dump after the stop: it averages the steps since the resume only)


@pytest.mark.skipif(STOP_SIGNAL is None, reason="no SIGUSR1 on this platform")
def test_the_stop_signal_interrupts_at_once_outside_a_checkpointed_training(tiny_dataset_id, tmp_path):
    import os
    import time

    # a checkpointed training that ended by an exception (SB3 then never ends its callbacks) leaves
    # nothing that would swallow the signal
    with pytest.raises(KeyboardInterrupt) as killed:
        train("rcql", tiny_dataset_id, tmp_path / "killed", callbacks=[Kill(15)])
    assert "resume from its last checkpoint, at step 10" in str(killed.value)
    assert StopRequests.training is None
    with stop_signal_checkpoints(), pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), STOP_SIGNAL)
        time.sleep(5)
    # once a stop's checkpoint is written, a second signal lets the stop finish
    with stop_signal_checkpoints():
        StopRequests.stopping = True
        os.kill(os.getpid(), STOP_SIGNAL)
        time.sleep(0.1)
    assert not StopRequests.stopping  # and the block's end forgets it
    # a run without checkpoints: the signal is Ctrl-C there, the model so far saved
    algo, params = VARIANTS["rcql"]
    with stop_signal_checkpoints(), pytest.raises(KeyboardInterrupt) as stopped:
        run_training(algo=algo, dataset=tiny_dataset_id, n_timesteps=30, seed=3, log_folder=tmp_path / "logs",
                     hyperparams=dict(params), eval_freq=0, device="cpu", verbose=0,
                     callbacks=[Signal(12, STOP_SIGNAL)])  # fmt: skip
    assert not isinstance(stopped.value.__cause__, CheckpointStop)
    assert "interrupted at gradient step 12 of 30" in str(stopped.value)


def test_a_run_stopped_after_its_last_checkpoint_is_finished_without_training(
    tiny_dataset_id, tmp_path, capsys
):
    """A stop between the last checkpoint and the saved model (or the caller's record) loses nothing."""
    th.set_num_threads(1)
    whole = train("rcql", tiny_dataset_id, tmp_path / "whole")
    assert latest_checkpoint(tmp_path / "whole" / "checkpoints").step == 30
    Path(whole["model_path"]).unlink()  # stopped before the model was saved
    capsys.readouterr()
    finished = train("rcql", tiny_dataset_id, tmp_path / "whole", verbose=1)
    out = capsys.readouterr().out
    assert "finishing it without training" in out
    assert "Trained 30 gradient steps in" in out and "0 of them now, from the checkpoint at step 30" in out
    assert finished["resumed_from"] == 30 and finished["model_path"] == whole["model_path"]
    a = parameters(finished["model_path"], "rcql")
    b = parameters(str(tmp_path / "whole" / "checkpoints" / "step-30" / "model.zip"), "rcql")
    assert all(th.equal(a[key], b[key]) for key in a)
    assert finished["last_normalized_score"] == whole["last_normalized_score"]
    with np.load(finished["evaluations_path"]) as evaluations:
        assert evaluations["timesteps"].tolist() == [10, 20, 30]
    assert [s["from_step"] for s in finished["stretches"]] == [0, 30]


def test_a_checkpoint_resumed_under_other_hyperparameters_is_refused(tiny_dataset_id, tmp_path):
    with pytest.raises(KeyboardInterrupt):
        train("cql-warm", tiny_dataset_id, tmp_path, callbacks=[Kill(15)])
    algo, params = VARIANTS["cql-warm"]
    with pytest.raises(CLIError, match=r"other hyperparameters .*cql_alpha: 5\.0 -> 2\.0\)"):
        run_training(
            algo=algo,
            dataset=tiny_dataset_id,
            n_timesteps=30,
            log_folder=tmp_path / "logs",
            hyperparams={**params, "cql_alpha": 2.0},  # e.g. a config entry rewritten meanwhile
            eval_freq=10,
            verbose=0,
            checkpoint_dir=tmp_path / "checkpoints",
            checkpoint_freq=10,
        )
    assert latest_checkpoint(tmp_path / "checkpoints").step == 10  # left as it was


def test_a_checkpoint_past_the_end_or_two_sources_are_refused(tiny_dataset_id, tmp_path):
    result = train("bc", tiny_dataset_id, tmp_path)
    assert latest_checkpoint(tmp_path / "checkpoints").step == 30
    with pytest.raises(CLIError, match="past the end of this 20-step run"):
        run_training(
            algo="bc",
            dataset=tiny_dataset_id,
            n_timesteps=20,
            log_folder=tmp_path / "logs",
            hyperparams=dict(VARIANTS["bc"][1]),
            eval_freq=0,
            verbose=0,
            checkpoint_dir=tmp_path / "checkpoints",
        )
    (tmp_path / "more").mkdir()
    shutil.copytree(tmp_path / "checkpoints", tmp_path / "more" / "checkpoints")
    with pytest.raises(CLIError, match="drop --trained-agent"):
        run_training(
            algo="bc",
            dataset=tiny_dataset_id,
            n_timesteps=60,
            log_folder=tmp_path / "more" / "logs",
            hyperparams=dict(VARIANTS["bc"][1]),
            eval_freq=0,
            verbose=0,
            trained_agent=result["model_path"],
            checkpoint_dir=tmp_path / "more" / "checkpoints",
        )


def test_an_incomplete_checkpoint_folder_is_ignored(tmp_path):
    (tmp_path / "step-10").mkdir(parents=True)  # killed while writing: no meta.json
    (tmp_path / "step-10" / "model.zip").write_bytes(b"")
    assert latest_checkpoint(tmp_path) is None
    assert latest_checkpoint(tmp_path / "missing") is None


def test_a_damaged_checkpoint_is_named_in_one_line_with_what_to_delete(tiny_dataset_id, tmp_path, capsys):
    from stable_baselines3.common.logger import configure

    from rcql_sb3.checkpoint import CheckpointError, TrainingCheckpoint
    from rcql_sb3.cli import train as train_cli

    train("bc", tiny_dataset_id, tmp_path / "good")
    good = tmp_path / "good" / "checkpoints"
    damages = {
        "model.zip cut": lambda d: (d / "model.zip").write_bytes((d / "model.zip").read_bytes()[:500]),
        "state.pt cut": lambda d: (d / "state.pt").write_bytes((d / "state.pt").read_bytes()[:500]),
        "state.pt missing": lambda d: (d / "state.pt").unlink(),
        "meta.json empty": lambda d: (d / "meta.json").write_text(""),
    }
    messages = {
        "model.zip cut": r"model\.zip is not a readable zip archive",
        "state.pt cut": r"state\.pt is not a readable zip archive",
        "state.pt missing": r"no state\.pt",
        "meta.json empty": r"meta\.json cannot be read: JSONDecodeError",
    }
    for name, damage in damages.items():
        copy = tmp_path / name.replace(" ", "_")
        shutil.copytree(good, copy)
        damage(copy / "step-30")
        with pytest.raises(
            CheckpointError, match=rf"checkpoint .*step-30 is damaged \({messages[name]}.*delete that folder"
        ):
            latest_checkpoint(copy)
    # rcql-train says it in one line (it was a traceback), and nothing is trained
    code = train_cli.main(
        ["--algo", "bc", "--dataset", tiny_dataset_id, "-f", str(tmp_path / "cli"), "-n", "30",
         "--checkpoint-dir", str(tmp_path / "meta.json_empty"), "--eval-freq", "0"]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "rcql-train: error: the checkpoint" in err and "step-30 is damaged" in err
    assert not list(tmp_path.joinpath("cli").rglob("*.zip"))

    # restore checks before it changes anything: a state.pt that torch cannot read, a model without logger
    checkpoint = latest_checkpoint(good)
    model = BC.load(checkpoint.model_path, dataset=tiny_dataset_id)
    with pytest.raises(ValueError, match=r"call model\.set_logger\("):
        checkpoint.restore(model)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    unreadable = tmp_path / "unreadable" / "step-30"
    shutil.copytree(checkpoint.path, unreadable)
    with zipfile.ZipFile(unreadable / "state.pt", "w") as archive:  # a sound zip, but not torch's
        archive.writestr("x.txt", "not a checkpoint")
    with pytest.raises(CheckpointError, match=r"state\.pt cannot be read"):
        TrainingCheckpoint(unreadable, 30, checkpoint.meta).restore(model)


def test_the_next_checkpoint_removes_those_half_written_by_a_killed_run(tiny_dataset_id, tmp_path):
    half = tmp_path / "checkpoints" / ".step-45.tmp"  # killed while writing, under another --checkpoint-freq
    half.mkdir(parents=True)
    (half / "model.zip").write_bytes(b"")
    train("bc", tiny_dataset_id, tmp_path)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step-30"]


def test_a_checkpoint_written_before_stretches_were_kept_names_its_first_stretch_unknown(tmp_path):
    from rcql_sb3.checkpoint import TrainingCheckpoint
    from rcql_sb3.experiment.run import stretches

    old = TrainingCheckpoint(tmp_path / "step-2000", 2000, {"step": 2000})
    assert [s["from_step"] for s in stretches(old)] == [0, 2000] and stretches(old)[0]["commit"] is None
    assert [s["from_step"] for s in stretches(None)] == [0]
