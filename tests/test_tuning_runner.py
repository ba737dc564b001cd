"""benchmarks/run_tuning.py --write-zoo: a full study's best values reach the zoo configs, nothing else."""

from __future__ import annotations

import shutil
from pathlib import Path

import optuna
import pytest
import yaml
from optuna.distributions import CategoricalDistribution, FloatDistribution

from rcql_sb3.experiment.config import resolve_hyperparams

ROOT = Path(__file__).resolve().parents[1]
RCQL_SPACE = {
    "relax_log_c": CategoricalDistribution([None, 0.0, 2.0, 4.0, "auto"]),
    "relax_c_quantile": FloatDistribution(0.1, 0.9),
    "relax_alpha": FloatDistribution(0.25, 4.0, log=True),
    "init_from_behavior": CategoricalDistribution([False, True]),
}


@pytest.fixture()
def run_tuning(benchmark_script):
    return benchmark_script("run_tuning")


def add_trial(study: optuna.Study, value: float, **params) -> None:
    distributions = {name: RCQL_SPACE[name] for name in params}
    study.add_trial(optuna.trial.create_trial(params=params, distributions=distributions, value=value))


@pytest.fixture()
def zoo(tmp_path):
    folder = tmp_path / "zoo"
    shutil.copytree(ROOT / "zoo_configs", folder)
    return folder


def test_write_zoo_puts_the_best_trial_under_both_tiers_and_leaves_the_rest(run_tuning, zoo, tmp_path):
    storage = f"sqlite:///{tmp_path / 'studies.db'}"
    study = optuna.create_study(study_name="rcql-hopper-medium", storage=storage, direction="maximize")
    add_trial(study, 30.0, relax_log_c=None, relax_alpha=1.0, init_from_behavior=False)
    add_trial(
        study,
        55.5,
        relax_log_c="auto",
        relax_c_quantile=0.3333333,
        relax_alpha=0.8373946,
        init_from_behavior=True,
    )
    add_trial(study, 41.0, relax_log_c=2.0, relax_alpha=2.0, init_from_behavior=False)
    before = (zoo / "rcql.yml").read_text()
    kept = {
        dataset: resolve_hyperparams("rcql", dataset, conf_file=zoo / "rcql.yml")[1]["weight_temperature"]
        for dataset in ("bench/hopper/medium-v0", "bench/halfcheetah/medium-v0")
    }

    said = run_tuning.write_zoo(storage, trials=3, zoo=zoo)

    assert any("rcql-hopper-medium: trial #1 (55.5)" in line for line in said)
    assert "cql-hopper-medium: 0 of 3 trials complete, nothing written" in said
    assert (zoo / "cql.yml").read_text() == (ROOT / "zoo_configs" / "cql.yml").read_text()
    for dataset in ("bench/hopper/medium-v0", "bench/halfcheetah/medium-v0"):
        _, hp = resolve_hyperparams("rcql", dataset, conf_file=zoo / "rcql.yml")
        assert hp["relax_log_c"] == "auto" and hp["relax_c_quantile"] == 0.3333
        assert hp["relax_alpha"] == 0.8374 and hp["init_from_behavior"] is True
        assert hp["weight_temperature"] == kept[dataset]  # not searched here: the entry's value as it was
    text = (zoo / "rcql.yml").read_text()
    assert text.count("# tuned: Optuna study rcql-hopper-medium") == 2 and "trial #1" in text
    # every other entry as it was
    old, new = yaml.safe_load(before), yaml.safe_load(text)
    changed = {key for key in old if old[key] != new[key]}
    assert changed == {"bench/hopper/medium-v0", "bench/halfcheetah/medium-v0"} and set(old) == set(new)
    # a second write changes nothing; a new best replaces every searched value of the old one
    assert run_tuning.write_zoo(storage, trials=3, zoo=zoo) and (zoo / "rcql.yml").read_text() == text
    add_trial(study, 70.0, relax_log_c=None, relax_alpha=0.5, init_from_behavior=False)
    run_tuning.write_zoo(storage, trials=3, zoo=zoo)
    _, hp = resolve_hyperparams("rcql", "bench/hopper/medium-v0", conf_file=zoo / "rcql.yml")
    assert hp["relax_log_c"] is None and hp["relax_alpha"] == 0.5 and hp["init_from_behavior"] is False
    entry = (zoo / "rcql.yml").read_text().split("bench/hopper/medium-v0:\n", 1)[1].split("\nbench/", 1)[0]
    assert "relax_c_quantile" not in entry and entry.count("# tuned:") == 1


def test_an_entry_the_file_lacks_is_appended(run_tuning):
    text = "default: &rcql-default\n  relax_alpha: 1.0\nother:\n  <<: *rcql-default\n"
    new = run_tuning.replace_entry(
        text, "bench/hopper/random-v0", "rcql-default", "why", {"relax_alpha": 2.0}
    )
    config = yaml.safe_load(new)
    assert config["bench/hopper/random-v0"] == {"relax_alpha": 2.0}
    assert config["other"] == {"relax_alpha": 1.0}


def test_a_diverged_trial_counts_towards_a_full_study(run_tuning, zoo, tmp_path):
    storage = f"sqlite:///{tmp_path / 'studies.db'}"
    study = optuna.create_study(study_name="rcql-hopper-medium", storage=storage, direction="maximize")
    add_trial(study, 30.0, relax_log_c=None, relax_alpha=1.0, init_from_behavior=False)
    assert "rcql-hopper-medium: 1 of 2 trials complete, nothing written" in run_tuning.write_zoo(
        storage, trials=2, zoo=zoo
    )
    study.add_trial(
        optuna.trial.create_trial(
            state=optuna.trial.TrialState.PRUNED,
            params={"relax_alpha": 4.0},
            distributions={"relax_alpha": RCQL_SPACE["relax_alpha"]},
        )
    )
    said = run_tuning.write_zoo(storage, trials=2, zoo=zoo)
    assert any(line.startswith("rcql-hopper-medium: trial #0 (30.0) ->") for line in said)


def test_the_report_names_retries_and_hand_notes_and_the_median(run_tuning, tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'studies.db'}"
    study = optuna.create_study(study_name="cql-hopper-medium", storage=storage, direction="maximize")
    alpha = {"cql_alpha": FloatDistribution(0.5, 20.0, log=True)}
    study.add_trial(
        optuna.trial.create_trial(
            params={"cql_alpha": 5.0}, distributions=alpha, state=optuna.trial.TrialState.FAIL,
            user_attrs={"fail_note": "failed by hand"},
        )
    )  # fmt: skip
    for value, extra in [(40.0, {"failed_trial": 0}), (30.0, {}), (20.0, {})]:
        study.add_trial(
            optuna.trial.create_trial(
                params={"cql_alpha": 5.0}, distributions=alpha, value=value, system_attrs=extra
            )
        )

    run_tuning.report(storage)

    out = capsys.readouterr().out.splitlines()
    lines = out[out.index("cql-hopper-medium:") :]
    assert lines[1].startswith("  #0 ") and lines[1].endswith("[failed by hand]")
    assert lines[2].endswith("(retry of #0)") and "retry" not in lines[3]
    assert "best #1 40.00 of 3 complete (median 30.00, range 20.00 .. 40.00)" in lines[5]
    assert "rcql-hopper-random: not started" in out
