#!/usr/bin/env python3
"""Vector environment throughput: environment steps per second of rally.VectorEnv with
seeded uniform random actions, for N = 1, 64 and 1024 environments (autoresets included).

    python trainer/python/bench.py [--seconds 3] [--sizes 1,64,1024]

The machine's other load shows in the figures: compare runs made side by side.
"""

import argparse
import os
import time

import numpy as np

import rally


def measure(num_envs, seconds, seed=0):
    env = rally.VectorEnv(num_envs, dist="forehand")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    # Actions drawn up front so the loop times the environment, not the generator.
    actions = rng.uniform(-1.0, 1.0, (64, num_envs, rally.JOINT_COUNT))
    steps = 0
    start = time.perf_counter()
    while True:
        for batch in actions:
            env.step(batch)
        steps += len(actions) * num_envs
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return steps / elapsed


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--sizes", default="1,64,1024")
    args = parser.parse_args()
    print(f"cores available: {len(os.sched_getaffinity(0))}")
    for n in (int(s) for s in args.sizes.split(",")):
        rate = measure(n, args.seconds)
        print(f"N = {n:>5}: {rate:>12,.0f} env steps/s ({rate / n:>10,.1f} vector steps/s)")


if __name__ == "__main__":
    main()
