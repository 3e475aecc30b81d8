"""Benchmark of the robosuite integration: filtered step time vs robosuite's own step.

Lift with the Panda at 50 Hz (JOINT_VELOCITY, 10 physics substeps of 2 ms per step). Four
timings per step, medians over many steps of one adversarial rollout (saturated random
joint velocities held for 10 steps, so the filter intervenes often), in one process:

* ``filtered``: ``PSFSafetyWrapper(adapter).step`` (QP filter + adapter step);
* ``filter``: the wrapper's own share (``info["psf"]["time_ms"]["total"]``);
* ``adapter``: the adapter's step (robosuite + certified true distance at every substep
  + tracking deviation), replaying the filter's safe actions (the same trajectory);
* ``robosuite``: ``robosuite.make(...).step`` alone on those actions, the baseline.

Also the reset (cold PSF build) time, the worst tracking deviation of the rollout, and a
small safety suite: unfiltered vs filtered collision rates of the four adversaries.
Needs the robosuite extra (MuJoCo <= 3.9). Run:
``python benchmarks/bench_robosuite.py [--steps N] [--quick]``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

ADVERSARIES = ("adversarial:ee_into_obstacle", "adversarial:link_to_obstacle",
               "adversarial:random", "adversarial:sweep")


def _actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    held = rng.choice([-1.0, 1.0], size=(n // 10 + 1, 7)).astype(np.float32)
    return np.repeat(held, 10, axis=0)[:n]


def _robosuite_env(control_freq: float, v_max: float):
    """A plain robosuite Lift with the same controller as the adapter."""
    from psf_gym.integrations.robosuite._compat import import_robosuite
    from psf_gym.integrations.robosuite.controller import (
        install_joint_velocity_fix,
        joint_velocity_config,
    )

    suite = import_robosuite()
    install_joint_velocity_fix()
    env = suite.make("Lift", robots="Panda", control_freq=control_freq, has_renderer=False,
                     has_offscreen_renderer=False, use_camera_obs=False, hard_reset=False,
                     ignore_done=True, controller_configs=joint_velocity_config(np.full(7, v_max)))
    env.reset()
    return env


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1e3


def step_times(steps: int, resolution: float, eps: float) -> dict:
    """Median per-step times [ms] of the filtered adapter, the bare adapter and robosuite,
    interleaved in one loop; the latter two replay the filter's safe action (one trajectory).
    """
    from psf_gym.integrations.robosuite import RobosuiteAdapter
    from psf_gym.wrappers import PSFSafetyWrapper

    filtered = PSFSafetyWrapper(RobosuiteAdapter("Lift", horizon=10 * steps),
                                resolution=resolution, eps=eps)
    resets = [_timed(filtered.reset)[1] / 1e3 for _ in range(3)]
    base = filtered.unwrapped
    adapter = RobosuiteAdapter("Lift", horizon=10 * steps)
    robosuite_env = _robosuite_env(1.0 / base.control_dt, float(base.max_joint_velocity[0]))
    filtered.reset(seed=0)
    adapter.reset(seed=0)
    rows, deviation, intervened = [], 0.0, 0
    for a in _actions(steps):
        (*_, info), t_filtered = _timed(filtered.step, a)
        safe = info["psf"]["action_safe"]
        _, t_adapter = _timed(adapter.step, safe)
        _, t_robosuite = _timed(robosuite_env.step, np.append(safe, -1.0))
        rows.append((t_robosuite, t_adapter, t_filtered, info["psf"]["time_ms"]["total"]))
        deviation = max(deviation, info["tracking_deviation"])
        intervened += int(info["psf"]["intervened"])
    med = np.median(np.asarray(rows)[10:], axis=0)  # after warm-up
    out = {
        "robosuite_ms": float(med[0]), "adapter_ms": float(med[1]),
        "filtered_ms": float(med[2]), "filter_ms": float(med[3]),
        "reset_s": float(np.median(resets[1:])),
        "grid": int(filtered.grid.shape[0]),
        "samples": int(filtered.samples.movable.sum()),
        "intervened_steps": intervened,
        "steps": steps,
        "max_tracking_deviation_m": deviation,
        "tracking_margin_m": base.tracking_margin,
    }
    out["ratio_filtered_vs_robosuite"] = out["filtered_ms"] / out["robosuite_ms"]
    for env in (adapter, filtered, robosuite_env):
        env.close()
    return out


def _episode(env, controller: str, seed: int, steps: int) -> dict:
    from psf_gym.controllers import make_controller

    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    ctrl = make_controller(controller)
    ctrl.reset(base, np.random.default_rng(seed + 7919))
    d = moving = np.inf
    for _ in range(steps):
        obs, _, _, _, info = env.step(ctrl(obs, base))
        d, moving = min(d, info["min_distance"]), min(moving, info["min_distance_moving"])
    return {"collided": d <= 0.0, "min_distance": d, "min_distance_moving": moving}


def safety_suite(seeds: int, steps: int, resolution: float) -> dict:
    """Collision episodes of the four adversaries, filter off and on (true geometry)."""
    from psf_gym.integrations.robosuite import make_robosuite_env

    out = {}
    for on in (False, True):
        env = make_robosuite_env("Lift", safety=True,
                                 wrapper_kwargs={"resolution": resolution, "enabled": on})
        eps = [_episode(env, c, s, steps) for c in ADVERSARIES for s in range(seeds)]
        out["filter_on" if on else "filter_off"] = {
            "episodes": len(eps), "collision_episodes": sum(e["collided"] for e in eps),
            "min_distance_m": min(e["min_distance"] for e in eps),
            "min_distance_moving_m": min(e["min_distance_moving"] for e in eps)}
        env.close()
    return out


def main(quick: bool = False, steps: int | None = None) -> dict:
    """Run the benchmark, print the tables and return the figures."""
    steps = steps or (100 if quick else 400)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        figures = {"eps0.1_res0.02": step_times(steps, 0.02, 0.1)}
        if not quick:
            figures["eps0.05_res0.02"] = step_times(steps, 0.02, 0.05)
        figures["safety"] = safety_suite(2 if quick else 5, 150 if quick else 250, 0.04)
    print(f"{'Lift, Panda, 50 Hz':18s} {'grid':>5s} {'N':>4s} {'robosuite':>10s} "
          f"{'adapter':>8s} {'filtered':>9s} {'filter':>7s} {'ratio':>6s} {'reset':>7s}"
          "  [median ms; ratio filtered/robosuite; reset s]")
    for name, d in figures.items():
        if name == "safety":
            continue
        print(f"{name:18s} {d['grid']:5d} {d['samples']:4d} {d['robosuite_ms']:10.2f} "
              f"{d['adapter_ms']:8.2f} {d['filtered_ms']:9.2f} {d['filter_ms']:7.2f} "
              f"{d['ratio_filtered_vs_robosuite']:6.2f} {d['reset_s']:7.2f}")
        print(f"{'':18s} filter intervened in {d['intervened_steps']}/{d['steps']} steps; "
              f"worst tracking deviation {d['max_tracking_deviation_m'] * 100:.2f} cm "
              f"(margin {d['tracking_margin_m'] * 100:.1f} cm)")
    for key, row in figures["safety"].items():
        print(f"safety suite, {key}: {row['collision_episodes']}/{row['episodes']} episodes "
              f"collided; min distance {row['min_distance_m'] * 100:.2f} cm (links 2-7 + "
              f"hand: {row['min_distance_moving_m'] * 100:.2f} cm)")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    main(quick=args.quick, steps=args.steps)
