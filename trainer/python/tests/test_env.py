import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rally


def rollout(env, seed, episodes=2, action_seed=0):
    """Observations, rewards, flags and infos of `episodes` episodes with seeded random actions."""
    rng = np.random.default_rng(action_seed)
    trace = []
    obs, info = env.reset(seed=seed)
    trace.append(("reset", obs.copy(), info["episode_seed"]))
    for episode in range(episodes):
        if episode:
            obs, info = env.reset()
            trace.append(("reset", obs.copy(), info["episode_seed"]))
        while True:
            action = rng.uniform(-1, 1, rally.JOINT_COUNT).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            trace.append((obs.copy(), reward, terminated, truncated, info))
            if terminated or truncated:
                break
    return trace


def same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert len(x) == len(y)
        for u, v in zip(x, y):
            if isinstance(u, np.ndarray):
                assert u.dtype == v.dtype and np.array_equal(u, v)
            else:
                assert u == v


@pytest.mark.parametrize("kwargs", [
    dict(dist="forehand"),
    dict(dist="full", history=True, rewards={"st": 1.0, "dtr": 0.3, "ic": 0.2}),
    dict(dist="range:0.2,0.6", motor="kinematic", disturbed=True),
])
def test_env_checker(kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings too
        check_env(rally.TableTennisEnv(**kwargs), skip_render_check=True)


def test_experiment_file_and_registration(repo):
    env = gym.make(rally.ENV_ID, dist="forehand")
    obs, _ = env.reset(seed=3)
    assert obs.shape == (rally.OBS_LEN,) and obs.dtype == np.float32
    env = rally.TableTennisEnv(experiment=repo / "experiments" / "forehand.toml", stage="refine")
    weights = env.reward_weights
    assert weights["st"] == 1.0 and weights["landing_bonus"] == 0.5 and weights["jw"] == 0.0
    assert env.dist == "forehand"
    check_env(env.unwrapped if hasattr(env, "unwrapped") else env, skip_render_check=True)
    vec = gym.make_vec(rally.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", dist="full")
    obs, _ = vec.reset(seed=1)
    assert obs.shape == (3, rally.OBS_LEN)


def test_same_seed_same_episodes():
    a = rollout(rally.TableTennisEnv(dist="full", rewards={"st": 1, "dtr": 1}), seed=7, episodes=3)
    b = rollout(rally.TableTennisEnv(dist="full", rewards={"st": 1, "dtr": 1}), seed=7, episodes=3)
    same(a, b)
    c = rollout(rally.TableTennisEnv(dist="full", rewards={"st": 1, "dtr": 1}), seed=8, episodes=3)
    assert not np.array_equal(a[0][1], c[0][1])
    # Re-seeding the same environment replays its first episode.
    env = rally.TableTennisEnv(dist="full", rewards={"st": 1, "dtr": 1})
    rollout(env, seed=99, episodes=2)
    same(a, rollout(env, seed=7, episodes=3))


def test_history_window_is_the_policy_window():
    plain = rollout(rally.TableTennisEnv(), seed=5, episodes=1)
    window = rollout(rally.TableTennisEnv(history=True), seed=5, episodes=1)
    first = plain[0][1]
    assert np.array_equal(window[0][1], np.repeat(first[None], rally.HISTORY_LEN, axis=0))
    observations = [first] + [step[0] for step in plain[1:]]
    for t, step in enumerate(window[1:], start=1):
        expected = [observations[max(0, k)] for k in range(t - 7, t + 1)]
        assert np.array_equal(step[0], np.stack(expected))


def test_reward_is_the_episode_return_on_the_last_step():
    env = rally.TableTennisEnv(dist="forehand", rewards={"st": 1.0, "dtr": 0.5, "a": 0.1, "vm": 0.2})
    trace = rollout(env, seed=11, episodes=2)
    steps = [s for s in trace if not isinstance(s[0], str)]
    for obs, reward, terminated, truncated, info in steps:
        if terminated or truncated:
            terms = info["terms"]
            expected = terms["st"] + 0.5 * terms["dtr"] + 0.1 * terms["a"] + 0.2 * terms["vm"]
            assert reward == pytest.approx(expected, abs=1e-12)
            assert reward == info["episode_return"]
            assert info["termination"] in rally.TERMINATION_NAMES
        else:
            assert reward == 0.0
        assert set(info["events"]) <= set(rally.EVENT_NAMES)


def test_bad_input_raises_rust_messages(repo, tmp_path):
    with pytest.raises(rally.RallyError, match="unknown ball distribution"):
        rally.TableTennisEnv(dist="sideways")
    with pytest.raises(rally.RallyError, match="unknown field"):
        rally.TableTennisEnv(rewards={"sst": 1.0})
    with pytest.raises(rally.RallyError, match="motor"):
        rally.TableTennisEnv(motor="hydraulic")
    with pytest.raises(rally.RallyError, match="simulator"):
        rally.TableTennisEnv(simulator={"gravity": -1.0})
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nseed = 1\n[policy]\nbogus = 1\n')
    with pytest.raises(rally.RallyError, match="bad.toml"):
        rally.TableTennisEnv(experiment=bad)
    with pytest.raises(rally.RallyError, match="stage"):
        rally.TableTennisEnv(experiment=repo / "experiments" / "forehand.toml", stage="nope")
    env = rally.TableTennisEnv()
    with pytest.raises(rally.RallyError, match="call reset"):
        env.step(np.zeros(8))
    env.reset(seed=1)
    with pytest.raises(rally.RallyError, match="7 values, expected 8"):
        env.step(np.zeros(7))
    with pytest.raises(rally.RallyError, match="shape"):
        env.step(np.zeros((2, 4)))
    with pytest.raises(rally.RallyError, match="finite"):
        env.step(np.full(8, np.nan))
    with pytest.raises(rally.RallyError, match="seed"):
        env.reset(seed=-1)
    # Still usable after every refusal.
    env.step(np.zeros(8))


def test_motor_model_and_disturbances_change_the_world():
    def first_steps(**kwargs):
        env = rally.TableTennisEnv(**kwargs)
        obs, _ = env.reset(seed=2)
        out = [obs]
        for _ in range(30):
            obs, *_ = env.step(np.full(8, 0.8))
            out.append(obs)
        return np.stack(out)
    servo = first_steps()
    assert np.array_equal(servo, first_steps(motor="servo"))
    assert not np.array_equal(servo, first_steps(motor="kinematic"))
    assert not np.array_equal(servo, first_steps(disturbed=True))
    assert rally.TableTennisEnv(motor="kinematic")._core.robot_model.startswith("motor kinematic")
