"""The hyperparameter table (rcql_sb3/params.py): what it rejects and how; the constructors use it."""

from __future__ import annotations

import csv
import inspect
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.logger import configure

from rcql_sb3 import BC, RCQL
from rcql_sb3.params import (
    HyperparameterError,
    UnsupportedSpaceError,
    check_hyperparams,
    hyperparameters,
    policy_keyword_names,
)
from rcql_sb3.policies import RCQLPolicy

# constructor arguments that are not hyperparameters
NOT_HYPERPARAMETERS = {"self", "policy", "env", "dataset", "device", "_init_setup_model"}
TINY = dict(
    batch_size=16,
    n_action_samples=2,
    behavior_refit_freq=10,
    policy_kwargs=dict(net_arch=[16, 16]),
    seed=0,
    device="cpu",
)


@pytest.mark.parametrize("algo, cls", [("rcql", RCQL), ("bc", BC)])
def test_table_covers_every_constructor_hyperparameter(algo, cls):
    arguments = set(inspect.signature(cls.__init__).parameters) - NOT_HYPERPARAMETERS
    assert arguments - set(hyperparameters(algo)) == set()
    # the config-only keys are checked for a config entry, never passed to a constructor
    assert {"n_timesteps", "policy"} <= set(hyperparameters(algo, config=True)) - set(hyperparameters(algo))


SCHEDULE = "a schedule (a callable of the remaining progress; in a config 'lin_<initial value>')"


@pytest.mark.parametrize(
    "name, value, allowed",
    [
        ("cql_alpha", "abc", "a number >= 0"),
        ("cql_alpha", -1, "a number >= 0"),
        ("cql_alpha", float("nan"), "a number >= 0"),
        ("batch_size", 0, "an integer >= 1"),
        ("batch_size", 32.5, "an integer >= 1"),
        ("n_action_samples", True, "an integer >= 1"),
        ("gamma", 0.0, "a number in (0, 1]"),
        ("gamma", 1.5, "a number in (0, 1]"),
        ("tau", 0, "a number in (0, 1]"),
        ("learning_rate", 0.0, f"a number > 0 or {SCHEDULE}"),
        ("actor_learning_rate", -1e-4, f"a number > 0 or {SCHEDULE}"),
        ("behavior_lr", "fast", f"a number > 0 or {SCHEDULE}"),
        ("weight_temperature", 0.0, "a number > 0"),
        ("weight_clip", 0, "a number >= 1 or None"),
        ("weight_clip", 0.5, "a number >= 1 or None"),
        ("penalty_form", "bogus", "one of 'weighted', 'logits_mean'"),
        ("precision", "fp16", "one of 'fp32', 'bf16'"),
        ("relaxation", "yes", "True or False"),
        ("relaxation", 1, "True or False"),
        (
            "compile",
            "no",
            "True, False, 'default', 'reduce-overhead', 'max-autotune' or 'max-autotune-no-cudagraphs'",
        ),
        ("relax_log_c", "big", "a number, 'auto' or None"),
        ("relax_c_quantile", 1.0, "a number in (0, 1)"),
        ("relax_c_quantile", 0, "a number in (0, 1)"),
        ("ent_coef", "auto_x", "a number > 0, 'auto' or 'auto_<initial value > 0>'"),
        ("ent_coef", 0, "a number > 0, 'auto' or 'auto_<initial value > 0>'"),
        ("ent_coef", "auto_0", "a number > 0, 'auto' or 'auto_<initial value > 0>'"),  # SB3 asserted
        ("ent_coef", "auto_0.0e3", "a number > 0, 'auto' or 'auto_<initial value > 0>'"),
        ("behavior_pretrain_steps", -1, "an integer >= 0"),
        ("seed", -1, "an integer in [0, 4294967295] or None"),
        ("policy_kwargs", "dict(net_arch=[8])", "a dict or None"),
    ],
)
def test_bad_values_name_parameter_value_and_what_is_allowed(name, value, allowed):
    with pytest.raises(HyperparameterError) as exc:
        check_hyperparams("rcql", {name: value})
    assert str(exc.value) == f"hyperparameter {name}={value!r} is invalid: {name} must be {allowed}"
    assert isinstance(exc.value, ValueError)


@pytest.mark.parametrize(
    "name, value",
    [
        ("cql_alpha", 10),  # an int where a float belongs
        ("cql_alpha", 0.0),
        ("gamma", 1.0),
        ("relax_log_c", None),
        ("relax_log_c", "auto"),
        ("relax_log_c", -3.5),
        ("relax_c_quantile", 0.5),
        ("ent_coef", "auto"),
        ("ent_coef", "auto_0.1"),
        ("ent_coef", "auto_.5"),
        ("ent_coef", "auto_1e-3"),
        ("ent_coef", 0.2),
        ("target_entropy", "auto"),
        ("target_entropy", -3.0),
        ("compile", False),
        ("compile", "max-autotune-no-cudagraphs"),
        ("weight_clip", None),
        ("seed", None),
        ("precision", "bf16"),
        ("compile", False),
        ("behavior_pretrain_steps", 0),
        ("policy_kwargs", {"net_arch": [8]}),
    ],
)
def test_good_values_pass_unchanged(name, value):
    assert check_hyperparams("rcql", {name: value})[name] is value


def test_whole_floats_become_ints_only_when_asked():
    # rl-zoo configs and -params write step counts as 1e4
    assert check_hyperparams("rcql", {"behavior_pretrain_steps": 1e4}, coerce=True) == {
        "behavior_pretrain_steps": 10000
    }
    with pytest.raises(HyperparameterError, match="behavior_pretrain_steps"):
        check_hyperparams("rcql", {"behavior_pretrain_steps": 1e4})
    with pytest.raises(HyperparameterError, match="n_timesteps"):
        check_hyperparams("bc", {"n_timesteps": 2.5}, config=True, coerce=True)


def test_names_outside_the_table_pass_or_are_reported():
    assert check_hyperparams("bc", {"self": 1, "cql_alpha": "not BC's"}) == {
        "self": 1,
        "cql_alpha": "not BC's",
    }
    seen = []
    check_hyperparams("bc", {"cql_alpha": 1.0, "batch_size": 8}, on_unknown=seen.append)
    assert seen == ["cql_alpha"]
    with pytest.raises(ValueError, match="unknown algorithm"):
        hyperparameters("sac")


@pytest.mark.parametrize(
    "cls, kwargs, match",
    [
        (RCQL, {"cql_alpha": -1.0}, "cql_alpha=-1.0"),
        (RCQL, {"batch_size": 0}, "batch_size=0"),
        (RCQL, {"penalty_form": "bogus"}, "penalty_form='bogus'"),
        (RCQL, {"gamma": 2.0}, "gamma=2.0"),
        (BC, {"batch_size": 0}, "batch_size=0"),
        (BC, {"learning_rate": -1.0}, "learning_rate=-1.0"),
    ],
)
def test_constructors_check_before_building(cls, kwargs, match, monkeypatch):
    # nothing is built: the dataset is never looked at
    monkeypatch.setattr(cls, "_setup_model", lambda self: pytest.fail("built before the check"))
    with pytest.raises(HyperparameterError, match=match):
        cls("MlpPolicy", gym.make("Hopper-v5"), dataset="never/loaded-v0", **kwargs)


@pytest.mark.parametrize(
    "cls, kwargs, message",
    [
        (
            RCQL,
            {"learning_starts": 100},
            "RCQL() got an unexpected keyword argument 'learning_starts': it is an online setting of "
            "SB3's SAC, and RCQL trains from the dataset without env steps; pass it to "
            "model.finetune(total_timesteps, learning_starts=...) instead",
        ),
        (RCQL, {"train_freq": 1}, "pass it to model.finetune(total_timesteps, train_freq=...) instead"),
        (RCQL, {"use_sde": True}, "without env steps, so it has no use here"),
        (BC, {"learning_starts": 100}, "BC trains from the dataset without env steps, so it has no use here"),
        (RCQL, {"cql_alph": 1.0}, "unexpected keyword argument 'cql_alph': did you mean 'cql_alpha'?"),
        (RCQL, {"weight_temprature": 1.0}, "did you mean 'weight_temperature'?"),
        (BC, {"zzz": 1}, "BC() got an unexpected keyword argument 'zzz': it takes policy, env, dataset,"),
    ],
)
def test_unknown_keywords_say_where_they_belong(cls, kwargs, message, monkeypatch):
    monkeypatch.setattr(cls, "_setup_model", lambda self: pytest.fail("built before the check"))
    with pytest.raises(TypeError) as exc:
        cls("MlpPolicy", gym.make("Hopper-v5"), dataset="never/loaded-v0", **kwargs)
    assert message in str(exc.value)
    assert "_init_setup_model" not in str(exc.value)


@pytest.mark.parametrize("cls", [RCQL, BC])
def test_gsde_in_policy_kwargs_is_refused_not_dropped(cls, monkeypatch):
    monkeypatch.setattr(cls, "_setup_model", lambda self: pytest.fail("built before the check"))
    with pytest.raises(
        ValueError, match=rf"^{cls.__name__} does not support gSDE \(policy_kwargs use_sde=True"
    ):
        cls("MlpPolicy", gym.make("Hopper-v5"), dataset="never/loaded-v0", policy_kwargs=dict(use_sde=True))


@pytest.mark.parametrize("cls", [RCQL, BC])
def test_a_foreign_policy_class_or_a_policy_kwargs_typo_is_named(cls, monkeypatch):
    from stable_baselines3.sac.policies import SACPolicy

    monkeypatch.setattr(cls, "_setup_model", lambda self: pytest.fail("built before the check"))
    own = cls.policy_aliases["MlpPolicy"].__name__
    with pytest.raises(TypeError, match=rf'^{cls.__name__} needs its own policy, {own} \("MlpPolicy"\)'):
        cls(SACPolicy, gym.make("Hopper-v5"), dataset="never/loaded-v0")
    typo = rf"policy_kwargs has 'net_arc', which {own} does not take: did you mean 'net_arch'"
    with pytest.raises(TypeError, match=typo):
        cls("MlpPolicy", gym.make("Hopper-v5"), dataset="never/loaded-v0", policy_kwargs=dict(net_arc=[64]))
    # names the policy passes on to its base class are its own too (RCQLPolicy -> SACPolicy)
    if cls is RCQL:
        assert {"net_arch", "log_std_init", "n_critics", "behavior_lr"} <= policy_keyword_names(RCQLPolicy)


@pytest.mark.parametrize("cls", [RCQL, BC])
def test_discrete_action_space_is_one_clear_error(cls):
    with pytest.raises(UnsupportedSpaceError) as exc:
        cls("MlpPolicy", gym.make("CartPole-v1"))
    assert (
        str(exc.value) == f"{cls.__name__} needs a continuous (Box) action space; CartPole-v1 has Discrete(2)"
    )


@pytest.mark.parametrize("cls", [RCQL, BC])
def test_dict_and_image_observations_are_one_clear_error_before_sb3s(cls):
    dict_env = gym.wrappers.TransformObservation(
        gym.make("Pendulum-v1"),
        lambda obs: {"x": obs},
        gym.spaces.Dict({"x": gym.spaces.Box(-8.0, 8.0, (3,))}),
    )
    with pytest.raises(
        UnsupportedSpaceError, match=r"needs flat \(1-D Box\) observations; Pendulum-v1 has Dict"
    ):
        cls("MlpPolicy", dict_env)
    image_env = gym.wrappers.TransformObservation(
        gym.make("Pendulum-v1"),
        lambda obs: np.zeros((8, 8, 3), np.uint8),
        gym.spaces.Box(0, 255, (8, 8, 3), np.uint8),
    )
    with pytest.raises(
        UnsupportedSpaceError, match=r"has Box\(0, 255, \(8, 8, 3\), uint8\).*FlattenObservation"
    ):
        cls("MlpPolicy", image_env)


def test_another_env_with_the_same_spaces_is_a_warning(tiny_dataset_id):
    # the tiny dataset was collected in Hopper-v5 with its default arguments
    env = gym.make("Hopper-v5", terminate_when_unhealthy=False)
    with pytest.warns(
        UserWarning, match=r"collected in Hopper-v5\(\{\}\), and this env is Hopper-v5\(\{\"terminate"
    ):
        RCQL("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=16, policy_kwargs={"net_arch": [8]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        BC("MlpPolicy", gym.make("Hopper-v5", render_mode="rgb_array"), dataset=tiny_dataset_id,
           batch_size=16, policy_kwargs={"net_arch": [8]})  # fmt: skip


def test_pretrain_behavior_works_on_its_own_and_logs_at_an_interval(tiny_dataset_id, tmp_path, capsys):
    env = gym.make("Hopper-v5")
    model = RCQL("MlpPolicy", env, dataset=tiny_dataset_id, verbose=1, **TINY)
    # before learn(): SB3 has set no logger yet; it returns the model, as learn() does
    assert model.pretrain_behavior(n_steps=4, log_interval=2) is model
    out = capsys.readouterr().out
    assert out.count("pretrain/") == 2 and "stored_q_mean" in out

    model = RCQL("MlpPolicy", env, dataset=tiny_dataset_id, behavior_pretrain_steps=6, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.pretrain_behavior(log_interval=2)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["pretrain/steps"]) for r in rows] == [2, 4, 6]
    assert [bool(r["pretrain/stored_q_mean"]) for r in rows] == [False, False, True]
    assert all(r["pretrain/behavior_nll"] for r in rows)
    # learn() does not pre-train again, and its first row is a training row
    model.learn(2, log_interval=2)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and rows[-1]["train/critic_loss"] and not rows[-1]["pretrain/steps"]


def test_pretraining_shows_its_own_progress_bar(tiny_dataset_id, capsys):
    model = RCQL(
        "MlpPolicy", gym.make("Hopper-v5"), dataset=tiny_dataset_id, behavior_pretrain_steps=3, **TINY
    )
    model.learn(2, progress_bar=True)
    out = capsys.readouterr().out
    assert "pre-training" in out and "3/3" in out and "2/2" in out


def test_a_number_that_yaml_read_as_text_gets_the_float_tag_hint():
    import yaml

    value = yaml.safe_load("learning_rate: 1e-3")["learning_rate"]
    assert value == "1e-3"  # PyYAML (YAML 1.1) needs a dot in the mantissa
    with pytest.raises(HyperparameterError, match=r"YAML read 1e-3 as text: write !!float 1e-3"):
        check_hyperparams("rcql", {"cql_alpha": value})
    with pytest.raises(HyperparameterError) as error:
        check_hyperparams("rcql", {"cql_alpha": "three"})
    assert "YAML" not in str(error.value)
    # YAML reads 32 as a number: a string "32" came from Python (or quotes), and !!float would not help
    with pytest.raises(HyperparameterError) as error:
        check_hyperparams("rcql", {"batch_size": "32"})
    assert str(error.value).endswith("(got the string '32': write the number 32, without quotes)")


def test_a_device_torch_does_not_know_is_refused_in_one_sentence():
    with pytest.raises(HyperparameterError, match=r"device='tpu' is not a torch device: use 'auto', 'cpu'"):
        check_hyperparams("rcql", {"device": "tpu"})
    for device in ("auto", "cpu", "cuda", "cuda:1"):  # a CUDA device without CUDA falls back, as in SB3
        check_hyperparams("rcql", {"device": device})
