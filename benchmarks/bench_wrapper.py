"""Benchmark of the filtered environment: steps/s and the per-step PSF pipeline by stage.

Static scene: raw env vs PSF-filtered env steps per second (same process, same seed,
same adversarial nominal actions), and their ratio. Dynamic scene: the whole per-step
pipeline (occupancy + buffer + warm Poisson update + ∂h/∂t + QP) broken down by stage, at
the 100³ grid with ε = 0.1, at 50³, and at ε = 0.05. Medians over the steps of a rollout.

Run: ``python benchmarks/bench_wrapper.py [--steps N] [--quick]``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import psf_gym.envs  # noqa: F401
from psf_gym.envs import ENV_IDS
from psf_gym.wrappers import PSFSafetyWrapper

CLUTTER, DYNAMIC = ENV_IDS[0], ENV_IDS[1]


def _actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Saturated random actions held for 20 steps: the filter intervenes often.
    held = rng.choice([-1.0, 1.0], size=(n // 20 + 1, 7)).astype(np.float32)
    return np.repeat(held, 20, axis=0)[:n]


def _steps_per_second(env: gym.Env, actions: np.ndarray, repeats: int) -> float:
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset(seed=r)
        rates.append(len(actions) / (time.perf_counter() - t0))
    return float(np.median(rates))


def static_throughput(steps: int, repeats: int) -> dict:
    """Raw vs filtered steps/s on the static clutter scene."""
    actions = _actions(steps)
    raw = gym.make(CLUTTER).unwrapped  # no wrappers at all: the fastest baseline
    filtered = PSFSafetyWrapper(gym.make(CLUTTER).unwrapped)
    _steps_per_second(filtered, actions[:20], 1)  # compile and warm up
    _steps_per_second(raw, actions[:20], 1)
    raw_sps = _steps_per_second(raw, actions, repeats)
    filt_sps = _steps_per_second(filtered, actions, repeats)
    return {"raw_steps_per_s": raw_sps, "filtered_steps_per_s": filt_sps,
            "ratio": filt_sps / raw_sps}


def dynamic_pipeline(resolution: float, eps: float, steps: int) -> dict:
    """Median per-stage times [ms] of the filtered dynamic scene."""
    env = PSFSafetyWrapper(gym.make(DYNAMIC), resolution=resolution, eps=eps)
    env.reset(seed=0)
    rows = []
    for a in np.zeros((steps, 7), dtype=np.float32):
        _, _, term, trunc, info = env.step(a)
        rows.append(info["psf"]["time_ms"])
        if term or trunc:
            env.reset(seed=1)
    rows = rows[5:]  # warm-up steps
    out = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    out["grid"] = env.grid.shape[0]
    out["samples"] = int(env.samples.movable.sum())
    env.close()
    return out


def main(quick: bool = False, steps: int | None = None) -> dict:
    steps = steps or (100 if quick else 400)
    figures = {"static": static_throughput(steps, 3 if quick else 5)}
    for name, res, eps in (("dynamic_100_eps0.1", 0.02, 0.1), ("dynamic_50_eps0.1", 0.04, 0.1),
                           ("dynamic_100_eps0.05", 0.02, 0.05)):
        figures[name] = dynamic_pipeline(res, eps, max(30, steps // 4))
    s = figures["static"]
    print(f"static clutter: raw {s['raw_steps_per_s']:.0f} steps/s, filtered "
          f"{s['filtered_steps_per_s']:.0f} steps/s, ratio {s['ratio']:.2f}")
    print(f"{'dynamic scene':24s} {'grid':>5s} {'N':>4s} {'occ':>7s} {'buffer':>7s} "
          f"{'poisson':>8s} {'qp':>7s} {'total':>8s}  [median ms]")
    for name, d in figures.items():
        if name == "static":
            continue
        print(f"{name:24s} {d['grid']:5d} {d['samples']:4d} {d['occupancy']:7.2f} "
              f"{d['buffer']:7.2f} {d['poisson']:8.2f} {d['qp']:7.3f} {d['total']:8.2f}")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    main(quick=args.quick, steps=args.steps)
