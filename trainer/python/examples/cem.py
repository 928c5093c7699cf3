#!/usr/bin/env python3
"""Cross-entropy method in NumPy over a linear policy, on rally.VectorEnv.

The policy is linear in the ball: a joint target q* = q0 + W (ball - c) + b (q0 the
episode's first joint positions, c the middle of the robot's half; 8 x 3 weights and 8
biases), tracked by a proportional velocity command, actions = clip(K (q* - q) / v_max). Each generation samples a population of parameter vectors
from a diagonal Gaussian, runs every candidate on the same few throws (one VectorEnv of
population x episodes environments, stepped in Rust), and refits the Gaussian to the best
candidates. Everything is seeded.

    python trainer/python/examples/cem.py [--generations 20] [--population 48] [--episodes 16]

The reward is the trainer's ST, DTR and DCPS terms with light IC, BBR and PH penalties.
Prints each generation's mean and elite returns and hit rate, and at the end the mean
policy's return before and after, on the training throws and on held-out ones.
"""

import argparse
import time

import numpy as np

import rally

REWARDS = {"st": 1.0, "dtr": 0.3, "dcps": 0.5, "ic": 0.2, "bbr": 0.2, "ph": 0.1}
J = rally.JOINT_COUNT
BALL_CENTRE = np.array([0.0, -0.7, 0.3])
GAIN = 10.0  # 1/s: the velocity command per unit of target error
VELOCITY_LIMITS = np.array(rally.VELOCITY_LIMITS)
PARAMS = J * 4
TIE_BREAK = 1e-4


def act(theta, observations, start):
    """Actions of one parameter vector per environment: theta (N, PARAMS), observations
    (N, 11), start (N, 8) the episodes' first joint positions."""
    weights = theta[:, : J * 3].reshape(-1, J, 3)
    bias = theta[:, J * 3:]
    ball = observations[:, J:].astype(np.float64) - BALL_CENTRE
    target = start + np.einsum("nji,ni->nj", weights, ball) + bias
    error = target - observations[:, :J]
    return np.clip(GAIN * error / VELOCITY_LIMITS, -1.0, 1.0)


def episode_returns(env, theta, seeds):
    """Each environment's first episode with its own parameters; returns and hits."""
    observations, _ = env.reset(seed=seeds)
    start = observations[:, :J].astype(np.float64)
    n = env.num_envs
    returns = np.zeros(n)
    hits = np.zeros(n, dtype=bool)
    running = np.ones(n, dtype=bool)
    while running.any():
        observations, rewards, terminated, truncated, info = env.step(act(theta, observations, start))
        returns += np.where(running, rewards, 0.0)
        done = running & (terminated | truncated)
        hits[done] = info["hit"][done]
        running &= ~done
    return returns, hits


def run(generations=20, population=48, episodes=16, elite_fraction=0.25, seed=0,
        init_std=0.2, eval_episodes=32, dist="forehand", log=print):
    rng = np.random.default_rng(seed)
    mean = np.zeros(PARAMS)
    std = np.full(PARAMS, init_std)
    elites = max(2, int(round(elite_fraction * population)))
    train_env = rally.VectorEnv(population * episodes, dist=dist, rewards=REWARDS)
    eval_env = rally.VectorEnv(eval_episodes, dist=dist, rewards=REWARDS)
    throws = [seed * 10**6 + k for k in range(episodes)]
    # Held-out throws: seeds far from the training ones.
    held_out = [10**9 + seed * 10**4 + k for k in range(eval_episodes)]
    train_mean_env = rally.VectorEnv(episodes, dist=dist, rewards=REWARDS)

    def evaluate(theta):
        """The policy's mean return and hit rate on the training and the held-out throws."""
        train, _ = episode_returns(train_mean_env, np.tile(theta, (episodes, 1)), throws)
        returns, hits = episode_returns(eval_env, np.tile(theta, (eval_episodes, 1)), held_out)
        return {"train_return": train.mean(), "held_out_return": returns.mean(),
                "held_out_hit_rate": hits.mean()}

    before = evaluate(mean)
    history = []
    start = time.perf_counter()
    for generation in range(generations):
        candidates = mean + std * rng.standard_normal((population, PARAMS))
        # Every candidate of every generation sees the same throws (common random numbers:
        # differences in return are differences of the policies).
        seeds = [throws[k] for _ in range(population) for k in range(episodes)]
        theta = np.repeat(candidates, episodes, axis=0)
        returns, hits = episode_returns(train_env, theta, seeds)
        scores = returns.reshape(population, episodes).mean(axis=1)
        # Many candidates miss every throw and tie; the tie goes to the smaller change.
        ranking = scores - TIE_BREAK * np.square(candidates).sum(axis=1)
        best = np.argsort(ranking)[::-1][:elites]
        mean = candidates[best].mean(axis=0)
        std = np.maximum(candidates[best].std(axis=0), 0.02)
        history.append(scores.mean())
        log(f"generation {generation:>3}: mean return {scores.mean():+.3f}, elite {scores[best].mean():+.3f}, "
            f"hit rate {hits.mean():.2f}, {time.perf_counter() - start:.1f} s")
    after = evaluate(mean)
    log(f"mean policy: return on the {episodes} training throws {before['train_return']:+.3f} -> "
        f"{after['train_return']:+.3f}; on {eval_episodes} held-out throws "
        f"{before['held_out_return']:+.3f} -> {after['held_out_return']:+.3f}, hit rate "
        f"{before['held_out_hit_rate']:.2f} -> {after['held_out_hit_rate']:.2f}")
    return {"before": before, "after": after, "history": history, "theta": mean}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=20)
    parser.add_argument("--population", type=int, default=48)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dist", default="forehand")
    args = parser.parse_args()
    run(args.generations, args.population, args.episodes, seed=args.seed, dist=args.dist)


if __name__ == "__main__":
    main()
