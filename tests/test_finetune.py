"""Offline -> online fine-tuning: env steps as SAC counts them, mixed batches, what trains on which part,
save/load mid-way, one clear error for an env or setting it cannot use, rcql-train --finetune-steps."""

from __future__ import annotations

import csv
import inspect
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from rcql_sb3 import RCQL, StaticReplayBuffer
from rcql_sb3.callbacks import BehaviorRefitCallback
from rcql_sb3.cli import train
from rcql_sb3.cli.common import CLIError
from rcql_sb3.experiment.config import resolve_finetune
from rcql_sb3.finetune import FinetuneMixin
from rcql_sb3.online_buffers import MixedReplayBuffer, replay_buffer_episodes
from rcql_sb3.policies import squashed_gaussian_log_prob

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(
    batch_size=32,
    n_action_samples=2,
    behavior_pretrain_steps=10,
    behavior_refit_freq=20,
    policy_kwargs=dict(net_arch=[16, 16]),
    seed=0,
    device="cpu",
)
CQL = dict(relaxation=False, optimality_weighting=False)


class StepCounter(gym.Wrapper):
    """Counts the env steps taken."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.n_steps = 0

    def step(self, action):
        self.n_steps += 1
        return self.env.step(action)


def hopper(max_episode_steps: int = 25) -> gym.Env:
    return gym.make("Hopper-v5", max_episode_steps=max_episode_steps)


def make(env, dataset, **kwargs) -> RCQL:
    return RCQL("MlpPolicy", env, dataset=dataset, **{**SMALL, **kwargs})


def test_finetune_steps_the_env_and_trains_as_sac_learn_does(tiny_dataset_id):
    env = StepCounter(hopper())
    model = make(env, tiny_dataset_id)
    model.learn(10)
    assert env.n_steps == 0  # offline: gradient steps only
    updates = model._n_updates
    model.finetune(15)
    # one gradient step after every env step from the first (learning_starts 0, train_freq 1)
    assert env.n_steps == 15 and model.num_timesteps == 15 and model.online_buffer.size() == 15
    assert model._n_updates - updates == 15
    assert isinstance(model.replay_buffer, StaticReplayBuffer)  # the dataset again after fine-tuning
    model.finetune(5, reset_num_timesteps=False)
    assert env.n_steps == 20 and model.num_timesteps == 20 and model.online_buffer.size() == 20

    # learning_starts / train_freq / gradient_steps: the updates SAC itself makes
    settings = dict(learning_starts=10, train_freq=3, gradient_steps=2)
    cql = make(hopper(), tiny_dataset_id, **CQL)
    cql.finetune(20, **settings)
    sac = SAC("MlpPolicy", hopper(), batch_size=16, policy_kwargs=dict(net_arch=[16]), seed=0, **settings)
    sac.learn(20)
    assert cql._n_updates == sac._n_updates > 0
    cql.finetune(
        2, train_freq=[1, "episode"], gradient_steps=0, reset_num_timesteps=False
    )  # as YAML gives it
    assert cql.num_timesteps > 22  # a rollout is one whole episode, as in SAC


@pytest.fixture
def mixed(tiny_dataset_id):
    """A mixed buffer: the tiny dataset (with non-trivial weights) and 7 marked online transitions."""
    offline = StaticReplayBuffer.from_dataset(tiny_dataset_id, cluster_size=50, device="cpu")
    offline.set_stored_q(np.random.default_rng(0).normal(size=offline.size()), temperature=1.0, clip=None)
    env = hopper()
    online = ReplayBuffer(100, env.observation_space, env.action_space, device="cpu")
    for i in range(7):
        online.add(
            np.full((1, 11), 1000.0 + i),
            np.full((1, 11), 2000.0 + i),
            np.full((1, 3), 0.5),
            np.array([float(i)]),
            np.array([i in (3, 5)]),
            [{"TimeLimit.truncated": i == 5}],
        )
    return MixedReplayBuffer(offline, online)


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0])
def test_mixed_batch_has_the_asked_fraction(mixed, fraction):
    mixed.offline_fraction = fraction
    n_off = round(40 * fraction)
    batch = mixed.sample(40)
    assert all(t.shape[0] == 40 for t in batch if t is not None)
    assert all(t.dtype == th.float32 for t in (batch.observations, batch.actions, batch.rewards, batch.dones))
    np.testing.assert_array_equal(batch.offline_mask.squeeze(1).numpy(), [1.0] * n_off + [0.0] * (40 - n_off))
    off, on = slice(0, n_off), slice(n_off, 40)
    offline = mixed.offline
    idx = batch.indices[off]
    assert (idx >= 0).all() and (batch.indices[on] == -1).all()
    assert th.equal(batch.observations[off], offline._obs_t[idx])
    assert th.equal(batch.weights[off], offline.weights_tensor[idx].unsqueeze(1))
    marker = batch.observations[on, 0] - 1000.0  # which online transition
    assert ((marker >= 0) & (marker < 7)).all()
    assert th.equal(batch.next_observations[on, 0], marker + 2000.0)
    assert th.equal(batch.rewards[on, 0], marker)
    # done only for the termination (3), not for the time-limit truncation (5)
    assert th.equal(batch.dones[on, 0], (marker == 3).float())
    assert (batch.weights[on] == 1).all() and (batch.next_action_mask[on] == 0).all()


def test_bad_fraction_is_rejected(mixed):
    with pytest.raises(ValueError, match="offline_fraction must be in"):
        MixedReplayBuffer(mixed.offline, mixed.online, offline_fraction=1.5)


def test_batches_of_finetuning_have_the_fraction_and_behavior_learns_from_offline_only(tiny_dataset_id):
    model = make(hopper(), tiny_dataset_id)
    model.learn(5)
    batches = []
    train_step = model._train_step

    def spy(data):
        batches.append(data)
        return train_step(data)

    model._train_step = spy
    model.finetune(10, offline_fraction=0.25)
    assert len(batches) == 10
    assert all(float(b.offline_mask.sum()) == 8 for b in batches)  # 0.25 of 32

    # π_ψ's loss: the weighted NLL of the offline part alone; the online part's actions do not enter it
    data = MixedReplayBuffer(model.replay_buffer, model.online_buffer, 0.25).sample(32)
    behavior_loss = model._losses(data)[0]["behavior_loss"]
    with th.no_grad():
        mean, log_std, _ = model.policy.behavior.get_action_dist_params(data.observations[:8])
        nll = -squashed_gaussian_log_prob(mean, log_std, data.actions[:8])
    expected = (data.weights[:8].squeeze(1) * nll).mean()
    th.testing.assert_close(behavior_loss.detach(), expected)
    other_actions = data.actions.clone()
    other_actions[8:] = -0.9
    changed = model._losses(data._replace(actions=other_actions))[0]["behavior_loss"]
    th.testing.assert_close(changed.detach(), behavior_loss.detach())


def test_refits_continue_online_and_can_be_switched_off(tiny_dataset_id, monkeypatch):
    refits = []
    refit = BehaviorRefitCallback.refit
    monkeypatch.setattr(BehaviorRefitCallback, "refit", lambda self: (refits.append(1), refit(self)))
    model = make(hopper(), tiny_dataset_id, behavior_refit_freq=8)
    model.learn(5)
    refits.clear()
    stored_q = model.replay_buffer.stored_q.copy()
    model.finetune(16)  # refits at env steps 8 and 16
    assert len(refits) == 2
    assert not np.array_equal(model.replay_buffer.stored_q, stored_q)
    assert "behavior_nll" in model.train_stats.reduce()
    refits.clear()
    two_envs = make(DummyVecEnv([hopper, hopper]), tiny_dataset_id, behavior_refit_freq=3)
    two_envs.learn(3)
    refits.clear()
    # num_timesteps 5, 7, ..., 15 with two envs: past 6, 9, 12 and 15, a refit each (not only at 9 and 15)
    two_envs.finetune(12, reset_num_timesteps=False)
    assert two_envs.num_timesteps == 15 and len(refits) == 4
    refits.clear()
    model.finetune(16, relaxation=False, optimality_weighting=False)
    assert refits == [] and not model.uses_behavior
    assert "behavior_nll" not in model.train_stats.reduce()


def test_the_data_relative_c_is_rederived_from_the_dataset_while_finetuning(tiny_dataset_id):
    model = make(hopper(), tiny_dataset_id, relax_log_c="auto", behavior_refit_freq=8)
    model.learn(5)
    size = model.replay_buffer.size()
    model.finetune(8)  # a refit at env step 8 takes C's quantile over the dataset's actions only
    assert model.offline_buffer.size() == size
    assert model.log_c == pytest.approx(model.data_log_c(model.relax_c_quantile))


def test_penalty_kept_scaled_or_off(tiny_dataset_id):
    model = make(hopper(), tiny_dataset_id, **CQL)
    model.finetune(5)
    assert model.cql_alpha == 5.0  # kept
    data = MixedReplayBuffer(model.replay_buffer, model.online_buffer).sample(32)
    losses, stats = model._losses(data)[:2]
    assert float(losses["critic_loss"].detach()) != pytest.approx(float(stats["bellman_error"].detach()))
    model.finetune(5, cql_alpha=0.0)
    assert model.cql_alpha == 0.0
    losses, stats = model._losses(data)[:2]
    # two critics, ½·MSE each: with the penalty off the critic loss is the Bellman error alone
    th.testing.assert_close(losses["critic_loss"], stats["bellman_error"])


def test_cql_mode_model_cannot_switch_the_relaxation_on_online(tiny_dataset_id):
    model = make(hopper(), tiny_dataset_id, **CQL)
    model.learn(3)
    env = StepCounter(hopper())
    with pytest.raises(ValueError, match=r"finetune\(relaxation=True\) needs the behavior networks"):
        model.finetune(5, env=env, relaxation=True)
    assert env.n_steps == 0 and not model.relaxation  # nothing changed before the error
    model.finetune(5, env=env)  # both switches off: fine-tunes as CQL
    assert env.n_steps == 5


def test_a_non_finite_loss_online_is_named_at_its_env_step(tiny_dataset_id):
    model = make(hopper(), tiny_dataset_id, **CQL)
    model.learn(3)
    with th.no_grad():
        model.critic.weights[-1].fill_(float("nan"))
    # one env step, one update: SB3's loop would log only after episodes, the end of finetune checks
    with pytest.raises(
        FloatingPointError, match=r"^RCQL fine-tuning: non-finite value in .*critic_loss.* at env step 4 "
    ):
        model.finetune(1, reset_num_timesteps=False)
    assert model.train_stats.algo == "RCQL" and model.train_stats.step_unit == "gradient step"


def test_save_load_mid_finetuning_continues(tiny_dataset_id, tmp_path):
    model = make(hopper(), tiny_dataset_id)
    model.learn(5)
    checkpoint = CheckpointCallback(10, str(tmp_path), name_prefix="ft", save_replay_buffer=True)
    model.finetune(12, callback=checkpoint, offline_fraction=0.25, cql_alpha=1.0, gradient_steps=2)
    assert (tmp_path / "ft_replay_buffer_10_steps.pkl").is_file()

    env = StepCounter(hopper())
    loaded = RCQL.load(tmp_path / "ft_10_steps.zip", env=env, dataset=tiny_dataset_id, device="cpu")
    assert (loaded.offline_fraction, loaded.cql_alpha, loaded.gradient_steps) == (0.25, 1.0, 2)
    assert loaded.num_timesteps == 10 and loaded.online_buffer is None
    loaded.load_replay_buffer(tmp_path / "ft_replay_buffer_10_steps.pkl")
    # SB3's callbacks run before the step's transition is stored: 9 transitions at step 10
    n_saved = loaded.online_buffer.size()
    assert n_saved == 9
    np.testing.assert_array_equal(
        loaded.online_buffer.observations[:n_saved], model.online_buffer.observations[:n_saved]
    )
    assert replay_buffer_episodes(loaded.online_buffer).n_transitions == n_saved
    updates = loaded._n_updates
    loaded.finetune(5, reset_num_timesteps=False)
    assert env.n_steps == 5 and loaded.num_timesteps == 15
    assert loaded.online_buffer.size() == n_saved + 5 and loaded._n_updates == updates + 2 * 5
    # offline training still works afterwards, on the dataset alone
    loaded.learn(3)
    assert env.n_steps == 5 and isinstance(loaded.replay_buffer, StaticReplayBuffer)


def test_discrete_env_or_mismatched_spaces_get_one_clear_error(tiny_dataset_id):
    env = hopper()
    model = make(env, tiny_dataset_id, **CQL)
    vec_normalize = VecNormalize(DummyVecEnv([hopper]))
    cases = [
        (gym.make("CartPole-v1"), "needs an env with Box observation and action spaces"),
        ("CartPole-v1", "needs an env with Box observation and action spaces"),  # an id is made first
        (gym.make("Pendulum-v1"), "does not match the model's"),
        (vec_normalize, "without VecNormalize"),
    ]
    for bad_env, message in cases:
        with pytest.raises(ValueError, match=message) as error:
            model.finetune(10, env=bad_env, offline_fraction=0.1, cql_alpha=0.0)
        assert len(str(error.value).splitlines()) == 1
    for settings, message in [
        (dict(offline_fraction=2.0), "offline_fraction"),
        (dict(train_freq=(1, "hour")), "train_freq"),
        (dict(cql_alpha=-1.0, offline_fraction=0.1), "cql_alpha"),
    ]:
        with pytest.raises(ValueError, match=message):
            model.finetune(10, **settings)
    # a misspelt setting is named with the one it meant, under the model's class, not the mixin's
    with pytest.raises(
        TypeError, match=r"RCQL\.finetune\(\) .* 'learning_start': did you mean 'learning_starts'"
    ):
        model.finetune(10, learning_start=5)
    with pytest.raises(TypeError, match=r"'action_noise': it takes total_timesteps, env, callback"):
        model.finetune(10, action_noise=None)  # SAC's, no near name: the whole list
    assert inspect.signature(RCQL.finetune).parameters["offline_fraction"].kind.name == "KEYWORD_ONLY"
    # nothing changed by a refused call
    assert model.online_buffer is None and model.offline_fraction == 0.5 and model.cql_alpha == 5.0
    assert model.env.observation_space == env.observation_space and model.num_timesteps == 0
    model.finetune(3, env="Hopper-v5", learning_starts=10)  # an id as the constructor takes it
    assert model.num_timesteps == 3


def test_settings_finetune_cannot_use_are_refused_before_anything_changes(
    tiny_dataset_id, monkeypatch, tmp_path
):
    from rcql_sb3.checkpoint import TrainingCheckpointCallback

    model = make(hopper(), tiny_dataset_id, optimality_weighting=False)  # relaxation only: no clusters
    model.learn(3)
    two_envs = DummyVecEnv([hopper, hopper])
    cases = [
        (dict(optimality_weighting=True), "dataset was loaded without them"),
        (dict(env=two_envs, train_freq=(1, "episode"), offline_fraction=0.3), "SB3 does with one env only"),
        # its checkpoints keep no online buffer: they could not resume a fine-tuning
        (
            dict(callback=[CheckpointCallback(5, str(tmp_path)), TrainingCheckpointCallback(tmp_path, 5)]),
            "TrainingCheckpointCallback checkpoints offline training",
        ),
    ]
    model_two = make(two_envs, tiny_dataset_id, **CQL)
    for target, (settings, message) in zip((model, model_two, model), cases, strict=True):
        before = (
            target.train_freq,
            target.offline_fraction,
            target.num_timesteps,
            target.optimality_weighting,
        )
        with pytest.raises(ValueError, match=message):
            target.finetune(10, **settings)
        after = (
            target.train_freq,
            target.offline_fraction,
            target.num_timesteps,
            target.optimality_weighting,
        )
        assert after == before and target.online_buffer is None
    # an env made from an id for a refused call is closed again
    closed = []
    monkeypatch.setattr(gym.Wrapper, "close", lambda self: closed.append(type(self).__name__))
    with pytest.raises(ValueError, match="dataset was loaded without them"):
        model.finetune(10, env="Hopper-v5", optimality_weighting=True)
    assert closed


def test_the_models_own_train_freq_is_a_valid_setting(tiny_dataset_id):
    model = make(hopper(), tiny_dataset_id, **CQL)
    model.finetune(3, train_freq=model.train_freq)  # a TrainFreq, as SAC's learn accepts it
    assert model.num_timesteps == 3


def test_user_callbacks_are_initialised_once(tiny_dataset_id):
    class Inits(BaseCallback):
        n_inits = 0

        def _init_callback(self) -> None:
            self.n_inits += 1

        def _on_step(self) -> bool:
            return True

    for kwargs in ({}, CQL):  # with and without the algorithm's own refit callback
        callback = Inits()
        make(hopper(), tiny_dataset_id, **kwargs).finetune(4, callback=callback)
        assert callback.n_inits == 1 and callback.n_calls == 4


def test_without_dataset_the_error_says_how_to_load_one(tiny_dataset_id, tmp_path):
    model = make(hopper(), tiny_dataset_id, **CQL)
    model.save(tmp_path / "m.zip")
    loaded = RCQL.load(tmp_path / "m.zip", env=hopper(), device="cpu")
    with pytest.raises(ValueError, match=r"dataset=\.\.\."):
        loaded.finetune(5)


def test_eval_callback_and_progress_bar_count_env_steps(tiny_dataset_id, tmp_path):
    model = make(hopper(), tiny_dataset_id, **CQL)

    class Steps(BaseCallback):
        def __init__(self):
            super().__init__()
            self.steps, self.positions = [], []

        def _on_step(self):
            self.steps.append(self.num_timesteps)
            buffer = self.model.replay_buffer  # SAC's callbacks read its fill state: the online buffer's
            self.positions.append((buffer.pos, buffer.full, buffer.buffer_size))
            return True

    steps = Steps()
    evaluation = EvalCallback(Monitor(hopper(20)), eval_freq=15, n_eval_episodes=1, log_path=str(tmp_path))
    model.finetune(30, callback=[steps, evaluation], progress_bar=True, buffer_size=1000)
    assert steps.steps == list(range(1, 31))
    assert steps.positions == [(n, False, 1000) for n in range(30)]  # stored after the callbacks, as SAC
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [15, 30]


class Dumps(KVWriter):
    """A logger output that keeps every dump as (step, values)."""

    def __init__(self):
        self.dumps = []

    def write(self, key_values, key_excluded, step=0):
        self.dumps.append((step, dict(key_values)))


def test_every_dump_while_finetuning_carries_the_latest_losses_as_in_sac(tiny_dataset_id):
    """SAC's train() records its values, so an EvalCallback's dump has them too; so must finetune's."""
    for settings in (CQL, {}):  # without and with the algorithm's own callbacks (refits)
        model = make(hopper(10), tiny_dataset_id, **settings)
        writer = Dumps()
        model.set_logger(Logger(None, [writer]))
        evaluation = EvalCallback(Monitor(hopper(10)), eval_freq=7, n_eval_episodes=1)
        model.finetune(30, callback=evaluation, log_interval=1, learning_starts=3)
        evaluation_dumps = [values for _, values in writer.dumps if "eval/mean_reward" in values]
        assert len(evaluation_dumps) == 4
        for values in evaluation_dumps:
            assert {"train/critic_loss", "train/actor_loss", "train/learning_rate"} <= set(values)


def test_offline_dumps_have_no_episode_keys_and_finetuning_dumps_do(tiny_dataset_id):
    """Offline there are no episodes: SB3's "time/episodes 0" would read as a run that never stepped."""
    model = make(hopper(10), tiny_dataset_id, **CQL)
    writer = Dumps()
    model.set_logger(Logger(None, [writer]))
    model.learn(20, log_interval=10)
    assert [step for step, _ in writer.dumps] == [10, 20]
    for _, values in writer.dumps:
        assert "time/episodes" not in values
        assert {"time/fps", "time/time_elapsed", "time/total_timesteps", "train/critic_loss"} <= set(values)
    assert writer.dumps[-1][1]["time/total_timesteps"] == 20
    writer.dumps.clear()
    model.finetune(30, log_interval=1, learning_starts=3)
    assert writer.dumps and all("time/episodes" in values for _, values in writer.dumps)
    assert writer.dumps[-1][1]["time/episodes"] >= 2
    assert not model._learning_offline


def test_finetune_of_an_untrained_model_pretrains_the_behavior_first(tiny_dataset_id, monkeypatch):
    """BC-initialised start: init_from_behavior copies π_ψ into the actor before the first env step."""
    model = make(hopper(), tiny_dataset_id, init_from_behavior=True)
    calls = []
    pretrain = model.pretrain_behavior
    monkeypatch.setattr(model, "pretrain_behavior", lambda *a, **k: (calls.append(1), pretrain(*a, **k)))
    actor_at_start = []

    class FirstStep(BaseCallback):
        def _on_step(self):
            if not actor_at_start:  # after the first env step, before the first update
                for net in (self.model.actor, self.model.policy.behavior):
                    actor_at_start.append({k: v.clone() for k, v in net.state_dict().items()})
            return True

    model.finetune(3, callback=FirstStep())
    assert calls == [1] and model._behavior_pretrained
    actor, behavior = actor_at_start
    assert all(th.equal(actor[k], behavior[k]) for k in actor)
    assert not th.equal(model.actor.mu.weight, actor["mu.weight"])  # and then it trains


def test_zoo_finetune_blocks_are_valid_finetune_settings():
    accepted = set(inspect.signature(RCQL.finetune).parameters)
    for algo in ("rcql", "cql"):
        config = yaml.safe_load((REPO / "zoo_configs" / f"{algo}.yml").read_text())
        for task, entry in config.items():
            block = {k: v for k, v in entry["finetune"].items() if k != "n_timesteps"}
            assert set(block) <= accepted, f"{algo}.yml {task}: {set(block) - accepted}"
            FinetuneMixin.check_finetune_settings(**block)


TINY = [
    "policy_kwargs:dict(net_arch=[16, 16])",
    "batch_size:16",
    "n_action_samples:2",
    "behavior_pretrain_steps:5",
    "behavior_refit_freq:10",
]


def test_rcql_train_finetune_steps(tiny_dataset_id, tmp_path, capsys, monkeypatch):
    from rcql_sb3.experiment import run

    # the TensorBoard runs each logger writes (tensorboard itself need not be installed)
    tb_names, make_logger = [], run.make_logger
    monkeypatch.setattr(run, "check_tensorboard", lambda tensorboard_log: None)
    monkeypatch.setattr(
        run,
        "make_logger",
        lambda path, tb, name, verbose: (tb_names.append(name), make_logger(path, None, name, 0))[1],
    )
    params = train.parse_params(
        [*TINY, "finetune:{'offline_fraction': 0.25, 'cql_alpha': 1.0, 'log_interval': 1}"]
    )
    result = train.run_training(
        "cql",
        tiny_dataset_id,
        n_timesteps=6,
        log_folder=tmp_path,
        hyperparams=params,
        eval_freq=10,
        eval_episodes=1,
        verbose=0,
        finetune_steps=20,
        tensorboard_log=str(tmp_path / "tb"),
    )
    # as rl-zoo's <tb>/<env>/<ALGO>_<N>: apart from RCQL's first run of the dataset, also numbered 1
    task = tiny_dataset_id.replace("/", "-")
    assert tb_names == [f"{task}/CQL_1", f"{task}/CQL_1_finetune"]
    assert run.tensorboard_name(task, "rcql", tmp_path / "rcql" / f"{task}_1") == f"{task}/RCQL_1"
    monkeypatch.undo()
    finetuned = result["finetune"]
    assert Path(finetuned["model_path"]).parent == Path(result["run_path"]) / "finetune"
    assert list(np.load(finetuned["evaluations_path"])["timesteps"]) == [10, 20]
    assert finetuned["last_normalized_score"] is not None
    model = RCQL.load(finetuned["model_path"])
    assert (model.offline_fraction, model.cql_alpha, model.num_timesteps) == (0.25, 1.0, 20)
    assert RCQL.load(result["model_path"]).num_timesteps == 6  # the offline model is kept
    config = yaml.safe_load(
        (
            Path(result["run_path"]) / Path(result["run_path"]).name.rsplit("_", 1)[0] / "config.yml"
        ).read_text()
    )
    assert config["finetune"]["offline_fraction"] == 0.25
    # the block's log_interval (episodes, SAC's) reaches finetune: episode ends log (SAC's default, 4,
    # would log none in 20 steps), and the losses are in the log
    with open(Path(finetuned["model_path"]).parent / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert any(row.get("rollout/ep_rew_mean") for row in rows)
    assert any(row.get("train/critic_loss") for row in rows)

    # without --finetune-steps nothing fine-tunes, and the block is not recorded
    plain = train.run_training(
        "cql",
        tiny_dataset_id,
        n_timesteps=2,
        log_folder=tmp_path / "plain",
        hyperparams=train.parse_params(TINY),
        eval_freq=0,
        verbose=0,
    )
    assert plain["finetune"] is None and "finetune" not in plain["hyperparams"]

    # mistakes are one-line errors before any training
    for argv, message in [
        (["--algo", "bc", "--finetune-steps", "5"], "BC has no critic"),
        (
            ["--algo", "cql", "--finetune-steps", "5", "-params", "finetune:{'offline_fraction': 2}"],
            "offline_fraction",
        ),
        (["--algo", "cql", "--finetune-steps", "5", "-params", "finetune:{'alpha': 1}"], "alpha"),
        # a typo in the block: the name it meant, as model.finetune says it
        (
            ["--algo", "cql", "--finetune-steps", "5", "-params", "finetune:{'learning_start': 5}"],
            "bad setting in the finetune block: finetune() got an unexpected keyword argument "
            "'learning_start': did you mean 'learning_starts'?",
        ),
    ]:
        code = train.main(["--dataset", tiny_dataset_id, "-f", str(tmp_path / "bad"), "-n", "3", *argv])
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "bad").exists()
    with pytest.raises(CLIError, match="mapping"):
        resolve_finetune("cql", {"finetune": [1]}, 5)
    # YAML's 1e3 (rl-zoo writes !!float 1e6) counts where an integer belongs, as n_timesteps does
    steps, kwargs = resolve_finetune("cql", {"finetune": {"buffer_size": 1e3, "learning_starts": 0.0}}, 5)
    assert kwargs == {"buffer_size": 1000, "learning_starts": 0} and isinstance(kwargs["buffer_size"], int)


def checkpointed_run(algo: str, dataset: str, root: Path, **kwargs) -> dict:
    """rcql-train's run with TINY's networks, resumable checkpoints in ``root``, and a fine-tuning phase."""
    return train.run_training(
        algo,
        dataset,
        log_folder=root / "logs",
        hyperparams=train.parse_params(TINY),
        verbose=0,
        checkpoint_dir=root / "checkpoints",
        **kwargs,
    )


def test_a_run_stopped_while_finetuning_finetunes_again_from_its_offline_checkpoint(
    tiny_dataset_id, tmp_path
):
    def run() -> dict:
        return checkpointed_run(
            "cql", tiny_dataset_id, tmp_path, n_timesteps=6, eval_freq=0, checkpoint_freq=3, finetune_steps=4
        )

    first = run()
    uninterrupted = RCQL.load(first["finetune"]["model_path"]).policy.state_dict()
    # stopped during its fine-tuning, before the fine-tuning's first checkpoint (at env step 3): the
    # offline checkpoint at step 6 is the run's last
    Path(first["finetune"]["model_path"]).unlink()
    shutil.rmtree(tmp_path / "checkpoints" / "finetune")
    again = run()
    assert again["resumed_from"] == 6 and again["run_path"] == first["run_path"]
    assert Path(again["finetune"]["model_path"]).is_file()
    model = RCQL.load(again["finetune"]["model_path"])
    assert model.num_timesteps == 4
    # the same fine-tuning as the uninterrupted run's: from the same episode starts, the same updates
    assert all(th.equal(value, uninterrupted[key]) for key, value in model.policy.state_dict().items())
    kept = Path(first["run_path"]) / "finetune.stopped-1"
    assert kept.is_dir() and not (kept / Path(first["finetune"]["model_path"]).name).exists()
    with pytest.raises(CLIError, match="finished, its fine-tuning too"):  # the same command once more
        run()
    assert not (Path(first["run_path"]) / "FAILED").exists()  # and the finished run is left as it was


def killing_eval_callback(make_eval_callback, env_step: int):
    """A factory of the fine-tuning's evaluation callbacks that stop it at ``env_step`` as a kill does."""

    def make(*args, **kwargs):
        callback = make_eval_callback(*args, **kwargs)
        on_step = callback._on_step

        def step() -> bool:
            if callback.num_timesteps == env_step:
                raise KeyboardInterrupt  # no checkpoint, no saving at the stop
            return on_step()

        callback._on_step = step
        return callback

    return make


@pytest.mark.parametrize("algo", ["cql", "rcql"])
def test_a_finetuning_stopped_and_resumed_from_its_checkpoint_equals_one_never_stopped(
    algo, tiny_dataset_id, tmp_path, monkeypatch
):
    import zipfile

    from stable_baselines3.common.save_util import load_from_pkl

    from rcql_sb3.experiment import finetune as phase

    th.set_num_threads(1)  # one thread: CPU kernels are then deterministic, so equality is exact

    def run(root: Path) -> dict:
        return checkpointed_run(
            algo,
            tiny_dataset_id,
            root,
            n_timesteps=8,
            seed=3,
            eval_freq=8,
            eval_episodes=2,
            checkpoint_freq=8,
            finetune_steps=24,
            save_replay_buffer=True,
            save_freq=8,  # as bench_finetune keeps each evaluation's model
        )

    whole = run(tmp_path / "whole")
    with monkeypatch.context() as patch:
        patch.setattr(phase, "make_eval_callback", killing_eval_callback(phase.make_eval_callback, 20))
        with pytest.raises(KeyboardInterrupt, match="resumes the fine-tuning from env step 16"):
            run(tmp_path / "stopped")
    online = tmp_path / "stopped" / "checkpoints" / "finetune"
    assert [p.name for p in online.iterdir()] == ["step-16"]  # env steps 17-20 are lost
    state = th.load(online / "step-16" / "state.pt", weights_only=False)["online"]
    assert state["env"][0]["elapsed_steps"] > 0  # stopped inside an episode, which the resume goes on with
    resumed = run(tmp_path / "stopped")
    assert resumed["finetune"]["resumed_from"] == 16 and whole["finetune"]["resumed_from"] is None

    a, b = (RCQL.load(r["finetune"]["model_path"], device="cpu") for r in (whole, resumed))
    assert a.num_timesteps == b.num_timesteps == 24
    for (key, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values(), strict=True):
        assert th.equal(x, y), key
    assert th.equal(a.log_ent_coef, b.log_ent_coef)
    with (
        zipfile.ZipFile(whole["finetune"]["model_path"]) as za,
        zipfile.ZipFile(resumed["finetune"]["model_path"]) as zb,
    ):
        opt_a, opt_b = (th.load(z.open("critic.optimizer.pth")) for z in (za, zb))
    for sa, sb in zip(opt_a["state"].values(), opt_b["state"].values(), strict=True):
        assert all(th.equal(sa[k], sb[k]) for k in sa)
    # the same online transitions, the same evaluations (those before the stop kept)
    buffers = [load_from_pkl(r["finetune"]["replay_buffer_path"]) for r in (whole, resumed)]
    assert buffers[0].pos == buffers[1].pos == 24
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(buffers[0], name), getattr(buffers[1], name), err_msg=name)
    with (
        np.load(whole["finetune"]["evaluations_path"]) as ea,
        np.load(resumed["finetune"]["evaluations_path"]) as eb,
    ):
        assert ea["timesteps"].tolist() == [8, 16, 24]
        for key in ea.files:
            np.testing.assert_array_equal(ea[key], eb[key])
    # the models saved every save_freq env steps: at its multiples, before the stop and after it
    for r in (whole, resumed):
        saved = sorted(p.name for p in (Path(r["run_path"]) / "finetune").glob("rl_model_*_steps.zip"))
        assert saved == ["rl_model_16_steps.zip", "rl_model_24_steps.zip", "rl_model_8_steps.zip"]
    # the finished run is finished: the same command again has nothing left to do
    with pytest.raises(CLIError, match="finished, its fine-tuning too"):
        run(tmp_path / "stopped")


def test_a_finetuning_env_without_a_readable_state_resumes_in_a_new_episode(
    tiny_dataset_id, tmp_path, monkeypatch
):
    from rcql_sb3 import checkpoint
    from rcql_sb3.experiment import finetune as phase

    def run() -> dict:
        return checkpointed_run(
            "cql",
            tiny_dataset_id,
            tmp_path,
            n_timesteps=4,
            eval_freq=4,
            eval_episodes=1,
            checkpoint_freq=4,
            finetune_steps=8,
        )

    monkeypatch.setattr(checkpoint, "training_env_state", lambda env: None)  # as for a non-MuJoCo env
    with monkeypatch.context() as patch:
        patch.setattr(phase, "make_eval_callback", killing_eval_callback(phase.make_eval_callback, 6))
        with pytest.raises(KeyboardInterrupt):
            run()
    with pytest.warns(UserWarning, match="holds no state of the fine-tuning's env"):
        resumed = run()
    assert resumed["finetune"]["resumed_from"] == 4
    assert RCQL.load(resumed["finetune"]["model_path"]).num_timesteps == 8


def test_the_training_env_state_goes_on_inside_its_episode_with_its_monitor_clock():
    import time

    from rcql_sb3.checkpoint import set_training_env_state, training_env_state

    def vec_env() -> DummyVecEnv:
        return DummyVecEnv([lambda: Monitor(hopper(50))])

    before = vec_env()
    before.seed(4)
    before.reset()
    for _ in range(7):
        before.step(np.zeros((1, 3), dtype=np.float32))
    monitor = before.envs[0]
    monitor.t_start -= 100.0  # as if the stretch before the stop had run 100 s
    state = training_env_state(before)
    after = vec_env()
    after.seed(9)  # another episode start, which the restored state replaces
    set_training_env_state(after, state)
    restored = after.envs[0]
    assert restored.env._elapsed_steps == 7 and len(restored.rewards) == 7
    # an episode's "t" counts the 100 s run before the stop, not a clock started at the resume
    assert 100.0 <= time.time() - restored.t_start < 130.0
    # and the physics goes on from the same state: the next steps are the same
    action = np.full((1, 3), 0.3, dtype=np.float32)
    np.testing.assert_array_equal(before.step(action)[0], after.step(action)[0])


def test_a_stopped_finetuning_keeps_its_model_and_online_buffer(tiny_dataset_id, tmp_path, monkeypatch):
    from stable_baselines3.common.save_util import load_from_pkl

    from rcql_sb3.experiment import finetune as phase

    class StopAtThirdStep(BaseCallback):  # stands in for the fine-tuning's evaluation: Ctrl-C at env step 3
        def _on_step(self) -> bool:
            if self.num_timesteps >= 3:
                raise KeyboardInterrupt
            return True

    monkeypatch.setattr(phase, "make_eval_callback", lambda *args, **kwargs: StopAtThirdStep())
    with pytest.raises(KeyboardInterrupt, match=r"at env step 3 of 8: the model so far is .*finetune"):
        train.run_training(
            "cql",
            tiny_dataset_id,
            n_timesteps=4,
            log_folder=tmp_path / "logs",
            hyperparams=train.parse_params(TINY),
            eval_freq=2,
            verbose=0,
            finetune_steps=8,
            save_replay_buffer=True,
        )
    (run,) = (tmp_path / "logs" / "cql").iterdir()
    (zip_path,) = (run / "finetune").glob("*.zip")
    assert RCQL.load(zip_path).num_timesteps == 3  # the env steps trained so far, not thrown away
    buffer = load_from_pkl(run / "finetune" / "replay_buffer.pkl")
    assert isinstance(buffer, ReplayBuffer) and buffer.size() == 2  # SB3 stores a step after its callbacks
    assert (run / "INTERRUPTED").is_file()


def test_save_replay_buffer_needs_a_finetuning(tiny_dataset_id, tmp_path, capsys):
    code = train.main(
        [
            "--algo",
            "cql",
            "--dataset",
            tiny_dataset_id,
            "-f",
            str(tmp_path),
            "-n",
            "3",
            "--save-replay-buffer",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "--save-replay-buffer saves the online buffer of a fine-tuning" in err, err


def test_a_sac_replay_buffer_loads_as_online_data(tiny_dataset_id, tmp_path):
    sac = SAC("MlpPolicy", hopper(), learning_starts=1000, policy_kwargs=dict(net_arch=[16]), seed=0)
    sac.learn(30)
    sac.save_replay_buffer(tmp_path / "sac_buffer")
    model = make(hopper(), tiny_dataset_id, **CQL)
    model.load_replay_buffer(tmp_path / "sac_buffer")
    assert model.online_buffer.size() == 30
    model.finetune(5, offline_fraction=0.0)
    assert model.online_buffer.size() == 35
    optimized = SAC(
        "MlpPolicy",
        hopper(),
        learning_starts=1000,
        optimize_memory_usage=True,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
    )
    optimized.learn(3)
    optimized.save_replay_buffer(tmp_path / "optimized")
    with pytest.raises(ValueError, match="optimize_memory_usage=False"):
        model.load_replay_buffer(tmp_path / "optimized")
    assert model.online_buffer.size() == 35
