import json
import os
import subprocess

import numpy as np
import pytest

import rally

torch = pytest.importorskip("torch")
from rally.torch_policy import RallyCnn, RallyHierarchical, RallyMlp, run_episode  # noqa: E402


def random_episode(seed, steps=200):
    return np.random.default_rng(seed).uniform(-2.0, 2.0, (steps, rally.OBS_LEN)).astype(np.float32)


def rust_actions(path, observations):
    policy = rally.Policy(path, action_filter=False)
    return policy.act_episode(observations).reshape(-1, rally.JOINT_COUNT)


def perturbed(module, seed):
    """The module with every parameter and the normalizer changed (a seeded draw)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=generator))
        module.obs_norm.mean.copy_(torch.rand(rally.OBS_LEN, generator=generator) - 0.5)
        module.obs_norm.std.copy_(0.3 + 1.7 * torch.rand(rally.OBS_LEN, generator=generator))
    return module


def test_shipped_blob_round_trip_rust_torch_rust(shipped_blob, tmp_path):
    observations = random_episode(0)
    module = rally.load_policy(shipped_blob)
    assert isinstance(module, RallyCnn)
    flat = torch.cat([p.detach().flatten() for p in module.parameters()]).numpy()
    assert np.array_equal(flat, rally.Policy(shipped_blob).flat())
    rust = rust_actions(shipped_blob, observations)
    torch_actions = run_episode(module, observations)
    assert np.abs(rust - torch_actions).max() <= 1e-5
    copy = tmp_path / "copy.safetensors"
    digest = rally.save_policy(module, copy)
    assert digest == rally.Policy(shipped_blob).content_hash
    assert np.array_equal(rust_actions(copy, observations), rust)


@pytest.mark.parametrize("make", [
    lambda: RallyCnn((8, 12, 8), (True, True, False), clip=3.0),
    lambda: RallyCnn((16, 32, 16), (True, True, True)),
    lambda: RallyCnn((5, 7, 8), (False, True, True), clip=5.0, action_filter_hz=5.0),
    lambda: RallyMlp((50, 10), clip=4.0),
    lambda: RallyMlp((32,)),
])
def test_torch_written_blob_runs_the_same_in_rust(make, tmp_path):
    torch.manual_seed(0)
    module = perturbed(make().eval(), 1)
    path = tmp_path / "policy.safetensors"
    rally.save_policy(module, path)
    observations = random_episode(2)
    expected = run_episode(module, observations)
    assert np.abs(rust_actions(path, observations) - expected).max() <= 1e-5
    again = rally.load_policy(path)
    assert type(again) is type(module)
    assert again.action_filter_hz == module.action_filter_hz
    for (name, a), (_, b) in zip(module.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), name
    assert rally.Policy(path).action_filter_hz == module.action_filter_hz


def test_python_loop_equals_rust_rollouts(shipped_blob):
    """TableTennisEnv stepped from Python with the Rust policy runs exactly the trainer's
    episodes (Worker::run_episode) for the same seeds."""
    kwargs = dict(dist="forehand", rewards={"st": 1.0, "dtr": 0.3, "ic": 0.2, "am": 0.1, "jrm": 0.2})
    rust = rally.rollouts(shipped_blob, 6, seed=21, **kwargs)
    env = rally.TableTennisEnv(**kwargs)
    policy = rally.Policy(shipped_blob)
    obs, _ = env.reset(seed=21)
    for k, expected in enumerate(rust):
        if k:
            obs, _ = env.reset()
        policy.reset()
        total, steps = 0.0, 0
        while True:
            obs, reward, terminated, truncated, info = env.step(policy.act(obs))
            total += reward
            steps += 1
            if terminated or truncated:
                break
        assert total == expected["episode_return"]
        assert steps == expected["steps"]
        assert (info["hit"], info["success"], info["legal_success"]) == (
            expected["hit"], expected["success"], expected["legal_success"])
        assert info["terms"] == expected["terms"]
    assert any(e["success"] for e in rust)


def test_evaluate_counts_the_same_episodes(shipped_blob):
    episodes, seed = 40, 5
    report = rally.evaluate(shipped_blob, "forehand", episodes, seed)
    assert report["episodes"] == episodes and report["seed"] == seed
    assert report["policy_hash"] == rally.Policy(shipped_blob).content_hash
    assert report == rally.evaluate(shipped_blob, "forehand", episodes, seed, threads=1)
    rust = rally.rollouts(shipped_blob, episodes, seed, dist="forehand")
    assert report["success"] == sum(r["success"] for r in rust) / episodes
    assert report["hit"] == sum(r["hit"] for r in rust) / episodes
    assert report["legal_success"] == sum(r["legal_success"] for r in rust) / episodes


def test_bad_blobs_raise_rust_messages(shipped_blob, tmp_path):
    with pytest.raises(rally.RallyError, match="missing.safetensors"):
        rally.load_policy(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a blob at all")
    for load in (rally.load_policy, rally.Policy, lambda p: rally.evaluate(p, "forehand", 1, 0)):
        with pytest.raises(rally.RallyError, match="junk.safetensors"):
            load(junk)
    with pytest.raises(rally.RallyError, match="unknown ball distribution"):
        rally.evaluate(shipped_blob, "sideways", 10, 0)
    with pytest.raises(rally.RallyError, match="episodes"):
        rally.evaluate(shipped_blob, "forehand", 0, 0)
    module = rally.load_policy(shipped_blob)
    with torch.no_grad():
        module.conv1.filter.weight[0, 0, 0] = float("nan")
    with pytest.raises(rally.RallyError, match="conv1.filter.weight"):
        rally.save_policy(module, tmp_path / "nan.safetensors")
    assert not (tmp_path / "nan.safetensors").exists()
    with torch.no_grad():
        module.conv1.filter.weight.fill_(3e38)
    with pytest.raises(rally.RallyError, match="probe"):
        rally.save_policy(module, tmp_path / "huge.safetensors")
    with pytest.raises(rally.RallyError, match="expected a RallyCnn, RallyMlp or RallyHierarchical"):
        rally.save_policy(torch.nn.Linear(2, 2), tmp_path / "x.safetensors")
    policy = rally.Policy(shipped_blob)
    with pytest.raises(rally.RallyError, match="10 values, expected 11"):
        policy.act(np.zeros(10, dtype=np.float32))
    with pytest.raises(rally.RallyError):
        policy.act(np.full(11, np.nan, dtype=np.float32))


@pytest.mark.skipif(not os.environ.get("RALLY_TRAINER"),
                    reason="RALLY_TRAINER (a trainer binary) not set")
def test_evaluate_equals_trainer_eval(shipped_blob, repo):
    for args in (dict(dist="forehand", episodes=60, seed=3),
                 dict(dist="full", episodes=30, seed=4, disturbed=True),
                 dict(dist="forehand", episodes=30, seed=5, config=repo / "experiments" / "forehand.toml")):
        command = [os.environ["RALLY_TRAINER"], "eval", "--params", str(shipped_blob), "--json",
                   "--dist", args["dist"], "--episodes", str(args["episodes"]),
                   "--seed", str(args["seed"])]
        if args.get("disturbed"):
            command.append("--disturbed")
        if "config" in args:
            command += ["--config", str(args["config"])]
        expected = json.loads(subprocess.run(command, check=True, capture_output=True,
                                             text=True).stdout)
        assert rally.evaluate(shipped_blob, **args) == expected


def test_hierarchical_blob_round_trips_rust_torch_rust(shipped_blob, tmp_path):
    forehand = rally.load_policy(shipped_blob)
    backhand = perturbed(rally.load_policy(shipped_blob), 3)
    module = RallyHierarchical(forehand, backhand, threshold_x=0.05, samples=6)
    path = tmp_path / "hierarchical.safetensors"
    digest = rally.save_policy(module, path)
    loaded = rally.load_policy(path)
    assert isinstance(loaded, RallyHierarchical)
    assert loaded.rule == module.rule
    for side in ("forehand", "backhand"):
        written, read = getattr(module, side).state_dict(), getattr(loaded, side).state_dict()
        assert written.keys() == read.keys()
        assert all(torch.equal(written[k], read[k]) for k in written)
    assert rally.save_policy(loaded, tmp_path / "again.safetensors") == digest
    assert digest != rally.Policy(shipped_blob).content_hash
    # A sub-network's tensors with the prefix stripped are a single module's state_dict,
    # and run as the Rust policy does.
    _, tensors = rally._rally.read_blob(str(path))
    state = {name[len("backhand."):]: torch.from_numpy(np.asarray(v).reshape(shape).copy())
             for name, shape, v in tensors if name.startswith("backhand.")}
    single = RallyCnn((8, 12, 8), (True, True, False), clip=backhand.obs_norm.clip)
    single.load_state_dict(state, strict=True)
    alone = tmp_path / "backhand.safetensors"
    rally.save_policy(single.eval(), alone)
    observations = random_episode(5)
    assert np.abs(run_episode(single, observations) - rust_actions(alone, observations)).max() <= 1e-5
    # A malformed rule is the Rust message.
    module.rule["samples"] = 1
    with pytest.raises(rally.RallyError, match="samples 1 is not in"):
        rally.save_policy(module, tmp_path / "bad.safetensors")
