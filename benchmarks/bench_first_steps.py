"""First steps of each scene in a fresh process: what the numba warm-up leaves to compile.

A kernel that ``python -m psf_gym.warmup`` did not compile (or compiled for other argument
types) is compiled at its first use, which stalls that reset or step for seconds. Run this
right after the warm-up on a fresh install or clean clone (the on-disk cache then holds only
what the warm-up compiled):

    python -m psf_gym.warmup && python benchmarks/bench_first_steps.py

Per scene (filtered, held-still robot, ``--steps`` steps): the reset's wall time, the slowest
step, how many steps took over 100 ms and the steps' time above their median in total (the
stalls). A second run in the same tree shows the cached figures.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import psf_gym.envs  # noqa: F401
from psf_gym.envs import ENV_IDS
from psf_gym.wrappers import PSFSafetyWrapper


def first_steps(env_id: str, steps: int) -> dict:
    """Reset and step times [s] of a filtered env in this process."""
    env = PSFSafetyWrapper(gym.make(env_id))
    t = time.perf_counter()
    env.reset(seed=0)
    reset = time.perf_counter() - t
    times = np.empty(steps)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    for n in range(steps):
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        times[n] = time.perf_counter() - t
        if terminated or truncated:
            env.reset(seed=n + 1)
    env.close()
    return {"reset": reset, "slowest": float(times.max()),
            "over_100ms": int(np.count_nonzero(times > 0.1)),
            "stalls": float(np.clip(times - np.median(times), 0.0, None).sum())}


def main(steps: int | None = None) -> dict:
    """Print and return the figures of every scene."""
    if steps is None:
        ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
        ap.add_argument("--steps", type=int, default=300)
        steps = ap.parse_args().steps
    out = {}
    print(f"{'scene':34s} {'reset [s]':>9s} {'slowest step [s]':>16s} {'> 100 ms':>8s} "
          f"{'time above median [s]':>21s}")
    for env_id in ENV_IDS:
        r = out[env_id] = first_steps(env_id, steps)
        print(f"{env_id:34s} {r['reset']:9.3f} {r['slowest']:16.3f} {r['over_100ms']:8d} "
              f"{r['stalls']:21.3f}")
    return out


if __name__ == "__main__":
    main()
