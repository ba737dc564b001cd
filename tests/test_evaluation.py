"""Normalized scores and the evaluation callback (rcql_sb3.evaluation)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import A2C
from stable_baselines3.common.logger import configure

from rcql_sb3.data import DatasetInfo
from rcql_sb3.evaluation import (
    NormalizedEvalCallback,
    d4rl_reference_scores,
    episode_returns,
    evaluate_model,
    model_dataset_info,
    normalized_score,
)

HOPPER_REFS = (-20.272305, 3234.3)


def test_normalized_score_matches_d4rl_formula():
    assert normalized_score(HOPPER_REFS[0], *HOPPER_REFS) == pytest.approx(0.0)
    assert normalized_score(HOPPER_REFS[1], *HOPPER_REFS) == pytest.approx(100.0)
    # BENCH.md: bench/hopper/medium-v0 has mean return 1536.0, normalized 47.8
    assert normalized_score(1536.0, *HOPPER_REFS) == pytest.approx(47.8, abs=0.05)
    scores = normalized_score([HOPPER_REFS[0], HOPPER_REFS[1]], *HOPPER_REFS)
    assert isinstance(scores, np.ndarray) and scores.shape == (2,)
    np.testing.assert_allclose(scores, [0.0, 100.0])
    with pytest.raises(ValueError):
        normalized_score(1.0, 2.0, 2.0)


def test_d4rl_reference_scores_by_env_id():
    assert d4rl_reference_scores("Hopper-v5") == HOPPER_REFS
    assert d4rl_reference_scores("HalfCheetah-v4") == (-280.178953, 12135.0)
    assert d4rl_reference_scores("CartPole-v1") is None
    assert d4rl_reference_scores(None) is None


def test_episode_returns_split_at_ends():
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    ends = np.array([False, True, False, False, True, False])
    # the last episode has no end marker (cut data): still one episode
    np.testing.assert_allclose(episode_returns(rewards, ends), [3.0, 12.0, 6.0])
    np.testing.assert_allclose(episode_returns(rewards, np.zeros(6, dtype=bool)), [21.0])


def test_dataset_info_of_models_and_saved_mappings():
    class Model:
        dataset_info = DatasetInfo("x/y-v0", ref_min_score=1.0, ref_max_score=2.0)

    info = model_dataset_info(Model())
    assert (info.ref_min_score, info.ref_max_score) == (1.0, 2.0) and info.normalized_score(2.0) == 100.0
    # models saved before DatasetInfo hold a four-key dict; unknown keys are ignored
    old = DatasetInfo.from_dict({"dataset_id": "x/y-v0", "env_id": "Hopper-v5", "ref_min_score": 3.0,
                                 "ref_max_score": 4.0, "something_else": 1})  # fmt: skip
    assert old == DatasetInfo("x/y-v0", "Hopper-v5", ref_min_score=3.0, ref_max_score=4.0)
    assert DatasetInfo.from_dict(old.to_dict()) == old
    assert model_dataset_info(object()) == DatasetInfo() and not DatasetInfo().has_reference_scores


@pytest.fixture(scope="module")
def pendulum_model():
    # any SB3 model works with the callback; A2C on Pendulum is the cheapest to step
    return A2C("MlpPolicy", "Pendulum-v1", n_steps=4, seed=0, device="cpu")


def test_eval_callback_writes_sb3_keys_and_normalized_scores(tmp_path, pendulum_model):
    ref_min, ref_max = -1500.0, 0.0
    callback = NormalizedEvalCallback(
        gym.make("Pendulum-v1", max_episode_steps=20),
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        n_eval_episodes=2,
        eval_freq=8,
        log_path=str(tmp_path),
        best_model_save_path=str(tmp_path),
        verbose=0,
        evaluate_at_end=True,
    )
    pendulum_model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    pendulum_model.learn(20, callback=callback)  # one callback call per env step: 20 calls
    with np.load(tmp_path / "evaluations.npz") as data:
        assert {"timesteps", "results", "ep_lengths", "normalized_scores"} <= set(data.files)
        assert data["results"].shape == (3, 2)  # calls 8 and 16, then the final step (20)
        np.testing.assert_allclose(
            data["normalized_scores"], normalized_score(data["results"], ref_min, ref_max)
        )
        assert data["timesteps"][-1] == pendulum_model.num_timesteps
        assert np.all(data["ep_lengths"] == 20)
    assert (tmp_path / "best_model.zip").is_file()
    assert callback.last_normalized_score == pytest.approx(np.mean(callback.evaluations_normalized[-1]))
    with open(tmp_path / "log" / "progress.csv") as f:
        header = f.readline().strip().split(",")
    assert "eval/normalized_score" in header and "eval/mean_reward" in header


def test_eval_callback_without_references_keeps_sb3_file(tmp_path, pendulum_model):
    callback = NormalizedEvalCallback(
        gym.make("Pendulum-v1", max_episode_steps=10),
        n_eval_episodes=1,
        eval_freq=1,
        log_path=str(tmp_path),
        verbose=0,
    )
    with pytest.warns(
        UserWarning, match="no reference scores .*so no eval/normalized_score: pass ref_min_score"
    ) as warned:
        pendulum_model.learn(4, callback=callback)  # said before training, not found out after it
    # at the user's learn call, not in SB3's callbacks.py that calls the callback
    assert {w.filename for w in warned if "reference scores" in str(w.message)} == {__file__}
    with np.load(tmp_path / "evaluations.npz") as data:
        assert set(data.files) == {"timesteps", "results", "ep_lengths"}
    assert not callback.has_reference_scores
    same = NormalizedEvalCallback(gym.make("Pendulum-v1"), ref_min_score=1.0, ref_max_score=1.0, eval_freq=1)
    with pytest.raises(ValueError, match="ref_min_score = ref_max_score = 1.0"):
        pendulum_model.learn(1, callback=same)


def test_evaluate_model_summary(pendulum_model):
    result = evaluate_model(
        pendulum_model,
        gym.make("Pendulum-v1", max_episode_steps=10),
        n_eval_episodes=3,
        ref_min_score=-100.0,
        ref_max_score=0.0,
    )
    assert result["returns"].shape == (3,) and np.all(result["lengths"] == 10)
    assert result["mean_normalized_score"] == pytest.approx(100.0 + result["mean_return"])


class _Walker(gym.Wrapper):
    """Pendulum whose step info says where a body would be (as MuJoCo's locomotion envs do)."""

    def reset(self, **kwargs):
        self.x = 0.0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.x += 0.5
        return obs, reward, terminated, truncated, {**info, "x_position": self.x}


def test_eval_callback_records_where_each_episode_ended(tmp_path, pendulum_model):
    """``x_positions`` (and ``eval/mean_x_position``) tell a policy that stands still from one that moves."""
    callback = NormalizedEvalCallback(
        _Walker(gym.make("Pendulum-v1", max_episode_steps=6)),
        ref_min_score=-1500.0,
        ref_max_score=0.0,
        n_eval_episodes=2,
        eval_freq=4,
        log_path=str(tmp_path),
        verbose=0,
    )
    pendulum_model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    pendulum_model.learn(8, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as data:
        np.testing.assert_allclose(data["x_positions"], [[3.0, 3.0], [3.0, 3.0]])  # 6 steps of 0.5
        assert data["normalized_scores"].shape == data["results"].shape == (2, 2)
    with open(tmp_path / "log" / "progress.csv") as f:
        assert "eval/mean_x_position" in f.readline().strip().split(",")
