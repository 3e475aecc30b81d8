"""Velocity-tracking error of ``control="dynamic"`` under the filter (what the buffer absorbs).

Runs the end-effector-into-obstacle adversary through the PSF filter in static clutter with
torque-level tracking and prints the median, 95th percentile and maximum of
``max_j |q̇_j − v_cmd,j|`` [rad/s] over all steps.

Run: ``python benchmarks/tracking_error.py [--episodes N]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from psf_gym.controllers import make_controller
from psf_gym.safety_suite import make_filtered_env


def main(episodes: int = 3, steps: int = 200) -> dict:
    env = make_filtered_env("psf_gym/FR3ReachClutter-v0", filter_on=True, control="dynamic")
    errs, collisions = [], 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        base = env.unwrapped
        ctrl = make_controller("adversarial:ee_into_obstacle")
        ctrl.reset(base, np.random.default_rng(seed))
        for _ in range(steps):
            obs, _, _, _, info = env.step(ctrl(obs, base))
            v_cmd = info["psf"]["action_safe"] * base.max_joint_velocity
            errs.append(float(np.abs(base.joint_velocities() - v_cmd).max()))
            collisions += int(info["collision"])
    env.close()
    e = np.array(errs)
    out = {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
           "max": float(e.max()), "collision_steps": collisions}
    print(f"tracking error max_j |qdot - v_cmd| [rad/s]: median {out['median']:.3f}, "
          f"p95 {out['p95']:.3f}, max {out['max']:.3f}; collision steps {collisions}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    a = parser.parse_args()
    main(a.episodes)
