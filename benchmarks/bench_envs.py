"""Raw environment throughput of the FR3 reaching environments.

For each environment and control mode: median steps/s over repeats of 500 steps with random
actions (warm: numba compiled, scene reset outside the timing, no termination), and the same
env with a naive distance check (``mj_geomDistance`` on every robot x obstacle pair at every
substep) as the same-run baseline. Also: median ``reset()`` and ``depth_point_cloud()`` times
and the steps/s through ``gym.make``'s wrappers.

Run: ``python benchmarks/bench_envs.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from psf_gym.envs import fr3_reach
from psf_gym.envs.distance import DistanceQuery

STEPS = 500


class NaiveDistance(DistanceQuery):
    """Baseline: every pair, every substep, no broad phase."""

    def min_distance(self, data, best=None):
        best = self.cutoff if best is None else min(best, self.cutoff)
        return min(best, float(self.pairwise(data).min())) if self._obst_list else best

    def min_distance_multi(self, datas, xpos, xmat):
        return min(self.min_distance(d) for d in datas)


def _make(name: str, control: str, naive: bool):
    cls = fr3_reach.FR3ReachClutterEnv if name == "clutter" else fr3_reach.FR3ReachDynamicEnv
    env = cls(control=control, terminate_on_success=False)
    if naive:
        d = env._dist
        env._dist = NaiveDistance(env.model, d.robot, d.obstacles, d.cutoff)
        env.stepper.dist = env._dist
    env.reset(seed=0)
    return env


def _steps_per_second(env, repeats: int, steps: int = STEPS) -> tuple[float, float]:
    """Median steps per second of process CPU time and of wall-clock time.

    The machine is shared: wall-clock rates drop with other processes' load, CPU-time rates
    much less, so both are reported.
    """
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 7)).astype(np.float32)
    for a in actions[:50]:  # warm-up (numba dispatch, caches)
        env.step(a)
    cpu, wall = [], []
    for r in range(repeats):
        env.reset(seed=r)
        c0, w0 = time.process_time(), time.perf_counter()
        for a in actions:
            env.step(a)
        cpu.append(steps / max(time.process_time() - c0, 1e-9))
        wall.append(steps / (time.perf_counter() - w0))
    return float(np.median(cpu)), float(np.median(wall))


def _median_time(fn, repeats: int) -> float:
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(repeats: int = 7) -> dict:
    """Run the benchmark, print a table and return the figures (steps/s, seconds)."""
    import gymnasium as gym

    import psf_gym.envs  # noqa: F401  (registration)

    results: dict = {}
    print(f"{'env':8s} {'control':10s} {'steps/s cpu':>12s} {'wall':>7s} {'naive cpu':>10s} "
          f"{'ratio':>6s} {'reset ms':>9s} {'cloud ms':>9s}")
    for name in ("clutter", "dynamic"):
        for control in ("kinematic", "dynamic"):
            env = _make(name, control, naive=False)
            fast, fast_wall = _steps_per_second(env, repeats)
            slow, _ = _steps_per_second(_make(name, control, naive=True), max(3, repeats // 2))
            reset = _median_time(lambda i, e=env: e.reset(seed=100 + i), repeats * 3)
            cloud = _median_time(lambda i, e=env: e.depth_point_cloud(), repeats * 3)
            results[f"{name}_{control}"] = {
                "steps_per_s_cpu": fast, "steps_per_s_wall": fast_wall,
                "naive_steps_per_s_cpu": slow, "speedup": fast / slow, "reset_s": reset,
                "point_cloud_s": cloud}
            print(f"{name:8s} {control:10s} {fast:12.0f} {fast_wall:7.0f} {slow:10.0f} "
                  f"{fast / slow:6.2f} {reset * 1e3:9.2f} {cloud * 1e3:9.2f}")
    wrapped = gym.make("psf_gym/FR3ReachClutter-v0", terminate_on_success=False)
    wrapped.reset(seed=0)
    cpu, wall = _steps_per_second(wrapped, repeats)
    results["clutter_kinematic_gym_make"] = {"steps_per_s_cpu": cpu, "steps_per_s_wall": wall}
    print(f"gym.make(FR3ReachClutter-v0), all wrappers: {cpu:.0f} steps/s cpu, {wall:.0f} wall")
    results["load_average"] = os.getloadavg()[0]
    print(f"load average during the run: {results['load_average']:.1f} on {os.cpu_count()} cores")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    main(parser.parse_args().repeats)
