"""Steps per second of the landing env from Python, to set beside the Rust figures of
`cargo bench --workspace --bench env` (its "random actions" column): `frontier` tasks,
uniformly random actions, resets counted, the single env and the vector env of 8 envs on 2
threads.

    .venv/bin/python python/bench.py [STEPS]
"""

import sys
import time

import numpy as np

import uav_ugv_landing


def single(steps):
    env = uav_ugv_landing.LandingEnv(scenario="frontier")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
        if terminated or truncated:
            env.reset(seed=k + 1)
    return steps / (time.perf_counter() - start)


def vector(steps, n=8, threads=2):
    envs = uav_ugv_landing.LandingVectorEnv(n, threads=threads, scenario="frontier")
    rng = np.random.default_rng(0)
    envs.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps // n):
        envs.step(rng.uniform(-1, 1, (n, 3)).astype(np.float32))
    return (steps // n) * n / (time.perf_counter() - start)


if __name__ == "__main__":
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    print(f"single env: {single(steps):.0f} steps/s; vector env of 8 on 2 threads: {vector(steps):.0f} steps/s")
