import gymnasium as gym
import numpy as np
import pytest

import rally

KWARGS = dict(dist="full", rewards={"st": 1.0, "dtr": 0.3, "ic": 0.2, "am": 0.1})


def actions_for(rng, n):
    return rng.uniform(-1.2, 1.2, (n, rally.JOINT_COUNT)).astype(np.float32)


def test_vector_env_equals_single_envs():
    """Sub-environment i of a VectorEnv seeded s steps exactly as TableTennisEnv seeded s + i,
    through episode ends and next-step autoresets."""
    n, steps = 5, 700
    rng = np.random.default_rng(0)
    actions = [actions_for(rng, n) for _ in range(steps)]
    vec = rally.VectorEnv(n, **KWARGS)
    obs, _ = vec.reset(seed=40)
    vec_trace = [(obs.copy(),)]
    for a in actions:
        obs, reward, terminated, truncated, info = vec.step(a)
        vec_trace.append((obs.copy(), reward.copy(), terminated.copy(), truncated.copy(),
                          info["hit"].copy(), info["success"].copy(), info["events"].copy()))
    episodes_ended = 0
    for i in range(n):
        env = rally.TableTennisEnv(**KWARGS)
        obs, _ = env.reset(seed=40 + i)
        assert np.array_equal(obs, vec_trace[0][0][i])
        needs_reset = False
        for t, a in enumerate(actions, start=1):
            v_obs, v_reward, v_term, v_trunc, v_hit, v_success, v_events = vec_trace[t]
            if needs_reset:
                obs, _ = env.reset()
                needs_reset = False
                assert np.array_equal(obs, v_obs[i])
                assert (v_reward[i], v_term[i], v_trunc[i]) == (0.0, False, False)
                continue
            obs, reward, terminated, truncated, info = env.step(a[i])
            assert np.array_equal(obs, v_obs[i]), (i, t)
            assert reward == v_reward[i]
            assert (terminated, truncated) == (v_term[i], v_trunc[i])
            assert (info["hit"], info["success"]) == (v_hit[i], v_success[i])
            assert info["events"] == rally.env.decode_events(v_events[i])
            if terminated or truncated:
                needs_reset = True
                episodes_ended += 1
    assert episodes_ended >= 2 * n  # the comparison went through autoresets


def test_vector_env_deterministic_and_history_shape():
    def run():
        vec = rally.VectorEnv(64, history=True, **KWARGS)
        obs, _ = vec.reset(seed=3)
        assert obs.shape == (64, rally.HISTORY_LEN, rally.OBS_LEN)
        rng = np.random.default_rng(1)
        total = np.zeros(64)
        for _ in range(320):
            obs, reward, terminated, truncated, _ = vec.step(actions_for(rng, 64))
            total += reward
        return obs, total
    a, b = run(), run()
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.any(a[1] != 0.0)


def test_vector_env_api_and_errors():
    vec = gym.make_vec(rally.ENV_ID, num_envs=4, vectorization_mode="vector_entry_point",
                       dist="forehand")
    assert vec.observation_space.shape == (4, rally.OBS_LEN)
    assert vec.action_space.shape == (4, rally.JOINT_COUNT)
    obs, _ = vec.reset(seed=[1, 2, 3, 4])
    assert obs in vec.observation_space
    obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample())
    assert reward.shape == (4,) and terminated.dtype == bool and info["_hit"].all()
    inner = vec.unwrapped
    with pytest.raises(rally.RallyError, match=r"shape \[3, 8\], expected \[4, 8\]"):
        inner.step(np.zeros((3, 8)))
    bad = np.zeros((4, 8))
    bad[2, 5] = np.inf
    with pytest.raises(rally.RallyError, match="environment 2: action\\[5\\]"):
        inner.step(bad)
    with pytest.raises(rally.RallyError, match="3 seeds for 4"):
        inner.reset(seed=[1, 2, 3])
    with pytest.raises(rally.RallyError, match="num_envs"):
        rally.VectorEnv(0)
    inner.step(np.zeros((4, 8)))


def test_vector_env_equals_gymnasiums_sync_vector_env():
    """Gymnasium's own SyncVectorEnv over TableTennisEnvs (next-step autoreset) gives the same
    arrays as rally.VectorEnv."""
    n = 4
    sync = gym.vector.SyncVectorEnv([lambda: rally.TableTennisEnv(**KWARGS) for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    vec = rally.VectorEnv(n, **KWARGS)
    a, _ = sync.reset(seed=11)
    b, _ = vec.reset(seed=11)
    assert np.array_equal(a, b)
    rng = np.random.default_rng(2)
    dones = 0
    for _ in range(400):
        actions = actions_for(rng, n)
        x = sync.step(actions)
        y = vec.step(actions)
        for u, v in zip(x[:4], y[:4]):
            assert np.array_equal(u, v)
        assert np.array_equal(x[4]["hit"], y[4]["hit"])
        dones += int((x[2] | x[3]).sum())
    assert dones >= n
