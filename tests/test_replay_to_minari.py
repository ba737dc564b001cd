"""SB3 replay buffer -> Minari dataset: buffers written by short SAC runs, checked against a record of
every env step (both of SB3's layouts, a full buffer, parallel envs); rcql-collect --from-replay-buffer."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv

from rcql_sb3.cli import collect
from rcql_sb3.data import load_dataset
from rcql_sb3.evaluation import D4RL_REF_SCORES
from rcql_sb3.online_buffers import replay_buffer_episodes


class Recorder(gym.Wrapper):
    """Records (obs, action, reward, terminated, truncated, next_obs) of every env step (true final obs)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps: list[tuple] = []
        self.cuts = 0  # resets in the middle of an episode (recorded as a truncation of its last step)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.steps and not (self.steps[-1][3] or self.steps[-1][4]):  # reset mid-episode: a cut
            self.steps[-1] = (*self.steps[-1][:4], True, self.steps[-1][5])
            self.cuts += 1
        self._obs = obs
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps.append((self._obs, np.array(action), float(reward), terminated, truncated, obs))
        self._obs = obs
        return obs, reward, terminated, truncated, info


def run_sac(
    env_id: str,
    max_episode_steps: int,
    n_steps: int,
    buffer_size: int,
    optimize_memory_usage: bool = False,
    n_envs: int = 1,
) -> tuple[ReplayBuffer, list[Recorder]]:
    """A short SAC run (a few gradient steps at the end) and the recorders of its envs."""
    recorders = [Recorder(gym.make(env_id, max_episode_steps=max_episode_steps)) for _ in range(n_envs)]
    venv = DummyVecEnv([lambda r=r: r for r in recorders])
    model = SAC(
        "MlpPolicy",
        venv,
        buffer_size=buffer_size,
        learning_starts=n_steps - 10 * n_envs,
        batch_size=16,
        policy_kwargs=dict(net_arch=[16, 16]),
        optimize_memory_usage=optimize_memory_usage,
        replay_buffer_kwargs=dict(handle_timeout_termination=not optimize_memory_usage),
        seed=0,
        device="cpu",
    )
    model.learn(n_steps)
    return model.replay_buffer, recorders


def expected_episodes(steps: list[tuple], optimized: bool = False, max_episode_steps: int | None = None):
    """
    The episodes the conversion must give for these recorded steps (the transitions the buffer holds),
    by the documented rules: split at terminated/truncated, an open last episode is truncated; in the
    memory-optimized layout truncations come from the length, and an end that is not the newest
    transition loses its next observation (terminated: a copy of the last observation; truncated: the
    step is dropped).
    """
    episodes, current = [], []
    for i, step in enumerate(steps):
        current.append(step)
        if step[3] or step[4] or i == len(steps) - 1:
            episodes.append(current)
            current = []
    out = []
    for n, ep in enumerate(episodes):
        ended = bool(ep[-1][3] or ep[-1][4])
        truncated = bool(ep[-1][4] and not ep[-1][3]) or not ended
        final_obs = ep[-1][5]
        if optimized and ended:
            truncated = len(ep) == max_episode_steps
            if n != len(episodes) - 1:
                final_obs = ep[-1][0]
                if truncated:
                    ep = ep[:-1]
        if not ep:
            continue
        flags = np.zeros(len(ep), dtype=bool)
        flags[-1] = True
        out.append(
            {
                "observations": np.array([s[0] for s in ep] + [final_obs]),
                "actions": np.array([s[1] for s in ep]),
                "rewards": np.array([s[2] for s in ep]),
                "terminations": flags & (not truncated),
                "truncations": flags & truncated,
            }
        )
    return out


def assert_same_episodes(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g["observations"], w["observations"])
        np.testing.assert_allclose(g["actions"], w["actions"], atol=1e-5)
        np.testing.assert_allclose(g["rewards"], w["rewards"], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(g["terminations"], w["terminations"])
        np.testing.assert_array_equal(g["truncations"], w["truncations"])


def test_standard_layout_gives_every_episode_exactly():
    """Hopper, time limit 30: terminations and truncations, next observations right across both."""
    buffer, (recorder,) = run_sac("Hopper-v5", 30, n_steps=300, buffer_size=1000)
    steps = recorder.steps
    assert any(s[3] for s in steps) and any(s[4] and not s[3] for s in steps), "need both kinds of ends"
    converted = replay_buffer_episodes(buffer)
    assert converted.n_transitions == 300
    assert (converted.n_dropped, converted.n_placeholder_obs, converted.n_inferred_truncations) == (0, 0, 0)
    assert_same_episodes(converted.episodes, expected_episodes(steps))


def test_a_reset_without_an_episode_end_cuts_the_episode_there():
    """A second learn() resets the env and SB3 stores no end for the unfinished episode: the episode is
    cut there, truncated, with its own next observation (not the reset's)."""
    recorder = Recorder(gym.make("Pendulum-v1", max_episode_steps=200))  # no end in 2 x 30 steps
    model = SAC("MlpPolicy", recorder, learning_starts=1000, policy_kwargs=dict(net_arch=[8]), seed=0,
                device="cpu")  # fmt: skip
    model.learn(30)
    model.learn(30)  # reset_num_timesteps=True: SB3 resets the env
    assert recorder.cuts == 1
    converted = replay_buffer_episodes(model.replay_buffer)
    assert converted.n_cut == 1 and [len(ep["actions"]) for ep in converted.episodes] == [30, 30]
    assert_same_episodes(converted.episodes, expected_episodes(recorder.steps))


def test_full_buffer_starts_at_the_oldest_transition():
    buffer, (recorder,) = run_sac("Hopper-v5", 30, n_steps=260, buffer_size=100)
    assert buffer.full and buffer.pos != 0
    converted = replay_buffer_episodes(buffer)
    assert converted.n_transitions == 100
    assert_same_episodes(converted.episodes, expected_episodes(recorder.steps[-100:]))


def test_actions_return_to_env_units():
    """Pendulum's actions are in [-2, 2]; SB3 stores them in [-1, 1]."""
    buffer, (recorder,) = run_sac("Pendulum-v1", 40, n_steps=130, buffer_size=200)
    assert np.abs(buffer.actions[: buffer.pos]).max() <= 1.0
    converted = replay_buffer_episodes(buffer)
    assert np.abs(np.concatenate([ep["actions"] for ep in converted.episodes])).max() > 1.0
    want = expected_episodes(recorder.steps)
    assert [len(ep["actions"]) for ep in want] == [40, 40, 40, 10]
    assert_same_episodes(converted.episodes, want)


@pytest.mark.parametrize("full", [False, True], ids=["partial", "full"])
def test_optimize_memory_usage_layout(full):
    """The observation after an episode's end is overwritten in this layout: documented stand-ins."""
    size = 150 if full else 1000
    buffer, (recorder,) = run_sac("Hopper-v5", 30, n_steps=300, buffer_size=size, optimize_memory_usage=True)
    assert buffer.optimize_memory_usage and not hasattr(buffer, "next_observations")
    assert buffer.full == full
    steps = recorder.steps[-(size - 1) :] if full else recorder.steps
    converted = replay_buffer_episodes(buffer, max_episode_steps=30)
    want = expected_episodes(steps, optimized=True, max_episode_steps=30)
    assert_same_episodes(converted.episodes, want)
    n_ends = sum(1 for s in steps[:-1] if s[3] or s[4])
    assert converted.n_dropped + converted.n_placeholder_obs == n_ends
    assert converted.n_dropped > 0 and converted.n_placeholder_obs > 0
    assert converted.n_inferred_truncations >= converted.n_dropped
    # every next observation that is kept is the real one
    for ep, ep_want in zip(converted.episodes, want, strict=True):
        np.testing.assert_array_equal(ep["observations"][1:-1], ep_want["observations"][1:-1])


def test_without_timeouts_or_time_limit_every_end_is_a_termination():
    buffer, _ = run_sac("Hopper-v5", 30, n_steps=120, buffer_size=1000, optimize_memory_usage=True)
    with pytest.warns(UserWarning, match="every episode end is recorded as a termination"):
        converted = replay_buffer_episodes(buffer)
    assert converted.n_inferred_truncations == 0 and converted.n_dropped == 0
    assert not any(ep["truncations"].any() for ep in converted.episodes[:-1])


def test_parallel_envs_are_separate_streams():
    buffer, recorders = run_sac("Hopper-v5", 30, n_steps=200, buffer_size=1000, n_envs=2)
    assert buffer.n_envs == 2
    converted = replay_buffer_episodes(buffer)
    want = expected_episodes(recorders[0].steps) + expected_episodes(recorders[1].steps)
    assert_same_episodes(converted.episodes, want)


def test_buffers_that_cannot_be_converted():
    box = spaces.Box(-1, 1, (3,))
    with pytest.raises(ValueError, match="empty"):
        replay_buffer_episodes(ReplayBuffer(10, box, box, device="cpu"))
    with pytest.raises(TypeError, match="Dict observations"):
        replay_buffer_episodes(DictReplayBuffer(10, spaces.Dict({"x": box}), box, device="cpu"))


@pytest.fixture
def collect_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def saved_sac_buffer(tmp_path: Path, **kwargs) -> tuple[Path, list[Recorder]]:
    buffer, recorders = run_sac("Hopper-v5", 30, **kwargs)
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, buffer)
    return path, recorders


def test_cli_writes_a_minari_dataset_with_reference_scores(collect_root, tmp_path, capsys):
    path, (recorder,) = saved_sac_buffer(tmp_path, n_steps=200, buffer_size=1000)
    argv = ["--from-replay-buffer", str(path), "--env", "Hopper-v5", "--dataset-id", "mine/hopper/replay-v0"]
    authorship = ["--author", "Ada", "--author-email", "ada@example.org", "--code-permalink", "https://x/y"]
    assert collect.main([*argv, *authorship]) == 0
    assert "wrote mine/hopper/replay-v0" in capsys.readouterr().out
    ds = minari.load_dataset("mine/hopper/replay-v0")
    assert ds.total_steps == 200
    # Minari's authorship fields, which minari.create_dataset_from_buffers asks for
    assert set(ds.storage.metadata["author"]) == {"Ada"}  # Minari keeps authors as a set
    assert set(ds.storage.metadata["author_email"]) == {"ada@example.org"}
    assert ds.storage.metadata["code_permalink"] == "https://x/y"
    assert ds.storage.metadata["ref_min_score"] == D4RL_REF_SCORES["hopper"][0]
    assert ds.storage.metadata["ref_max_score"] == D4RL_REF_SCORES["hopper"][1]
    # the package's loader: next observations right across terminations and truncations
    data = load_dataset("mine/hopper/replay-v0")
    steps = recorder.steps
    np.testing.assert_array_equal(data.next_observations, np.array([s[5] for s in steps], dtype=np.float32))
    np.testing.assert_array_equal(data.terminations, [s[3] for s in steps])
    np.testing.assert_array_equal(data.truncations[:-1], [s[4] and not s[3] for s in steps[:-1]])
    assert data.truncations[-1] or data.terminations[-1]
    # an existing id needs --overwrite
    assert collect.main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_cli_optimized_layout_with_time_limit_flag(collect_root, tmp_path):
    path, (recorder,) = saved_sac_buffer(tmp_path, n_steps=200, buffer_size=1000, optimize_memory_usage=True)
    argv = ["--from-replay-buffer", str(path), "--env", "Hopper-v5", "--dataset-id", "mine/hopper/opt-v0"]
    assert collect.main([*argv, "--max-episode-steps", "30"]) == 0
    want = expected_episodes(recorder.steps, optimized=True, max_episode_steps=30)
    episodes = list(minari.load_dataset("mine/hopper/opt-v0").iterate_episodes())
    assert [len(ep.actions) for ep in episodes] == [len(ep["actions"]) for ep in want]
    for ep, ep_want in zip(episodes, want, strict=True):
        np.testing.assert_array_equal(ep.truncations, ep_want["truncations"])
        np.testing.assert_array_equal(ep.observations, ep_want["observations"])


def test_cli_bad_input_is_one_line(collect_root, tmp_path, capsys):
    path, _ = saved_sac_buffer(tmp_path, n_steps=40, buffer_size=100)
    other = tmp_path / "not_a_buffer.pkl"
    save_to_pkl(other, [1, 2, 3])
    base = ["--from-replay-buffer", str(path), "--dataset-id", "mine/x/replay-v0"]
    cases = [
        ([*base, "--env", "Pendulum-v1"], "does not match"),
        ([*base, "--env", "Hopper-v5", "--policy", "random"], "--policy does not apply"),
        (
            [*base, "--env", "Hopper-v5", "--policy", "random", "--deterministic"],
            "--deterministic do not apply",
        ),
        ([*base, "--env", "Hopper-v5", "--seed", "3"], "--seed does not apply"),  # a conversion draws nothing
        ([*base[:1], str(tmp_path / "nope.pkl"), *base[2:], "--env", "Hopper-v5"], "no replay buffer"),
        ([*base[:1], str(other), *base[2:], "--env", "Hopper-v5"], "holds a list, not an SB3 replay buffer"),
    ]
    for argv, message in cases:
        assert collect.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (collect_root / "mine").exists()  # nothing half-written


def test_a_buffer_whose_action_bounds_are_not_the_envs_is_refused(collect_root, tmp_path, capsys):
    """The buffer holds actions scaled to [-1, 1]: unscaled with another env's bounds of the same shape
    they would be silently wrong (Pendulum's torque is in [-2, 2])."""
    env = gym.make("Pendulum-v1")
    buffer = ReplayBuffer(10, env.observation_space, spaces.Box(-1.0, 1.0, (1,), np.float32), n_envs=1)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        action = np.zeros((1, 1), dtype=np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action[0])
        buffer.add(obs[None], next_obs[None], action, np.array([reward]), np.array([terminated]), [{}])
        obs = next_obs
    save_to_pkl(tmp_path / "b.pkl", buffer)
    argv = [
        "--from-replay-buffer",
        str(tmp_path / "b.pkl"),
        "--env",
        "Pendulum-v1",
        "--dataset-id",
        "mine/p/r-v0",
    ]
    assert collect.main(argv) == 2
    err = capsys.readouterr().err
    assert "action bounds" in err and "differ from Pendulum-v1's" in err
    assert not (collect_root / "mine").exists()


def test_an_env_registered_with_a_callable_is_refused_before_the_buffer_is_read(
    collect_root, tmp_path, capsys
):
    """gymnasium cannot serialise a callable entry_point into the dataset's env_spec: that failed with a
    raw ValueError only when the dataset was written, after the conversion."""
    gym.register(id="CallablePendulum-v0", entry_point=lambda **kw: gym.make("Pendulum-v1").unwrapped)
    try:
        argv = ["--from-replay-buffer", str(tmp_path / "absent.pkl"), "--env", "CallablePendulum-v0"]
        (tmp_path / "absent.pkl").write_bytes(b"")  # never read: the env is refused first
        assert collect.main([*argv, "--dataset-id", "mine/p/r-v0"]) == 2
        err = capsys.readouterr().err
        assert "Minari cannot store the spec of CallablePendulum-v0" in err and "'module:Class'" in err
        assert len(err.strip().splitlines()) == 1
    finally:
        gym.registry.pop("CallablePendulum-v0")
