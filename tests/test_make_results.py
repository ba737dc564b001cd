"""benchmarks/make_results.py: the 100k section's per-seed verdict, its curves, the tuning section."""

from __future__ import annotations

import json
from pathlib import Path

import optuna
import pytest
from optuna.distributions import CategoricalDistribution, FloatDistribution

TASK = "bench/hopper/medium-v0"


@pytest.fixture()
def make_results(benchmark_script):
    pytest.importorskip("matplotlib")
    return benchmark_script("make_results")


def record(algo: str, seed: int, scores: list[float], **extra) -> dict:
    return {
        "algo": algo,
        "config": "bc" if algo == "bc" else "rcql",
        "task": TASK,
        "seed": seed,
        "budget": 5000 * len(scores),  # evaluated every 5,000 steps up to the budget, as the 100k runs
        "timesteps": [5000 * (i + 1) for i in range(len(scores))],
        "normalized_scores": scores,
        "final_score": scores[-1],
        "last3_score": sum(scores[-3:]) / 3,
        "hyperparams": {"precision": "fp32"},
        "commit": "abc1234",
        **extra,
    }


def verdict_row(lines: list[str]) -> str:
    return next(line for line in lines if line.startswith(f"| {TASK} | 0, 1 |"))


def test_long_section_says_beats_only_when_every_seed_is_ten_points_up(make_results, tmp_path):
    runs = [
        record("cql", 0, [10.0, 20.0, 30.0, 40.0]),
        record("cql", 1, [10.0, 20.0, 30.0, 40.0]),
        record("rcql", 0, [10.0, 40.0, 45.0, 50.0]),  # last-3 45 vs 30: +15
        record("rcql", 1, [10.0, 30.0, 40.0, 50.0], diagnostics={"q_data_mean": 1.5}),  # 40 vs 30: +10
        record("bc", 0, [5.0, 5.0, 5.0, 5.0]),
    ]
    lines = make_results.long_section(runs, tmp_path)
    row = verdict_row(lines)
    assert row.endswith("| yes |") and "+15.0 / +10.0" in row
    assert (tmp_path / "long-hopper-medium-v0.png").stat().st_size > 0
    assert any("--precision fp32" in line for line in lines)
    assert any(line.startswith(f"| {TASK} | rcql | 1 | 1.50 |") for line in lines)  # diagnostics
    runs[3] = record("rcql", 1, [10.0, 30.0, 40.0, 49.0])  # +9.7 in seed 1: not both seeds
    assert verdict_row(make_results.long_section(runs, tmp_path)).endswith("| no |")
    one_seed = make_results.long_section([runs[0], runs[2]], tmp_path)  # +15 in seed 0, seed 1 not run
    row = next(line for line in one_seed if line.startswith(f"| {TASK} | 0 |"))
    assert row.endswith("| not yet (1 of 2 seeds) |")


def row_of(lines: list[str]) -> str:
    return next(line for line in lines if line.startswith(f"| {TASK} |") and line.count("|") == 7)


def test_verdict_is_no_once_a_finished_seed_misses_and_not_yet_while_an_algorithm_runs(
    make_results, tmp_path
):
    cql0, rcql0 = record("cql", 0, [10.0, 20.0, 30.0, 40.0]), record("rcql", 0, [10.0, 30.0, 35.0, 40.0])
    # +6.7 in seed 0 with seed 1 still running: "every seed >= +10" cannot hold any more
    assert row_of(make_results.long_section([cql0, rcql0], tmp_path)).endswith("| no |")
    # only RCQL has finished: a row that says so, not a missing row
    row = row_of(make_results.long_section([rcql0, record("bc", 0, [5.0])], tmp_path))
    assert row.endswith("| not yet (0 of 2 seeds) |") and "| – |" in row


def test_an_untuned_cql_gets_its_own_verdict_row(make_results, tmp_path):
    runs = [
        record("cql", 0, [1.0, 2.0, 3.0]),
        record("rcql", 0, [30.0, 31.0, 32.0]),
        record("cql-untuned", 0, [20.0, 25.0, 30.0]),
    ]
    lines = make_results.long_section(runs, tmp_path)
    assert row_of(lines).startswith(f"| {TASK} | 0 | +29.0 | +29.0 |")
    untuned = next(line for line in lines if line.startswith(f"| {TASK}, against cql-untuned | 0 |"))
    assert untuned.endswith("| no |") and "+6.0" in untuned  # 31 vs 25
    assert any(line.endswith(f"{TASK}: **no**.") for line in lines)  # the dataset's verdict


def test_a_queued_untuned_cql_holds_the_dataset_verdict_before_it_reports(
    make_results, benchmark_script, tmp_path
):
    runs = [record("cql", s, [1.0, 2.0, 3.0]) for s in (0, 1)] + [
        record("rcql", s, [30.0, 31.0, 32.0]) for s in (0, 1)
    ]
    assert any(line.endswith(f"{TASK}: **yes**.") for line in make_results.long_section(runs, tmp_path))
    lines = make_results.long_section(runs, tmp_path, {("cql-untuned", TASK)})
    assert row_of(lines).endswith("| yes |")  # against the tuned CQL
    untuned = next(line for line in lines if line.startswith(f"| {TASK}, against cql-untuned |"))
    assert untuned.endswith("| – | – | – | – | not yet (0 of 2 seeds) |")
    assert any(line.endswith(f"{TASK}: **not yet**.") for line in lines)
    # a dataset with no rows at all (the held-out section's seeds 0 and 1 before they ran) is not a yes
    assert make_results.dataset_verdict([]) == "not yet"
    # the campaign's own queue plans the untuned CQL on hopper-random (the sibling script, as a run
    # of make_results finds it on sys.path)
    benchmark_script("campaign")
    assert ("cql-untuned", "bench/hopper/random-v0") in make_results.planned_long_runs()
    # and on halfcheetah-random, queued after the fine-tuning runs
    assert ("cql-untuned", "bench/halfcheetah/random-v0") in make_results.planned_long_runs()


def test_verdict_refuses_runs_that_are_not_comparable(make_results, tmp_path):
    cql0, rcql0 = record("cql", 0, [10.0, 20.0, 30.0, 40.0]), record("rcql", 0, [10.0, 40.0, 50.0, 60.0])
    short = dict(cql0, budget=25_000)  # its evaluations stop at 20k of 25k
    assert "not comparable: cql seed 0 ends at step 20000" in row_of(
        make_results.long_section([short, rcql0], tmp_path)
    )
    shifted = dict(rcql0, timesteps=[4000, 9000, 14000, 20_000])
    assert "evaluated at other steps" in row_of(make_results.long_section([cql0, shifted], tmp_path))
    with pytest.raises(ValueError, match="two records of cql"):
        make_results.long_section([cql0, dict(cql0), rcql0], tmp_path)


def test_a_margin_just_under_ten_is_not_shown_as_ten(make_results):
    assert make_results.margin(9.97) == "+9.97" and make_results.margin(10.0) == "+10.0"
    assert make_results.margin(-3.04) == "-3.0" and make_results.margin(9.94) == "+9.9"


def test_long_section_names_every_stretch_commit_and_the_compiled_step(make_results, tmp_path):
    runs = [
        record("cql", 0, [1.0], hyperparams={"precision": "fp32", "compile": True},
               stretches=[{"from_step": 0, "commit": "aaa1111"}, {"from_step": 500, "commit": "abc1234"}]),
        record("rcql", 0, [2.0], hyperparams={"precision": "fp32", "compile": True}),
    ]  # fmt: skip
    lines = make_results.long_section(runs, tmp_path)
    assert any("--precision fp32 --compile" in line for line in lines)
    assert any("aaa1111, abc1234." in line for line in lines)


def test_long_section_tells_standing_from_hopping_where_runs_recorded_positions(make_results, tmp_path):
    runs = [record("cql", 0, [10.0, 31.7]), record("rcql", 0, [10.0, 40.0])]
    assert not any("x position" in line for line in make_results.long_section(runs, tmp_path))
    runs[0].update(mean_episode_lengths=[40.0, 1000.0], mean_x_positions=[0.5, 0.09])
    lines = make_results.long_section(runs, tmp_path)
    assert f"| {TASK} | cql | 0 | 31.7 | 1000 | 0.09 |" in lines
    assert not any(line.startswith(f"| {TASK} | rcql | 0 | 40.0 |") for line in lines)  # none recorded


def test_tuning_section_lists_each_study_and_its_best_so_far(make_results, tmp_path):
    db = tmp_path / "studies.db"
    study = optuna.create_study(
        study_name="cql-hopper-medium", storage=f"sqlite:///{db}", direction="maximize"
    )
    space = {
        "cql_alpha": FloatDistribution(0.5, 20.0, log=True),
        "init_from_behavior": CategoricalDistribution([False, True]),
    }
    for value, alpha, seeds in [
        (48.6, 5.0, {"0": 62.6, "1": 34.6}),
        (35.3, 2.5, {"0": 31.6, "1": 39.0}),
        (50.0, 3.0, {"0": 50.0, "1": 50.0}),
    ]:
        study.add_trial(
            optuna.trial.create_trial(
                params={"cql_alpha": alpha, "init_from_behavior": False},
                distributions=space,
                value=value,
                user_attrs={"seed_scores": seeds},
            )
        )
    text = "\n".join(make_results.tuning_section(db))
    assert "### cql-hopper-medium" in text and "Trials: 3 complete" in text
    assert "Best so far after each complete trial: 48.6, 48.6, 50.0." in text
    assert "| 0 | complete | 48.6 | 62.6 | 34.6 |" in text


def checkpoint(root, name: str, step: int, scores: list[float], seed: int = 0) -> None:
    """A checkpoint folder as TrainingCheckpointCallback writes it, reduced to what make_results reads."""
    import json

    import torch as th

    folder = root / "checkpoints" / name / f"step-{step}"
    folder.mkdir(parents=True)
    steps = [5000 * (i + 1) for i in range(len(scores))]
    th.save(
        {
            "eval": {
                "evaluations_timesteps": steps,
                "evaluations_normalized": [[s - 1, s + 1] for s in scores],
            }
        },
        folder / "state.pt",
    )
    meta = {
        "algo": name.split("__")[0],
        "dataset": TASK,
        "seed": seed,
        "n_timesteps": 100_000,
        "step": step,
        "train_time_s": step / 8.0,
    }
    (folder / "meta.json").write_text(json.dumps(meta))


def test_in_progress_section_shows_unfinished_runs_from_their_checkpoints(make_results, tmp_path):
    checkpoint(tmp_path, "cql__hopper-medium-v0__s0", 20_000, [40.0, 42.0, 44.0, 46.0])
    checkpoint(tmp_path, "rcql__hopper-medium-v0__s0", 15_000, [40.0, 50.0, 60.0])
    checkpoint(tmp_path, "bc__hopper-medium-v0__s0", 10_000, [30.0, 31.0])
    (tmp_path / "bc__hopper-medium-v0__s0.json").write_text("{}")  # finished: its record reports it
    runs = make_results.in_progress(tmp_path)
    assert sorted(r["algo"] for r in runs) == ["cql", "rcql"]
    lines = make_results.in_progress_section(runs, tmp_path)
    assert f"| {TASK} | cql | 0 | 20,000 / 100,000 | 8.0 | 40.0, 42.0, 44.0, 46.0 | 44.0 |" in lines
    # RCQL − CQL over the evaluations both runs reached (5k-15k): 50 − 42
    assert any("seed 0" in line and "steps 5,000–15,000): +8.0 points" in line for line in lines)
    assert (tmp_path / "progress-hopper-medium-v0.png").stat().st_size > 0
    assert make_results.in_progress_section([], tmp_path) == []
    assert not (tmp_path / "progress-hopper-medium-v0.png").exists()  # no run left in progress


def test_heldout_section_reads_seed_2_against_the_verdict_of_seeds_0_and_1(make_results, tmp_path):
    planned = {("cql", TASK), ("rcql", TASK), ("cql-untuned", TASK)}
    comparison = [record("cql", s, [1.0, 2.0, 3.0]) for s in (0, 1)] + [
        record(algo, s, [30.0, 31.0, 32.0]) for s in (0, 1) for algo in ("rcql",)
    ]
    comparison += [record("cql-untuned", s, [5.0, 5.0, 5.0]) for s in (0, 1)]  # "yes" against both
    # nothing of seed 2 has run: every planned run is listed as queued, and there is no reading yet
    lines = make_results.heldout_section([], [], comparison, planned)
    assert f"| {TASK} | cql-untuned | queued | – | – | – |" in lines
    assert lines[-1] == f"- {TASK}: seed 2 says **not yet**, seeds 0 and 1 **yes**: not yet."
    held = [record("cql", 2, [1.0, 2.0, 3.0]), record("rcql", 2, [20.0, 25.0, 30.0])]  # last-3 +23
    running = [
        {"algo": "cql-untuned", "task": TASK, "seed": 2, "budget": 15000, "step": 10_000,
         "timesteps": [5000, 10000], "normalized_scores": [4.0, 6.0]}
    ]  # fmt: skip
    lines = make_results.heldout_section(held, running, comparison, planned)
    assert f"| {TASK} | rcql | done, 15,000 steps | 30.0 | 25.0 | 25.0 |" in lines
    assert f"| {TASK} | cql-untuned | step 10,000 of 15,000 (so far) | 6.0 | 5.0 | 5.0 |" in lines
    assert f"| {TASK} | cql | +27.0 | +23.0 | +23.0 | yes | yes |" in lines
    assert f"| {TASK} | cql-untuned | – | – | – | not yet (0 of 1 seeds) | yes |" in lines
    assert lines[-1].endswith("seed 2 says **not yet**, seeds 0 and 1 **yes**: not yet.")
    held.append(record("cql-untuned", 2, [20.0, 22.0, 24.0]))  # last-3 +3 against RCQL's 25
    lines = make_results.heldout_section(held, [], comparison, planned)
    assert f"| {TASK} | cql-untuned | +6.0 | +3.0 | +3.0 | no | yes |" in lines
    assert lines[-1] == f"- {TASK}: seed 2 says **no**, seeds 0 and 1 **yes**: disagrees."
    held[-1] = record("cql-untuned", 2, [1.0, 1.0, 1.0])
    lines = make_results.heldout_section(held, [], comparison, planned)
    assert lines[-1] == f"- {TASK}: seed 2 says **yes**, seeds 0 and 1 **yes**: agrees."
    assert make_results.heldout_section([], [], comparison, set()) == []  # nothing queued: no section


def test_the_campaign_queues_the_heldout_runs_that_make_results_reads(make_results, benchmark_script):
    benchmark_script("campaign")
    assert make_results.planned_heldout_runs() == {
        ("cql", "bench/hopper/random-v0"), ("rcql", "bench/hopper/random-v0"),
        ("cql-untuned", "bench/hopper/random-v0"), ("cql", "bench/hopper/medium-v0"),
        ("rcql", "bench/hopper/medium-v0"), ("rcql-untuned", "bench/hopper/medium-v0"),
    }  # fmt: skip


def test_rcql_at_its_defaults_is_reported_beside_the_verdict_not_in_it(make_results, tmp_path):
    runs = [record("cql", s, [10.0, 20.0, 30.0]) for s in (0, 1)]
    runs += [record("rcql", s, [10.0, 20.0, 31.0]) for s in (0, 1)]  # the tuned: +0.3, "no"
    runs += [record("rcql-untuned", 0, [10.0, 40.0, 50.0]), record("rcql-untuned", 1, [10.0, 35.0, 45.0])]
    lines = make_results.long_section(runs, tmp_path)
    assert verdict_row(lines).endswith("| no |")
    assert any(line.endswith(f"{TASK}: **no**.") for line in lines)  # the defaults do not change it
    row = next(line for line in lines if line.startswith(f"| {TASK} | cql | 0, 1 |"))
    assert row.endswith("| yes |") and "+13.3 / +10.0" in row  # last-3: 33.3 / 30 against 20
    runs[-1] = record("rcql-untuned", 1, [10.0, 30.0, 45.0])  # +8.3 in seed 1
    row = next(
        line for line in make_results.long_section(runs, tmp_path) if line.startswith(f"| {TASK} | cql |")
    )
    assert row.endswith("| no |")
    assert make_results.defaults_section(runs[:4]) == []  # no run at the defaults: no section


def test_the_held_out_seed_reads_rcql_at_its_defaults_by_the_same_rule(make_results, tmp_path):
    comparison = [record("cql", s, [10.0, 20.0, 30.0]) for s in (0, 1)]
    comparison += [record("rcql", s, [10.0, 20.0, 30.0]) for s in (0, 1)]
    comparison += [record("rcql-untuned", s, [40.0, 50.0, 60.0]) for s in (0, 1)]  # +30 in each seed
    planned = {("cql", TASK), ("rcql", TASK), ("rcql-untuned", TASK)}
    lines = make_results.heldout_section([], [], comparison, planned)
    assert lines[-1] == (
        f"- {TASK}, RCQL at its defaults against cql (final / last-3 / all: – / – / –): "
        "seed 2 says **not yet (0 of 1 seeds)**, seeds 0 and 1 **yes**: not yet."
    )
    held = [record("cql", 2, [10.0, 20.0, 30.0]), record("rcql-untuned", 2, [10.0, 25.0, 35.0])]  # +5
    lines = make_results.heldout_section(held, [], comparison, planned)
    assert lines[-1].endswith("seed 2 says **no**, seeds 0 and 1 **yes**: disagrees.") and "+5.0" in lines[-1]
    held[-1] = record("rcql-untuned", 2, [30.0, 40.0, 50.0])
    assert make_results.heldout_section(held, [], comparison, planned)[-1].endswith(": agrees.")


def test_q_level_section_reads_the_backups_decomposition(make_results, tmp_path):
    assert make_results.q_level_section(tmp_path / "missing.json") == []
    run = {"algo": "cql", "task": TASK, "seed": 0, "n_samples": 20000, "q_minus_mc": -2880.2,
           "bellman_residual": -1.22, "gap_data_minus_sampled": 30.8, "implied_shift": -3049.6,
           "twin_min_cost": 3.25, "policy_std": 0.32, "ent_coef": 8.28}  # fmt: skip
    path = tmp_path / "long_q_level.json"
    path.write_text(json.dumps({"runs": [run, {**run, "algo": "rcql", "ent_coef": None}]}))
    lines = make_results.q_level_section(path)
    assert "20,000 dataset transitions" in "\n".join(lines)
    assert f"| {TASK} | cql | 0 | -2880.20 | -1.22 | 30.80 | -3049.60 | 3.25 | 0.32 | 8.28 |" in lines
    assert lines[-1].endswith("| 0.32 | – |")  # a value the model did not have


def test_density_profile_section_shows_where_c_sits(make_results, tmp_path):
    assert make_results.density_profile_section(tmp_path / "missing.json") == []
    run = {"algo": "rcql", "task": TASK, "seed": 1, "step": 85000, "n_samples": 20000, "action_dim": 3,
           "log_uniform_density": -2.0794, "log_c": 2.0, "share_data_penalised": 0.534,
           "share_policy_penalised": 0.409, "k_data_mean": 0.439, "k_policy_mean": 0.291,
           "log_density_data": {"q05": -1.42, "q50": 1.81, "q95": 8.5},
           "log_density_policy": {"q50": 2.48}}  # fmt: skip
    path = tmp_path / "long_density_profile.json"
    path.write_text(json.dumps({"runs": [run, {**run, "seed": 0, "step": None}]}))
    lines = make_results.density_profile_section(path)
    assert "20,000 dataset samples" in "\n".join(lines)
    row = "| 3 | -2.08 | 2.00 | -1.4 / 1.8 / 8.5 | 2.5 | 53.4% | 40.9% | 0.439 | 0.291"
    # an entry written before k at uniform actions and the actor's distance were measured shows dashes
    assert lines[-2] == f"| {TASK} | rcql | 0 | final {row} | – | – |"
    assert lines[-1].startswith(f"| {TASK} | rcql | 1 | 85,000 |")

    newer = {**run, "k_uniform_mean": 0.9934, "policy_gap_per_joint": 0.1601}
    bounds = {"task": TASK, "n_transitions": 100000, "action_dim": 3, "share_values_on_bound": 0.268,
              "share_values_within_0.0001": 0.2681, "share_values_within_0.001": 0.269,
              "share_transitions_with_value_on_bound": 0.868,
              "share_on_bound_per_joint": [0.3, 0.5, 0.0]}  # fmt: skip
    path.write_text(json.dumps({"runs": [newer], "action_bounds": [bounds]}))
    lines = make_results.density_profile_section(path)
    assert f"| {TASK} | rcql | 1 | 85,000 {row} | 0.993 | 0.160 |" in lines
    assert lines[-1] == f"| {TASK} | 3 | 100,000 | 26.8% | 26.8% | 26.9% | 86.8% |"


def test_an_empty_or_missing_results_folder_is_refused_and_writes_nothing(make_results, tmp_path):
    (tmp_path / "empty").mkdir()
    for folder in (tmp_path / "empty", tmp_path / "missing"):
        with pytest.raises(SystemExit) as stop:
            make_results.main(["--results", str(folder), "--out", str(tmp_path / "out" / "RESULTS.md")])
        assert stop.value.code == 2
    assert not (tmp_path / "out").exists()
    assert (
        make_results.ROOT == Path(make_results.__file__).resolve().parent.parent
    )  # defaults: the checkout's
