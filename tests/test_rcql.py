"""RCQL: losses against independent formulas, switches, callbacks, save/load, failure modes."""

from __future__ import annotations

import io
import math
import re
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnNoModelImprovement,
)
from stable_baselines3.common.logger import configure
from torch import nn

import rcql_sb3
from rcql_sb3 import BC, RCQL
from rcql_sb3.data import DatasetError, load_dataset
from rcql_sb3.evaluation import dataset_episode_returns
from rcql_sb3.losses import critic_loss_terms
from rcql_sb3.offline import TrainStats
from rcql_sb3.policies import EnsembleCritic, squashed_gaussian_log_prob

DATA = Path(__file__).parent / "data"

SMALL = dict(
    batch_size=32,
    n_action_samples=4,
    behavior_pretrain_steps=20,
    behavior_refit_freq=50,
    policy_kwargs=dict(net_arch=dict(pi=[32, 32], qf=[32, 32])),
    seed=0,
    device="cpu",
)


@pytest.fixture(scope="module")
def env():
    return gym.make("Hopper-v5")


def make(env, dataset, **kwargs):
    return RCQL("MlpPolicy", env, dataset=dataset, **{**SMALL, **kwargs})


def linear_stacks(critic: EnsembleCritic) -> list[list[nn.Linear]]:
    """Separate nn.Linear stacks holding the same weights as the ensemble (an independent network)."""
    stacks = []
    for j in range(critic.n_critics):
        layers = []
        for weight, bias in zip(critic.weights, critic.biases, strict=True):
            linear = nn.Linear(weight.shape[1], weight.shape[2])
            with th.no_grad():
                linear.weight.copy_(weight[j].T)
                linear.bias.copy_(bias[j, 0])
            layers.append(linear)
        stacks.append(layers)
    return stacks


def plain_q(layers: list[nn.Linear], obs_norm: th.Tensor, actions: th.Tensor) -> th.Tensor:
    x = th.cat([obs_norm, actions], dim=-1)
    for layer in layers[:-1]:
        x = th.relu(layer(x))
    return layers[-1](x).squeeze(-1)


def test_fused_critic_matches_two_separate_critics(env):
    critic = EnsembleCritic(
        env.observation_space,
        env.action_space,
        net_arch=[16, 16],
        features_extractor=nn.Flatten(),
        features_dim=11,
        n_critics=2,
    )
    stacks = linear_stacks(critic)
    obs = th.randn(7, 11)
    actions = th.rand(7, 5, 3) * 2 - 1
    fused = critic.q_repeated(obs, actions)  # (2, 7, 5)
    for j, layers in enumerate(stacks):
        plain = plain_q(layers, obs.unsqueeze(1).expand(-1, 5, -1), actions)
        assert th.allclose(fused[j], plain, atol=1e-5)
    # gradients of the same scalar agree too
    fused.pow(2).sum().backward()
    plain_total = sum(
        plain_q(layers, obs.unsqueeze(1).expand(-1, 5, -1), actions).pow(2).sum() for layers in stacks
    )
    plain_total.backward()
    for layer_idx in range(3):
        for j in range(2):
            assert th.allclose(
                critic.weights[layer_idx].grad[j], stacks[j][layer_idx].weight.grad.T, atol=1e-4
            )
            assert th.allclose(critic.biases[layer_idx].grad[j, 0], stacks[j][layer_idx].bias.grad, atol=1e-4)
    # the SB3 interface: a tuple of (B, 1)
    single = critic(obs, actions[:, 0])
    assert len(single) == 2 and single[0].shape == (7, 1)
    assert th.allclose(single[1].squeeze(-1), fused[1, :, 0], atol=1e-6)


@pytest.mark.parametrize("penalty_form", ["weighted", "logits_mean"])
def test_cql_mode_matches_independent_cqlh_loss(env, tiny_dataset_id, penalty_form):
    """Both switches off: the critic loss is CQL(H)'s, written here from scratch."""
    model = make(
        env,
        tiny_dataset_id,
        relaxation=False,
        optimality_weighting=False,
        cql_alpha=3.0,
        penalty_form=penalty_form,
    )
    data = model.replay_buffer.sample(16)
    g = th.Generator().manual_seed(1)
    n, a_dim = 4, 3
    sampled = th.rand(16, 3 * n, a_dim, generator=g) * 2 - 1
    log_proposal = th.randn(16, 3 * n, generator=g)
    target = th.randn(16, 1, generator=g) * 10
    terms, k_ood, k_data = model.compute_critic_loss(
        data.observations, data.actions, sampled, log_proposal, target, th.ones(16, 1)
    )
    assert th.all(k_ood == 1) and th.all(k_data == 1)
    assert terms["compensation"].item() == 0.0

    extractor = model.critic.features_extractor
    obs_norm = (data.observations - extractor.obs_mean) / extractor.obs_std
    expected = 0.0
    for layers in linear_stacks(model.critic):
        q_data = plain_q(layers, obs_norm, data.actions)
        q_sampled = plain_q(layers, obs_norm.unsqueeze(1).expand(-1, 3 * n, -1), sampled)
        lse = th.logsumexp(q_sampled - log_proposal, dim=1)
        expected = expected + 3.0 * (lse - q_data).mean() + 0.5 * ((q_data - target.squeeze(-1)) ** 2).mean()
    assert th.allclose(terms["critic_loss"], expected, rtol=1e-5, atol=1e-5)


def test_relaxation_factor_range_and_zero_inside_support(env, tiny_dataset_id):
    model = make(env, tiny_dataset_id, relaxation=True)
    behavior = model.policy.behavior_target
    with th.no_grad():
        # A very narrow behavior policy around action 0: density far above C near 0, ~0 far away.
        behavior.mu.weight.zero_()
        behavior.mu.bias.zero_()
        behavior.log_std.weight.zero_()
        behavior.log_std.bias.fill_(-5.0)
    obs = model.replay_buffer.sample(8).observations
    near = th.zeros(8, 1, 3)
    far = th.full((8, 1, 3), 0.9)
    random = th.rand(8, 20, 3) * 2 - 1
    k = model.relaxation_factor(obs, th.cat([near, far, random], dim=1))
    assert th.all(k >= 0) and th.all(k <= 1)
    assert th.all(k[:, 0] == 0)  # π_β' density ≥ C ⇒ k = 0
    assert th.all(k[:, 1] > 0.99)
    # a larger C raises k (stronger penalty), never above 1
    strong = make(env, tiny_dataset_id, relaxation=True, relax_log_c=5.0)
    strong.policy.behavior_target.load_state_dict(behavior.state_dict())
    k_strong = strong.relaxation_factor(obs, th.cat([near, far, random], dim=1))
    assert th.all(k_strong >= k - 1e-6) and th.all(k_strong <= 1)


def test_weighted_penalty_gradient_is_k_times_softmax_and_masses_balance(env, tiny_dataset_id):
    """The default form: ∂/∂Q(a_j) = η·w·p_j·k_j with p CQL(H)'s soft-max, and the compensation pushes
    Q(s, a_D) up by exactly the mass pushed down, so the penalty's gradients sum to zero per state."""
    model = make(env, tiny_dataset_id, relaxation=True, optimality_weighting=False, cql_alpha=2.0)
    g = th.Generator().manual_seed(3)
    batch, m = 6, 9
    q_ood = (th.randn(2, batch, m, generator=g) * 3).requires_grad_(True)
    q_data = (th.randn(2, batch, 1, generator=g) * 3).requires_grad_(True)
    log_proposal = th.randn(batch, m, generator=g)
    k_ood = th.rand(batch, m, generator=g)
    k_data = th.rand(batch, 1, generator=g)
    target = q_data.detach().clone()  # Bellman term has zero gradient here
    ones = th.ones(batch, 1)
    terms = critic_loss_terms(q_data, q_ood, log_proposal, k_ood, k_data, target, ones, model.cql_alpha)
    terms["critic_loss"].backward()
    soft = th.softmax(q_ood.detach() - log_proposal, dim=-1)
    assert th.allclose(q_ood.grad, 2.0 * soft * k_ood / batch, atol=1e-6)
    pushed_down = q_ood.grad.sum(dim=-1, keepdim=True)
    assert th.allclose(q_data.grad, -pushed_down, atol=1e-6)
    # k = 0 everywhere: no penalty gradient at all, only Bellman (zero here)
    q_ood.grad = q_data.grad = None
    zeros = th.zeros_like(k_ood)
    critic_loss_terms(
        q_data, q_ood, log_proposal, zeros, th.zeros_like(k_data), target, ones, model.cql_alpha
    )["critic_loss"].backward()
    assert q_ood.grad.abs().max() < 1e-6 and q_data.grad.abs().max() < 1e-6


def test_compensation_is_zero_without_relaxation_and_not_with_it(env, tiny_dataset_id):
    off = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=True)
    off.learn(30)
    assert all(v == 0.0 for v in [off._train_step(off.replay_buffer.sample(32))["compensation"].item()])
    on = make(env, tiny_dataset_id, relaxation=True, relax_log_c=3.0)
    on.learn(5)
    values = [on._train_step(on.replay_buffer.sample(32))["compensation"].item() for _ in range(3)]
    assert any(v != 0.0 for v in values)


def test_weights_change_the_critic_loss(env, tiny_dataset_id):
    model = make(env, tiny_dataset_id)
    data = model.replay_buffer.sample(16)
    sampled = th.rand(16, 12, 3) * 2 - 1
    log_proposal = th.zeros(16, 12)
    target = th.zeros(16, 1)
    w = th.linspace(0.1, 3.0, 16).unsqueeze(-1)
    uniform, _, _ = model.compute_critic_loss(
        data.observations, data.actions, sampled, log_proposal, target, th.ones(16, 1)
    )
    weighted, _, _ = model.compute_critic_loss(
        data.observations, data.actions, sampled, log_proposal, target, w
    )
    assert not th.isclose(uniform["critic_loss"], weighted["critic_loss"])
    # and the sampled weights are those of the buffer once stored Q is set
    model.learn(1)
    assert model.replay_buffer.has_stored_q
    batch = model.replay_buffer.sample(64)
    assert th.allclose(
        batch.weights.squeeze(-1), th.as_tensor(model.replay_buffer.weights)[batch.indices].float()
    )


def test_learn_changes_parameters_and_logs_every_key(env, tiny_dataset_id, tmp_path):
    model = make(env, tiny_dataset_id)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(200, log_interval=100)
    after = model.policy.state_dict()
    for prefix in ("actor.", "critic.", "critic_target.", "behavior.", "behavior_target."):
        changed = [k for k in after if k.startswith(prefix) and not th.equal(before[k], after[k])]
        assert changed, f"no parameter of {prefix} changed"
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "critic_loss",
        "bellman_error",
        "cql_penalty",
        "compensation",
        "k_policy",
        "k_data",
        "weight_mean",
        "weight_max",
        "behavior_nll",
        "q_data",
        "actor_loss",
        "ent_coef",
        "ent_coef_loss",
        "entropy",
        "learning_rate",  # SAC's key, the critics' rate
    ):
        assert f"train/{key}" in header, key
    assert model.num_timesteps == 200


def test_refit_callback_fires_every_refit_freq(env, tiny_dataset_id, monkeypatch):
    model = make(env, tiny_dataset_id, behavior_refit_freq=40)
    calls = []
    original = model.policy.sync_behavior_target

    def spy():
        calls.append(model.num_timesteps)
        original()

    monkeypatch.setattr(model.policy, "sync_behavior_target", spy)
    model.learn(130)
    # once after pre-training (step 0), then at 40, 80, 120
    assert calls == [0, 40, 80, 120]
    # continuing keeps the schedule on the model's step count
    model.learn(50, reset_num_timesteps=False)
    assert calls[-1] == 160


def test_refit_refreshes_stored_q_and_behavior_copy(env, tiny_dataset_id):
    model = make(env, tiny_dataset_id, behavior_refit_freq=25)
    model.learn(24)
    q_before = model.replay_buffer.stored_q.copy()
    assert not all(
        th.equal(a, b)
        for a, b in zip(
            model.policy.behavior.parameters(), model.policy.behavior_target.parameters(), strict=True
        )
    )
    model.learn(1, reset_num_timesteps=False)
    assert not np.allclose(q_before, model.replay_buffer.stored_q)
    assert all(
        th.equal(a, b)
        for a, b in zip(
            model.policy.behavior.parameters(), model.policy.behavior_target.parameters(), strict=True
        )
    )


def test_save_load_round_trip(env, tiny_dataset_id, tmp_path):
    model = make(env, tiny_dataset_id)
    model.learn(60)
    obs = np.stack([env.observation_space.sample() for _ in range(5)])
    actions, _ = model.predict(obs, deterministic=True)
    path = tmp_path / "rcql.zip"
    model.save(path)
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        assert "policy.pth" in names and "policy.behavior.optimizer.pth" in names
        assert sum(info.file_size for info in archive.infolist()) < 2_000_000
    loaded = RCQL.load(path, env=env, device="cpu")
    assert loaded.replay_buffer is None
    loaded_actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions, loaded_actions, atol=1e-6)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key
    assert loaded.cql_alpha == model.cql_alpha and loaded.weight_temperature == model.weight_temperature
    assert loaded.dataset_info == model.dataset_info
    opt_a = model.policy.behavior.optimizer.state_dict()["state"]
    opt_b = loaded.policy.behavior.optimizer.state_dict()["state"]
    assert th.equal(opt_a[0]["exp_avg"], opt_b[0]["exp_avg"])
    with pytest.raises(ValueError, match="dataset"):
        loaded.learn(5)
    # continue training with the dataset
    resumed = RCQL.load(path, env=env, device="cpu", dataset=tiny_dataset_id)
    resumed.learn(10, reset_num_timesteps=False)
    assert resumed.num_timesteps == 70
    # the stored Q is rebuilt from the critics, but π_β' stays the step-50 refit's until the step-100 one
    assert resumed.replay_buffer.has_stored_q
    for key, value in model.policy.behavior_target.state_dict().items():
        assert th.equal(value, resumed.policy.behavior_target.state_dict()[key]), key


def test_actor_and_behavior_learning_rates_may_be_schedules(env, tiny_dataset_id, tmp_path):
    model = make(env, tiny_dataset_id, actor_learning_rate=lambda p: 1e-4 * p, behavior_lr=lambda p: 1e-3 * p)
    assert model.policy.behavior.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)  # pre-training's
    model.learn(10)
    progress = 1 / 10  # remaining before the last of 10 steps
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * progress)
    assert model.ent_coef_optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * progress)
    assert model.policy.behavior.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * progress)
    model.save(tmp_path / "scheduled.zip")
    loaded = RCQL.load(tmp_path / "scheduled.zip", env=env, dataset=tiny_dataset_id)
    assert loaded.actor_lr_schedule(0.5) == pytest.approx(5e-5)
    loaded.learn(5)


def test_sb3_callbacks_fire_at_gradient_step_counts(env, tiny_dataset_id, tmp_path):
    model = make(env, tiny_dataset_id)
    eval_env = gym.wrappers.TimeLimit(gym.make("Hopper-v5"), max_episode_steps=20)

    class Counter(BaseCallback):
        def __init__(self):
            super().__init__()
            self.steps = []
            self.hooks = []

        def _on_rollout_start(self):
            self.hooks.append("start")

        def _on_step(self):
            self.steps.append(self.num_timesteps)
            self.hooks.append("step")
            return True

        def _on_rollout_end(self):
            self.hooks.append("end")

    counter = Counter()
    stop = StopTrainingOnNoModelImprovement(max_no_improvement_evals=100, min_evals=100)
    evaluation = EvalCallback(
        eval_env, eval_freq=25, n_eval_episodes=1, log_path=str(tmp_path), callback_after_eval=stop
    )
    checkpoint = CheckpointCallback(save_freq=40, save_path=str(tmp_path / "ckpt"), name_prefix="rcql")
    model.learn(100, callback=CallbackList([counter, evaluation, checkpoint]), progress_bar=True)
    assert counter.steps == list(range(1, 101))
    assert (
        counter.hooks == ["start", "step", "end"] * 100
    )  # one "rollout" per gradient step, as SAC's train_freq=1
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [25, 50, 75, 100]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["rcql_40_steps.zip", "rcql_80_steps.zip"]


def test_every_logger_row_has_all_of_the_train_values_or_none(env, tiny_dataset_id, tmp_path):
    """An evaluation's dump between logging intervals takes no train/ value (learning rates, a refit's C
    and stored Q) from the next row with the losses: a row has them all or none."""
    from stable_baselines3.common.logger import KVWriter, Logger

    class Rows(KVWriter):
        def __init__(self):
            self.rows = []

        def write(self, key_values, key_excluded, step=0):
            self.rows.append((step, {k for k in key_values if k.startswith("train/")}))

    model = make(env, tiny_dataset_id, behavior_refit_freq=7)
    rows = Rows()
    model.set_logger(Logger(None, [rows]))
    eval_env = gym.wrappers.TimeLimit(gym.make("Hopper-v5"), max_episode_steps=5)
    model.learn(20, callback=EvalCallback(eval_env, eval_freq=3, n_eval_episodes=1), log_interval=10)
    full = {"train/critic_loss", "train/learning_rate", "train/actor_learning_rate", "train/relax_log_c"}
    full |= {"train/stored_q_mean", "train/n_updates"}
    train_rows = [(step, keys) for step, keys in rows.rows if keys]
    assert [step for step, _ in train_rows] == [
        10,
        20,
    ]  # the interval's dumps, not the evaluations' (3, 6, ...)
    assert all(full <= keys for _, keys in train_rows)  # refits at 7 and 14: each in the next row
    assert len(rows.rows) > len(train_rows)  # the evaluations dumped their own rows


def test_learn_measures_its_pretraining_without_saving_it(env, tiny_dataset_id, tmp_path):
    import json
    import zipfile

    model = make(env, tiny_dataset_id, behavior_pretrain_steps=200)
    assert model.pretrain_time_s == 0.0
    model.learn(1)
    first = model.pretrain_time_s
    model.learn(1, reset_num_timesteps=False)  # pre-trained already: nothing before its first step
    assert first > 0 and model.pretrain_time_s < first / 10
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert "pretrain_time_s" not in json.loads(archive.read("data"))
    assert RCQL.load(tmp_path / "model.zip").pretrain_time_s == 0.0


def test_callbacks_find_the_losses_of_the_latest_dump_in_last_train_stats(env, tiny_dataset_id):
    class Peek(BaseCallback):
        seen = {}

        def _on_step(self):
            self.seen[self.num_timesteps] = dict(self.model.last_train_stats)
            return True

    model = make(env, tiny_dataset_id)
    assert model.last_train_stats == {}
    model.learn(25, callback=Peek(), log_interval=10)
    assert Peek.seen[9] == {} and Peek.seen[10] == Peek.seen[19] != {}
    assert {"train/critic_loss", "train/actor_loss", "train/cql_penalty"} <= set(Peek.seen[10])
    # and what train() records directly, not only the averaged losses
    assert Peek.seen[10]["train/learning_rate"] == pytest.approx(model.learning_rate)
    assert Peek.seen[10]["train/n_updates"] == 10
    assert Peek.seen[20] != Peek.seen[10] and model.last_train_stats != Peek.seen[20]  # + the end's dump


def test_callback_returning_false_stops_training(env, tiny_dataset_id):
    class StopAt(BaseCallback):
        def _on_step(self):
            return self.num_timesteps < 7

        def _on_rollout_end(self):
            self.ended = self.num_timesteps

    model = make(env, tiny_dataset_id)
    stop = StopAt()
    model.learn(100, callback=stop)
    assert model.num_timesteps == 7
    assert stop.ended == 6  # the stopped step's rollout does not end, as in SAC's collect_rollouts


def test_non_finite_loss_names_step_and_term(env, tiny_dataset_id):
    model = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False)
    model.learn(3)
    with th.no_grad():
        model.critic.weights[-1].fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"critic_loss.*step 4"):
        model.learn(5, reset_num_timesteps=False)


def test_dataset_env_mismatch_is_a_clear_error(tiny_dataset_id):
    with pytest.raises(ValueError, match="(?i)observation|shape|space"):
        RCQL("MlpPolicy", gym.make("HalfCheetah-v5"), dataset=tiny_dataset_id, **SMALL)


def test_bad_hyperparameters_are_rejected(env, tiny_dataset_id):
    with pytest.raises(ValueError, match="precision"):
        make(env, tiny_dataset_id, precision="fp16")
    with pytest.raises(ValueError, match="weight_temperature"):
        make(env, tiny_dataset_id, weight_temperature=0.0)
    with pytest.raises(ValueError, match=r"relax_alpha=0\.0 is invalid: relax_alpha must be a number > 0"):
        make(env, tiny_dataset_id, relax_alpha=0.0)
    with pytest.raises(ValueError, match="penalty_form"):
        make(env, tiny_dataset_id, penalty_form="median")


@pytest.mark.parametrize("cls", [RCQL, BC])
def test_save_is_all_or_nothing(cls, env, tiny_dataset_id, tmp_path, monkeypatch):
    import stable_baselines3.common.base_class as base_class

    model = cls("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=16, seed=0, device="cpu")
    model.save(tmp_path / "model")  # no suffix: SB3 adds .zip, and so does the move into place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]
    before = (tmp_path / "model.zip").read_bytes()
    real = base_class.save_to_zip_file

    def interrupted(save_path, *args, **kwargs):  # Ctrl-C half-way through writing the zip
        with open(save_path, "wb") as f:
            f.write(before[: len(before) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(base_class, "save_to_zip_file", interrupted)
    model.learning_rate = 1e-5  # something new to save
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path / "model.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]  # no partial file left
    assert (tmp_path / "model.zip").read_bytes() == before  # the previous model, whole
    monkeypatch.setattr(base_class, "save_to_zip_file", real)
    model.save(str(tmp_path / "model.zip"))
    assert cls.load(tmp_path / "model.zip").learning_rate == 1e-5
    buffer = io.BytesIO()  # a file object is written directly
    model.save(buffer)
    assert buffer.getvalue()[:2] == b"PK"
    (tmp_path / "taken.zip").mkdir()  # a folder of that name: SB3 saves beside it, and says so
    with pytest.warns(UserWarning, match=r"is a folder. Will save instead to .*taken.zip_2"):
        model.save(tmp_path / "taken")
    assert cls.load(tmp_path / "taken.zip_2").learning_rate == 1e-5


def test_load_checks_the_hyperparameters_it_replaces(env, tiny_dataset_id, tmp_path):
    make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False).save(tmp_path / "m")
    for bad, name in ((dict(cql_alpha=-100.0), "cql_alpha"), (dict(relax_log_c="autp"), "relax_log_c")):
        with pytest.raises(ValueError, match=name):
            RCQL.load(tmp_path / "m", env=env, dataset=tiny_dataset_id, **bad)
    loaded = RCQL.load(tmp_path / "m", env=env, cql_alpha=2.0, custom_objects={"learning_rate": 0.0})
    assert loaded.cql_alpha == 2.0 and loaded.learning_rate == 0.0  # SB3's idiom stays unchecked
    with pytest.raises(ValueError, match="batch_size"):
        BC.load(tmp_path / "m", batch_size=0)


def test_tensorboard_log_without_tensorboard_fails_before_the_dataset_is_read(env, tmp_path, monkeypatch):
    from rcql_sb3 import params
    from rcql_sb3.params import HyperparameterError

    monkeypatch.setattr(params, "tensorboard_installed", lambda: False)
    missing = "nobody/nothing-v0"  # reading it would raise FileNotFoundError: the check comes first
    for cls in (RCQL, BC):
        with pytest.raises(
            ImportError, match=r"tensorboard_log='tb' needs tensorboard.*pip install tensorboard"
        ):
            cls("MlpPolicy", env, dataset=missing, tensorboard_log="tb")
    with pytest.raises(HyperparameterError, match="tensorboard_log=5 is invalid"):  # the type first
        RCQL("MlpPolicy", env, dataset=missing, tensorboard_log=5)
    BC("MlpPolicy", env, device="cpu").save(tmp_path / "bc")
    with pytest.raises(ImportError, match="needs tensorboard"):
        BC.load(tmp_path / "bc", tensorboard_log=tmp_path / "tb")
    monkeypatch.setattr(params, "tensorboard_installed", lambda: True)
    assert BC.load(tmp_path / "bc", tensorboard_log="tb").tensorboard_log == "tb"
    with pytest.raises(FileNotFoundError, match=missing):
        RCQL("MlpPolicy", env, dataset=missing, tensorboard_log="tb")


def test_sb3_users_trip_ups_fail_at_once_and_say_what_to_do(env, tiny_dataset_id, tmp_path):
    """Found by an SB3-API probe: each of these used to fail late (after the behavior pre-training) or
    with SB3's bare assertion, or pass silently."""
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    model = make(env, tiny_dataset_id)
    model.save(tmp_path / "m")
    # a typo of load's one keyword offline users must get right: refused, not set as an attribute
    with pytest.raises(TypeError, match="'datset'.*did you mean 'dataset'"):
        RCQL.load(tmp_path / "m", datset=tiny_dataset_id)
    # a device torch does not know: the constructor's sentence, not torch's list of backends mid-load
    with pytest.raises(ValueError, match=r"device='tpu' is not a torch device: use 'auto', 'cpu'"):
        RCQL.load(tmp_path / "m", device="tpu")
    # a dataset but no env: SB3's _setup_learn asserted "You must set the environment"
    loaded = RCQL.load(tmp_path / "m", dataset=tiny_dataset_id)
    with pytest.raises(
        ValueError, match=r"has no env: pass env='Hopper-v5' to RCQL.load\(path, env='Hopper-v5'"
    ):
        loaded.learn(2)
    # StopTrainingOnMaxEpisodes, even inside a list: refused before the pre-training, not at step 1
    stop = CallbackList([CheckpointCallback(10, str(tmp_path)), StopTrainingOnMaxEpisodes(1)])
    fresh = make(env, tiny_dataset_id)
    with pytest.raises(ValueError, match="StopTrainingOnMaxEpisodes counts episodes"):
        fresh.learn(2, callback=stop)
    assert fresh.needs_pretraining  # nothing ran
    # ... nor was anything reset: a trained model's step counter is left as it was
    trained = RCQL.load(tmp_path / "m", env=env, dataset=tiny_dataset_id).learn(2)
    steps = trained.num_timesteps
    with pytest.raises(ValueError, match="StopTrainingOnMaxEpisodes counts episodes"):
        trained.learn(2, callback=[StopTrainingOnMaxEpisodes(1)])
    assert trained.num_timesteps == steps > 0
    # a setting of finetune alone, given to the constructor or to load: where it goes (load would
    # have set it unchecked, for the next finetune to fail on after resetting the step counter)
    for call in (
        lambda: make(env, tiny_dataset_id, offline_fraction=0.3),
        lambda: RCQL.load(tmp_path / "m", offline_fraction=5),
    ):
        with pytest.raises(
            TypeError,
            match=r"'offline_fraction': .*model\.finetune\(total_timesteps, offline_fraction=\.\.\.\)",
        ):
            call()
    # a saved static buffer brings its dataset's reference scores with it
    model.save_replay_buffer(tmp_path / "buffer")
    other = make(env, tiny_dataset_id)
    other.dataset_info = type(other.dataset_info)()  # as if trained on data without reference scores
    other.load_replay_buffer(tmp_path / "buffer")
    assert other.dataset_info == model.dataset_info and other.dataset_info.ref_max_score is not None


def test_second_probe_set_dataset_callbacks_and_load_keywords(env, tiny_dataset_id, tmp_path):
    """Found by a second SB3-user probe (2026-12-23): each passed silently or failed late or bare."""
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    # a model given its dataset later standardises by it, as one given it in the constructor
    given = make(env, tiny_dataset_id)
    later = RCQL("MlpPolicy", env, **SMALL)
    later.set_dataset(tiny_dataset_id)
    for model in (given, later):
        extractor = model.policy.actor.features_extractor
        assert th.allclose(extractor.obs_mean, th.as_tensor(model.replay_buffer.obs_mean, dtype=th.float32))
        assert not th.allclose(extractor.obs_std, th.ones_like(extractor.obs_std))
    # a trained one keeps the statistics its networks learned with
    given.learn(2)
    kept = given.policy.actor.features_extractor.obs_mean.clone()
    other = {"observations": np.zeros((40, 11)) + 5.0, "actions": np.zeros((40, 3)), "rewards": np.zeros(40),
             "terminals": np.zeros(40), "timeouts": np.eye(1, 40, 39)[0]}  # fmt: skip
    given.set_dataset(other)
    assert th.equal(given.policy.actor.features_extractor.obs_mean, kept)
    # learn(N, callback) copied to finetune, whose second argument is the env
    with pytest.raises(TypeError, match=r"got a callback \(CheckpointCallback\) as its env argument"):
        given.finetune(5, CheckpointCallback(10, str(tmp_path)))
    # an EvalCallback's callback_on_new_best is searched too, before the pre-training
    fresh = make(env, tiny_dataset_id)
    evaluation = EvalCallback(env, callback_on_new_best=StopTrainingOnMaxEpisodes(1), eval_freq=2)
    with pytest.raises(ValueError, match="StopTrainingOnMaxEpisodes counts episodes"):
        fresh.learn(2, callback=evaluation)
    assert fresh.needs_pretraining
    # SAC's online settings in load: refused with where they go, not set as an attribute nothing reads
    given.save(tmp_path / "m")
    with pytest.raises(TypeError, match=r"load\(\) got the keyword argument 'buffer_size'.*model.finetune"):
        RCQL.load(tmp_path / "m", env=env, buffer_size=10)


def test_an_env_is_checked_in_one_sentence(tiny_dataset_id):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from rcql_sb3.params import UnsupportedSpaceError

    for env in ("CartPole-v1", gym.make("CartPole-v1")):  # an id is made and checked as an instance is
        with pytest.raises(
            UnsupportedSpaceError, match="RCQL needs a continuous .Box. action space; CartPole"
        ):
            RCQL("MlpPolicy", env, dataset=tiny_dataset_id, **SMALL)
    with pytest.raises(ValueError, match=r"needs an env .* pass env=gym.make\('Hopper-v5'\), or 'Hopper-v5'"):
        RCQL("MlpPolicy", None, dataset=tiny_dataset_id, **SMALL)  # the dataset says which
    with pytest.raises(ValueError, match=r"pass env=gym.make\(<the dataset's env id>\)"):
        BC("MlpPolicy", None, dataset="nobody/nothing-v0")  # one it cannot tell (not on this machine)
    assert RCQL("MlpPolicy", "Hopper-v5", dataset=tiny_dataset_id, **SMALL).env.num_envs == 1
    with pytest.warns(UserWarning, match="VecNormalize"):
        model = RCQL("MlpPolicy", VecNormalize(make_vec_env("Hopper-v5")), dataset=tiny_dataset_id, **SMALL)
    with pytest.warns(UserWarning, match="VecNormalize"):  # set_env checks as the constructor does
        model.set_env(VecNormalize(make_vec_env("Hopper-v5")))
    model.set_env("Hopper-v5")  # and takes an id as the constructor does
    # a seed drawn from a numpy array of seeds: taken as the int it is (SB3 passes it to random.seed)
    for cls in (RCQL, BC):
        assert (
            cls("MlpPolicy", "Hopper-v5", dataset=tiny_dataset_id, batch_size=16, seed=np.int64(3)).seed == 3
        )
    with pytest.raises(UnsupportedSpaceError, match="CartPole"):
        model.set_env("CartPole-v1")


def test_a_custom_features_extractor_gets_raw_observations_and_learns(env, tiny_dataset_id):
    from stable_baselines3.common.torch_layers import FlattenExtractor

    kwargs = dict(SMALL, policy_kwargs=dict(net_arch=[32, 32], features_extractor_class=FlattenExtractor))
    with pytest.warns(UserWarning, match="FlattenExtractor is not a NormalizedFlattenExtractor"):
        model = RCQL("MlpPolicy", env, dataset=tiny_dataset_id, **kwargs)
    model.learn(5)  # the pre-training's SARSA critics too (optimality weighting on)
    assert model.num_timesteps == 5


def test_cql_mode_has_no_behavior_work(env, tiny_dataset_id, monkeypatch):
    model = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False)
    monkeypatch.setattr(model, "pretrain_behavior", lambda *a, **k: pytest.fail("CQL must not pretrain π_ψ"))
    model.learn(10)
    stats = model._train_step(model.replay_buffer.sample(32))
    assert "behavior_nll" not in stats and "k_policy" not in stats


def test_bf16_on_a_cpu_without_bf16_units_warns_that_fp32_is_faster(env, tiny_dataset_id, monkeypatch):
    import warnings

    from rcql_sb3 import hardware

    monkeypatch.setattr(hardware, "cpu_flags", lambda: ["avx512f", "avx512bw"])
    assert hardware.cpu_lacks_bf16()
    monkeypatch.setattr(hardware, "cpu_flags", lambda: ["avx512f", "avx512_bf16"])
    assert not hardware.cpu_lacks_bf16()
    monkeypatch.setattr(hardware, "cpu_flags", lambda: [])  # AVX2 only: no AVX-512 or AMX flag at all
    assert hardware.cpu_lacks_bf16() and hardware.cpu_lacks_avx512()
    monkeypatch.setattr(hardware, "cpu_flags", lambda: None)  # unknown (not Linux): no claim
    assert not hardware.cpu_lacks_bf16() and not hardware.cpu_lacks_avx512()

    monkeypatch.setattr(rcql_sb3.rcql, "cpu_lacks_bf16", lambda: True)
    with pytest.warns(UserWarning, match="precision='fp32' is the faster choice on this machine"):
        make(env, tiny_dataset_id, precision="bf16")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make(env, tiny_dataset_id)  # fp32: nothing to say
    monkeypatch.setattr(rcql_sb3.rcql, "cpu_lacks_bf16", lambda: False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make(env, tiny_dataset_id, precision="bf16")


def test_bf16_model_saves_loads_and_predicts(env, tiny_dataset_id, tmp_path):
    model = make(env, tiny_dataset_id, precision="bf16")
    model.learn(20)
    obs = np.stack([env.observation_space.sample() for _ in range(3)])
    actions, _ = model.predict(obs, deterministic=True)
    assert np.all(np.isfinite(actions))
    model.save(tmp_path / "bf16.zip")
    loaded = RCQL.load(tmp_path / "bf16.zip", env=env, device="cpu")
    assert loaded.precision == "bf16"
    np.testing.assert_allclose(actions, loaded.predict(obs, deterministic=True)[0], atol=1e-6)
    for p in loaded.policy.parameters():
        assert p.dtype == th.float32  # fp32 master weights


def test_bc_learns_saves_and_predicts(env, tiny_dataset_id, tmp_path):
    model = BC("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=32, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    first = model.replay_buffer.sample(256)
    mean, log_std, _ = model.policy.actor.get_action_dist_params(first.observations)
    model.learn(300, log_interval=100)
    mean2, _, _ = model.policy.actor.get_action_dist_params(first.observations)
    before = (th.tanh(mean) - first.actions).pow(2).mean()
    after = (th.tanh(mean2) - first.actions).pow(2).mean()
    assert after < before
    assert "train/bc_loss" in (tmp_path / "progress.csv").read_text().splitlines()[0]
    obs = first.observations[:4].numpy()
    actions, _ = model.predict(obs, deterministic=True)
    # deterministic BC: no sampling from the untrained log-std head, as TD3's predict
    np.testing.assert_array_equal(actions, model.predict(obs, deterministic=False)[0])
    model.save(tmp_path / "bc.zip")
    loaded = BC.load(tmp_path / "bc.zip", env=env, device="cpu")
    np.testing.assert_allclose(actions, loaded.predict(obs, deterministic=True)[0], atol=1e-6)


def test_bc_trains_on_observations_and_actions_alone_and_offline_rl_refuses_them(
    env, tiny_d4rl_mapping, tmp_path
):
    from rcql_sb3.params import HyperparameterError

    def leave_out(*names):
        return {k: v for k, v in tiny_d4rl_mapping.items() if k not in names}

    without = leave_out("rewards")
    bare = leave_out("rewards", "terminals", "timeouts", "next_observations")  # (s, a) pairs, as demos
    variants = {
        "full": tiny_d4rl_mapping,
        "no rewards": without,
        "no terminals": leave_out("terminals"),
        "terminals alone": leave_out("rewards", "timeouts", "next_observations"),
        "bare": bare,
    }
    # each built and trained in turn: the seed sets the global generators that learn draws from
    models = {
        name: BC("MlpPolicy", env, dataset=data, batch_size=32, seed=0, device="cpu").learn(20)
        for name, data in variants.items()
    }
    # BC reads only observations and actions: with the same seed it trains the same network on each
    # form, none of them losing a row
    n = len(tiny_d4rl_mapping["actions"])
    for name, model in models.items():
        assert model.replay_buffer.size() == n, name
        for a, b in zip(models["full"].policy.parameters(), model.policy.parameters(), strict=True):
            th.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    flags = {name: (m.replay_buffer.has_rewards, m.replay_buffer.has_episodes) for name, m in models.items()}
    assert flags == {
        "full": (True, True),
        "no rewards": (False, True),
        "no terminals": (True, False),
        "terminals alone": (False, False),
        "bare": (False, False),
    }
    # the model says it too, saved and loaded: what a BC policy was trained from is in its zip
    assert {
        name: (m.dataset_info.has_rewards, m.dataset_info.has_episodes) for name, m in models.items()
    } == flags
    for name in ("full", "bare"):
        models[name].save(tmp_path / name)
        loaded = BC.load(tmp_path / f"{name}.zip", device="cpu")
        assert (loaded.dataset_info.has_rewards, loaded.dataset_info.has_episodes) == flags[name], name
    # nothing in the bare form is taken for a successor: every transition is its own cut episode
    bare_data = load_dataset(bare, rewards_required=False)
    assert bare_data.truncations.all() and not bare_data.terminations.any()
    np.testing.assert_array_equal(bare_data.next_observations, bare_data.observations)

    with pytest.raises(DatasetError, match="no 'rewards' array, which offline RL learns from"):
        RCQL("MlpPolicy", env, dataset=without, device="cpu")
    with pytest.raises(DatasetError, match="no 'terminals' / 'terminations' array"):
        RCQL("MlpPolicy", env, dataset=leave_out("terminals"), device="cpu")
    with pytest.raises(DatasetError, match="built from a dataset without rewards"):
        RCQL("MlpPolicy", env, dataset=models["no rewards"].replay_buffer, device="cpu")
    with pytest.raises(DatasetError, match="does not say where its episodes end"):
        RCQL("MlpPolicy", env, dataset=models["no terminals"].replay_buffer, device="cpu")
    with pytest.raises(DatasetError, match="does not say where its episodes end"):
        RCQL(
            "MlpPolicy",
            env,
            dataset=load_dataset(leave_out("terminals"), rewards_required=False),
            device="cpu",
        )
    with pytest.raises(DatasetError, match="has no rewards"):
        dataset_episode_returns(load_dataset(without, rewards_required=False))
    with pytest.raises(HyperparameterError, match="'rewards_required', which the algorithm"):
        RCQL("MlpPolicy", env, dataset=without, dataset_kwargs=dict(rewards_required=False))


def test_bc_builds_no_state_clusters(env, tiny_dataset_id, monkeypatch):
    from rcql_sb3 import buffers

    def no_clustering(*args, **kwargs):
        raise AssertionError("BC never weights its samples: it needs no state clusters")

    monkeypatch.setattr(buffers, "cluster_states", no_clustering)
    model = BC("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=32, device="cpu")
    assert model.replay_buffer.num_clusters == model.replay_buffer.size()


def test_a_model_zip_keeps_its_dataset_info_as_a_mapping_and_old_zips_load(env, tiny_dataset_id, tmp_path):
    import json

    model = BC("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=32, device="cpu")
    model.save(tmp_path / "new.zip")
    with zipfile.ZipFile(tmp_path / "new.zip") as archive:
        saved = json.loads(archive.read("data"))["dataset_info"]
    assert saved["dataset_id"] == tiny_dataset_id and saved["n_transitions"] == model.replay_buffer.size()
    assert BC.load(tmp_path / "new.zip").dataset_info == model.dataset_info
    # a zip written before DatasetInfo: the four-key dict
    with zipfile.ZipFile(tmp_path / "new.zip") as src, zipfile.ZipFile(tmp_path / "old.zip", "w") as dst:
        for item in src.infolist():
            content = src.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                data["dataset_info"] = {
                    k: saved[k] for k in ("dataset_id", "env_id", "ref_min_score", "ref_max_score")
                }
                content = json.dumps(data).encode()
            dst.writestr(item, content)
    old = BC.load(tmp_path / "old.zip")
    assert (
        old.dataset_info.ref_max_score == model.dataset_info.ref_max_score
        and old.dataset_info.env_id == "Hopper-v5"
    )


def test_uniform_density_default_for_c(env, tiny_dataset_id):
    model = make(env, tiny_dataset_id)
    assert math.isclose(model._log_c, -3 * math.log(2.0))


def test_auto_relax_c_is_the_quantile_of_behavior_density_at_data_actions(env, tiny_dataset_id, tmp_path):
    """relax_log_c="auto": after pre-training (and at every refit) log C is the q-quantile of
    log π_β'(a|s) over the dataset, so a share q of the data actions has k > 0."""
    model = make(env, tiny_dataset_id, relax_log_c="auto", relax_c_quantile=0.25, behavior_refit_freq=10)
    before = model.log_c
    model.learn(10)  # pre-training syncs π_β' and sets C; the refit at step 10 re-derives it
    buffer = model.replay_buffer
    idx = th.arange(buffer.size())
    batch = buffer.get_samples(idx)
    obs, actions = batch.observations, batch.actions
    with th.no_grad():
        mean, log_std, _ = model.policy.behavior_target.get_action_dist_params(obs)
        log_density = squashed_gaussian_log_prob(mean, log_std, actions)
    assert model.log_c != before
    assert model.log_c == pytest.approx(float(th.quantile(log_density, 0.25)), rel=1e-5, abs=1e-5)
    k = model.relaxation_factor(obs, actions.unsqueeze(1)).squeeze(-1)
    share_penalised = float((k > 0).float().mean())
    assert share_penalised == pytest.approx(0.25, abs=2.0 / buffer.size())
    model.save(tmp_path / "auto.zip")  # a loaded model keeps its data-derived C
    assert RCQL.load(tmp_path / "auto.zip", device="cpu").log_c == model.log_c


def test_clipped_actions_on_the_bounds_are_warned_of_when_k_uses_them(
    env, tiny_dataset_id, tiny_d4rl_mapping
):
    """Most values on ±1 (a clipped Gaussian's actions, as PPO's): k's density threshold then tells the
    bounds from the interior, so a relaxed model warns; CQL mode, which has no k, does not."""
    clipped = dict(tiny_d4rl_mapping, actions=np.clip(3.0 * tiny_d4rl_mapping["actions"], -1.0, 1.0))
    share = float((np.abs(clipped["actions"]) == 1.0).mean())
    assert share > 0.5
    with pytest.warns(
        UserWarning, match=rf"{share:.0%} of the dataset's action values lie on the action bounds"
    ):
        model = make(env, clipped)
    with pytest.warns(UserWarning, match="on the action bounds"):  # set_dataset attaches the same way
        model.set_dataset(clipped)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make(env, clipped, relaxation=False, optimality_weighting=False)
        make(env, tiny_dataset_id)  # uniform actions: on the bounds only by chance


def test_dataset_kwargs_are_checked_by_name_before_the_data_is_read(env, tiny_dataset_id, monkeypatch):
    from rcql_sb3.buffers import StaticReplayBuffer
    from rcql_sb3.params import HyperparameterError

    def unreachable(*args, **kwargs):
        raise AssertionError("the dataset was read")

    monkeypatch.setattr(StaticReplayBuffer, "__init__", unreachable)  # from_dataset builds one
    for kwargs, message in [
        ({"dowload": True}, "dataset_kwargs has an unknown key 'dowload': did you mean 'download'?"),
        ({"cluster_size": 3}, "dataset_kwargs sets 'cluster_size', which the model's cluster_size= argument"),
        ({"device": "cpu"}, "dataset_kwargs sets 'device', which the model's device= argument sets"),
        ({"cluster_kwargs": {"fitler_scale": 2.0}}, "cluster_kwargs has an unknown key 'fitler_scale': did "),
        ({"cluster_kwargs": {"cluster_size": 3}}, "cluster_kwargs sets 'cluster_size', which the model's"),
    ]:
        with pytest.raises(HyperparameterError, match=re.escape(message)):
            make(env, tiny_dataset_id, dataset_kwargs=kwargs)
    monkeypatch.undo()
    make(env, tiny_dataset_id, dataset_kwargs={"std_floor": 1e-2, "cluster_kwargs": {"filter_scale": 2.0}})


def test_relax_log_c_rejects_unknown_strings(env, tiny_dataset_id):
    with pytest.raises(ValueError, match="relax_log_c must be a number, 'auto' or None"):
        make(env, tiny_dataset_id, relax_log_c="median")
    with pytest.raises(ValueError, match="relax_c_quantile"):
        make(env, tiny_dataset_id, relax_log_c="auto", relax_c_quantile=1.0)


def test_cql_mode_warm_start_copies_a_bc_actor(env, tiny_dataset_id, monkeypatch):
    """CQL with init_from_behavior: the actor starts from a BC-trained π_ψ built only for that (the model
    keeps no behavior networks); the critics start fresh."""
    warm = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False, init_from_behavior=True)
    assert warm.policy.behavior is None and warm.policy.behavior_target is None
    built = []
    make_behavior = warm.policy.make_behavior
    monkeypatch.setattr(warm.policy, "make_behavior", lambda: built.append(make_behavior()) or built[-1])
    actor_before = {k: v.clone() for k, v in warm.actor.state_dict().items()}
    critic_before = {k: v.clone() for k, v in warm.critic.state_dict().items()}
    warm.learn(0)  # pre-training only
    assert warm._behavior_pretrained and len(built) == 1
    behavior, actor = built[0].state_dict(), warm.actor.state_dict()
    assert all(th.equal(actor[k], v) for k, v in behavior.items())
    assert not all(th.equal(actor[k], v) for k, v in actor_before.items())
    assert all(th.equal(warm.critic.state_dict()[k], v) for k, v in critic_before.items())
    assert warm.policy.behavior is None
    warm.learn(2, reset_num_timesteps=False)  # no second pre-training
    assert len(built) == 1


def test_cql_mode_builds_no_clusters_and_no_behavior_networks(env, tiny_dataset_id, tmp_path, monkeypatch):
    import rcql_sb3.buffers

    monkeypatch.setattr(
        rcql_sb3.buffers, "cluster_states", lambda *a, **k: pytest.fail("CQL mode must not cluster states")
    )
    model = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False)
    assert model.replay_buffer.cluster_size is None
    assert model.policy.behavior is None and model.policy.behavior_target is None
    assert not any(key.startswith("behavior") for key in model.policy.state_dict())
    model.learn(5)
    obs = np.stack([env.observation_space.sample() for _ in range(3)])
    actions, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "cql.zip")
    with zipfile.ZipFile(tmp_path / "cql.zip") as archive:
        assert "policy.behavior.optimizer.pth" not in archive.namelist()
    loaded = RCQL.load(tmp_path / "cql.zip", env=env, device="cpu")
    assert loaded.policy.behavior is None
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, atol=1e-6)
    resumed = RCQL.load(tmp_path / "cql.zip", env=env, device="cpu", dataset=tiny_dataset_id)
    resumed.learn(3, reset_num_timesteps=False)
    assert resumed.num_timesteps == 8
    # BC uses no clusters either
    BC("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=32, seed=0, device="cpu").learn(2)


def test_a_cql_mode_model_continues_as_rcql_keeping_its_actor_and_critics(env, tiny_dataset_id, tmp_path):
    """Loaded with the switches on, a CQL-mode model gets π_ψ/π_β' pre-trained before its next step; its
    trained actor and critics are kept (no warm start) and the stored Q comes from its target critics."""
    cql = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False, init_from_behavior=True)
    cql.learn(6)
    cql.save(tmp_path / "cql.zip")
    switched = dict(relaxation=True, optimality_weighting=True, init_from_behavior=True)
    model = RCQL.load(tmp_path / "cql.zip", env=env, device="cpu", dataset=tiny_dataset_id, **switched)
    assert model.needs_pretraining and model.policy.behavior is not None
    behavior_before = {k: v.clone() for k, v in model.policy.behavior.state_dict().items()}
    with pytest.warns(UserWarning, match=r"init_from_behavior=True is ignored: .* 6 gradient steps"):
        model.pretrain_behavior()
    for name in ("actor", "critic", "critic_target"):
        for (key, kept), saved in zip(
            getattr(model, name).state_dict().items(), getattr(cql, name).state_dict().values(), strict=True
        ):
            th.testing.assert_close(kept, saved, msg=f"{name}.{key} changed")
    fitted = model.policy.behavior.state_dict()
    assert any(not th.equal(fitted[k], behavior_before[k]) for k in behavior_before)  # π_ψ was trained
    for key, value in model.policy.behavior_target.state_dict().items():  # π_β' <- π_ψ
        th.testing.assert_close(value, fitted[key])
    buffer = model.replay_buffer
    _, obs, actions = next(buffer.iter_batches(16))
    with th.no_grad():
        expected = model.critic_target.q_all(obs, actions).min(dim=0).values.squeeze(-1).numpy()
    np.testing.assert_allclose(buffer.stored_q[:16], expected, rtol=1e-5, atol=1e-5)
    model.learn(4, reset_num_timesteps=False)
    assert model.num_timesteps == 10 and not model.needs_pretraining
    model.save(tmp_path / "rcql.zip")  # now an RCQL model, with its behavior networks
    assert RCQL.load(tmp_path / "rcql.zip", env=env, device="cpu").policy.behavior is not None


@pytest.mark.parametrize("name", ["cql", "rcql"])
def test_models_saved_before_cql_mode_dropped_its_behavior_networks_load(env, tiny_dataset_id, name):
    """tests/data/*_885e598.zip: tiny models saved by commit 885e598, whose CQL mode still built π_ψ, π_β'."""
    expected = np.load(DATA / "old_models_885e598.npz")
    model = RCQL.load(DATA / f"{name}_885e598.zip", env=env, device="cpu")
    actions, _ = model.predict(expected["probe_obs"], deterministic=True)
    np.testing.assert_allclose(actions, expected[f"{name}_actions"], atol=1e-6)
    assert (model.policy.behavior is None) == (name == "cql")
    resumed = RCQL.load(DATA / f"{name}_885e598.zip", env=env, device="cpu", dataset=tiny_dataset_id)
    resumed.learn(12, reset_num_timesteps=False)
    assert resumed.num_timesteps == 10 + 12


def test_train_step_reads_no_value_back_from_the_device(env, tiny_dataset_id, monkeypatch):
    """No host sync per step: no code of this package reads a tensor's value inside a gradient step (the
    NaN/inf check runs on the values fetched at the logging interval)."""
    import sys

    model = make(env, tiny_dataset_id)
    model.learn(2)
    package = str(Path(rcql_sb3.__file__).parent)
    reads = []
    for method in ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__"):
        original = getattr(th.Tensor, method)

        def counting(self, *args, _original=original, _method=method, **kwargs):
            if sys._getframe(1).f_code.co_filename.startswith(package):
                reads.append(_method)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(th.Tensor, method, counting)
    model.train(gradient_steps=5, batch_size=model.batch_size)
    assert reads == []
    monkeypatch.undo()
    model.train_stats.check()  # the values are there, and finite


def test_train_stats_check_names_term_and_first_bad_step():
    stats = TrainStats("RCQL")
    for step in range(1, 11):
        loss = th.tensor(float("nan") if step >= 7 else 1.0)
        stats.add({"actor_loss": th.tensor(0.5), "critic_loss": loss}, step)
    with pytest.raises(FloatingPointError, match=r"RCQL: .*critic_loss at gradient step 7 .*steps 1-10"):
        stats.check()
    stats = TrainStats()
    for step in range(1, 5):
        stats.add({"weight_max": th.tensor(float(step)), "q_data": th.tensor(float(step))}, step)
        if step == 2:
            stats.check()  # folds into the interval's sums without ending the interval
    assert stats.reduce() == {"weight_max": 4.0, "q_data": 2.5}
    assert stats.reduce() == {}


def test_non_finite_pretraining_and_bc_losses_are_named(env, tiny_dataset_id):
    model = make(env, tiny_dataset_id)
    with th.no_grad():
        model.policy.behavior.mu.weight.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"RCQL pre-training: .*behavior_nll.* at gradient step 1 "):
        model.learn(1)
    bc = BC("MlpPolicy", env, dataset=tiny_dataset_id, batch_size=32, seed=0, device="cpu")
    with th.no_grad():
        bc.policy.actor.mu.weight.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"BC: non-finite value in bc_loss.* at gradient step 1 "):
        bc.learn(3)


def test_train_stats_check_themselves_every_finite_check_interval_rows():
    from rcql_sb3.offline import FINITE_CHECK_INTERVAL

    stats = TrainStats("RCQL fine-tuning", step_unit="env step")
    for step in range(1, FINITE_CHECK_INTERVAL):
        stats.add({"critic_loss": th.tensor(float("nan") if step == 5 else 1.0)}, step)
    with pytest.raises(FloatingPointError, match=r"critic_loss at env step 5 .*steps 1-1000"):
        stats.add({"critic_loss": th.tensor(1.0)}, FINITE_CHECK_INTERVAL)  # the bound: no reduce needed


def test_loading_another_algorithms_zip_names_the_class_that_loads_it(env, tiny_dataset_id, tmp_path):
    from stable_baselines3 import SAC

    SAC("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, device="cpu").save(tmp_path / "sac.zip")
    make(env, tiny_dataset_id).save(tmp_path / "rcql.zip")
    BC("MlpPolicy", env, dataset=tiny_dataset_id, policy_kwargs={"net_arch": [8]}, device="cpu").save(
        tmp_path / "bc"
    )
    with pytest.raises(ValueError, match=r"policy SACPolicy \(stable_baselines3.sac.policies\).*SAC.load"):
        RCQL.load(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match=r"policy BCPolicy .* RCQL cannot load.*rcql_sb3.BC.load"):
        RCQL.load(tmp_path / "bc", dataset=tiny_dataset_id)  # SB3's path without ".zip"
    with pytest.raises(ValueError, match=r"policy RCQLPolicy .* BC cannot load.*rcql_sb3.RCQL.load"):
        BC.load(tmp_path / "rcql.zip")
    with open(tmp_path / "rcql.zip", "rb") as file, pytest.raises(ValueError, match="rcql_sb3.RCQL.load"):
        BC.load(file)
    assert RCQL.load(tmp_path / "rcql.zip").num_timesteps == 0  # its own zip still loads
    # an env id, as the constructor takes one (SB3's load alone would refuse the string)
    assert RCQL.load(tmp_path / "rcql.zip", env="Hopper-v5").get_env().num_envs == 1


def test_cql_mode_runs_are_named_cql_by_default(env, tiny_dataset_id, monkeypatch):
    names = []
    setup = RCQL._setup_learn

    def spy(
        self, total_timesteps, callback=None, reset_num_timesteps=True, tb_log_name="run", progress_bar=False
    ):
        names.append(tb_log_name)
        return setup(self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    monkeypatch.setattr(RCQL, "_setup_learn", spy)
    make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False).learn(1)
    make(env, tiny_dataset_id).learn(1)
    make(env, tiny_dataset_id).learn(1, tb_log_name="mine")
    assert names == ["CQL", "RCQL", "mine"]


def test_a_batch_larger_than_the_dataset_is_warned_of(tiny_dataset_id):
    import warnings

    n = RCQL("MlpPolicy", "Hopper-v5", dataset=tiny_dataset_id, batch_size=16).replay_buffer.size()
    message = rf"batch_size {n + 1} is larger than the dataset \({n} transitions\)"
    with pytest.warns(UserWarning, match=message) as warned:
        BC("MlpPolicy", "Hopper-v5", dataset=tiny_dataset_id, batch_size=n + 1)
    with pytest.warns(UserWarning, match=message) as warned_again:
        RCQL("MlpPolicy", "Hopper-v5", batch_size=n + 1).set_dataset(tiny_dataset_id)
    # each at the line that asked for it, through SB3's constructor or not (rcql_sb3/stacklevel.py)
    assert {w.filename for w in [*warned, *warned_again] if "batch_size" in str(w.message)} == {__file__}
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="batch_size")
        RCQL("MlpPolicy", "Hopper-v5", dataset=tiny_dataset_id, batch_size=n)


def test_third_probe_policy_kwargs_policy_round_trip_and_bc_set_dataset(env, tiny_dataset_id, tmp_path):
    from rcql_sb3.policies import BCPolicy

    # the caller's policy_kwargs stay as given, and a dict that went through SB3's SAC (use_sde=False)
    # is accepted by BC too, as by every SB3 algorithm
    asked = dict(net_arch=[16, 16])
    RCQL("MlpPolicy", env, dataset=tiny_dataset_id, policy_kwargs=asked, batch_size=16)
    assert asked == {"net_arch": [16, 16]}
    bc = BC(
        "MlpPolicy", env, dataset=tiny_dataset_id, batch_size=16, policy_kwargs=dict(asked, use_sde=False)
    )
    with pytest.raises(TypeError, match="did you mean 'net_arch'"):
        BC("MlpPolicy", env, dataset=tiny_dataset_id, policy_kwargs=dict(net_arc=[8]))
    # SB3's policy.save / Policy.load round trip, for BC's policy as for RCQL's
    bc.learn(2)
    bc.policy.save(tmp_path / "bc_policy.pth")
    loaded = BCPolicy.load(tmp_path / "bc_policy.pth")
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    np.testing.assert_allclose(
        loaded.predict(obs, deterministic=True)[0], bc.predict(obs, deterministic=True)[0]
    )
    # BC takes a dataset later, as RCQL does (set_dataset is the offline mixin's)
    bc.save(tmp_path / "bc.zip")
    again = BC.load(tmp_path / "bc.zip", env=env)
    with pytest.raises(ValueError, match=r"set_dataset\(dataset\)"):
        again.learn(1)
    again.set_dataset(tiny_dataset_id)
    again.learn(1, reset_num_timesteps=False)
    assert again.num_timesteps == 3


def test_a_buffer_given_as_dataset_is_checked_and_each_model_keeps_its_own_weights(
    env, tiny_dataset_id, tmp_path
):
    from rcql_sb3 import StaticReplayBuffer
    from rcql_sb3.data import DatasetError

    buffer = StaticReplayBuffer.from_dataset(tiny_dataset_id, cluster_size=8, device="cpu")
    a, b = make(env, buffer, cluster_size=8), make(env, buffer, cluster_size=8, weight_temperature=1.0)
    # the clusters are the buffer's: a model asking for others is told
    with pytest.warns(UserWarning, match=r"at most 8 members and the model's cluster_size is 50"):
        make(env, buffer)
    b.learn(2)
    q_b, w_b = b.replay_buffer.stored_q.copy(), b.replay_buffer.weights.copy()
    a.learn(2)  # its refits write its own stored Q and weights, not b's
    assert a.replay_buffer.has_stored_q and not buffer.has_stored_q
    np.testing.assert_array_equal(b.replay_buffer.stored_q, q_b)
    np.testing.assert_array_equal(b.replay_buffer.weights, w_b)
    assert not np.array_equal(a.replay_buffer.weights, w_b)  # another temperature: other weights
    assert np.shares_memory(a.replay_buffer._obs, buffer._obs)  # the transitions are not copied
    assert b.last_train_stats["train/weight_max"] > 1

    # a buffer without clusters (BC's, CQL mode's) would give optimality weights of 1 everywhere
    cql = make(env, tiny_dataset_id, relaxation=False, optimality_weighting=False)
    with pytest.raises(DatasetError, match=r"without state clusters .* cluster_size=50"):
        make(env, cql.replay_buffer)
    make(env, cql.replay_buffer, optimality_weighting=False).learn(1)  # relaxation alone needs none
    # other spaces: the dataset forms' own message, not a torch shape error at the first step
    cheetah = gym.make("HalfCheetah-v5")
    # ... naming the env the dataset says it was collected in
    shape = r"observation space has shape \(11,\) but the env's has \(17,\).*collected in, Hopper-v5\.$"
    with pytest.raises(DatasetError, match=shape):
        make(cheetah, buffer)

    # a pickled buffer loaded into an untrained model is its dataset as set_dataset makes it: standardised
    a.save_replay_buffer(tmp_path / "buffer.pkl")
    fresh = make(env, None)
    fresh.load_replay_buffer(tmp_path / "buffer.pkl")
    mean = fresh.policy.actor.features_extractor.obs_mean.numpy()
    np.testing.assert_allclose(mean, buffer.obs_mean)
    fresh.learn(2)
    assert fresh.replay_buffer.has_stored_q
    with pytest.raises(DatasetError, match="observation space has shape"):
        RCQL("MlpPolicy", cheetah, **SMALL).load_replay_buffer(tmp_path / "buffer.pkl")


def test_an_rl_zoo_zip_is_named_before_its_old_gym_objects_fail_to_unpickle(env, tmp_path, capsys):
    import base64
    import json

    from stable_baselines3 import SAC

    from rcql_sb3.cli import evaluate

    # as rl-zoo's agents: a SAC zip whose pickled spaces name the old gym package
    SAC("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, device="cpu").save(tmp_path / "sac.zip")
    with zipfile.ZipFile(tmp_path / "sac.zip") as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    data["observation_space"][":serialized:"] = base64.b64encode(b"cgym.spaces.box\nBox\n.").decode()
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "zoo.zip", "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    with pytest.raises(ModuleNotFoundError):
        SAC.load(tmp_path / "zoo.zip")  # what SB3 itself does
    for cls in (RCQL, BC):
        with pytest.raises(
            ValueError, match=r"policy SACPolicy .* cannot load: load it with stable_baselines3"
        ):
            cls.load(tmp_path / "zoo.zip")
    assert evaluate.main(["--model", str(tmp_path / "zoo.zip"), "-n", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No module named 'gym'" in err and "rcql-collect --policy" in err


def test_fps_counts_the_gradient_steps_without_the_pretraining(env, tiny_dataset_id, monkeypatch):
    import time

    model = make(env, tiny_dataset_id)
    ended, pretrain = [], model.pretrain_behavior
    monkeypatch.setattr(
        model, "pretrain_behavior", lambda **kw: (pretrain(**kw), ended.append(time.time_ns()))[0]
    )
    model.learn(2)
    assert ended and model.start_time >= ended[0]  # SB3's time/fps divides by the time since start_time
