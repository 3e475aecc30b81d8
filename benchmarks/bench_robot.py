"""Benchmark of the FR3 RobotModel: surface sampling and per-step kinematics.

Figures (medians of many repeats, after numba compilation):

* sample counts, coverage radius and (uncached) sampling time at ε ∈ {0.2, 0.1, 0.05, 0.01},
  next to the seed paper's Fig. 3 counts; Poisson-disk thinning (numba grid) against a
  sequential NumPy loop (baseline) on the ε = 0.05 dense cloud;
* ``kinematics(q, samples)`` (positions + Jacobians, 116-ish samples at ε = 0.05) against
  the pinocchio route (``computeJointJacobians`` + per-link SE3/Jacobian reads, NumPy per
  sample; baseline), checked to agree.

Run: ``python benchmarks/bench_robot.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

from psf_gym.robot import fr3
from psf_gym.robot.sampling import poisson_disk

PAPER_COUNTS = {0.2: 10, 0.1: 28, 0.05: 116, 0.01: 1699}


def _median(fn, repeats: int, warmup: int = 50) -> float:
    for _ in range(warmup):
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times))


def _naive_poisson(points: np.ndarray, order: np.ndarray, eps: float) -> np.ndarray:
    kept = np.empty((0, 3))
    keep = []
    for i in order:
        if kept.shape[0] == 0 or np.min(np.sum((kept - points[i]) ** 2, axis=1)) >= eps * eps:
            kept = np.vstack([kept, points[i]])
            keep.append(i)
    return np.sort(np.asarray(keep))


def _pinocchio_kinematics(robot, data, q, samples):
    """Baseline: pinocchio joint Jacobians, then NumPy per link (the textbook route)."""
    model = robot.pin_model
    pin.computeJointJacobians(model, data, q)
    pos = np.empty_like(samples.points)
    jac = np.empty((len(samples.link), 3, robot.nq))
    for li in range(len(robot.link_names)):
        sel = samples.link == li
        joint = int(robot._joint[li])
        m = data.oMi[joint] * pin.SE3(robot._placement[li])
        p = samples.points[sel] @ m.rotation.T + m.translation
        j6 = pin.getJointJacobian(model, data, joint, pin.LOCAL_WORLD_ALIGNED)
        r = p - data.oMi[joint].translation
        skew = np.zeros((len(r), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
        pos[sel] = p
        jac[sel] = j6[:3] - skew @ j6[3:]
    return pos, jac


def main(repeats: int = 20000) -> dict:
    """Run the benchmark, print tables and return the figures (seconds, counts)."""
    t0 = time.perf_counter()
    robot = fr3()
    build = time.perf_counter() - t0
    out: dict = {"build_s": build, "sampling": {}}
    print(f"fr3() build (incl. numba cache load): {build:.3f} s, links {robot.link_names}")
    print(
        f"\n{'eps [m]':>8} {'N':>6} {'paper N':>8} {'coverage [m]':>13} {'delta [m]':>10} "
        f"{'time [s]':>9}"
    )
    for eps in (0.2, 0.1, 0.05, 0.01):
        robot.sample_surface(eps, cache=False)  # warm caches of qhull/numba
        n_rep = 3 if eps < 0.02 else 7
        t = _median(lambda e=eps: robot.sample_surface(e, cache=False), n_rep, warmup=0)
        s = robot.sample_surface(eps)
        out["sampling"][eps] = {
            "count": len(s.link),
            "paper": PAPER_COUNTS[eps],
            "coverage_radius": s.coverage_radius,
            "delta": s.delta,
            "time_s": t,
        }
        print(
            f"{eps:8.2f} {len(s.link):6d} {PAPER_COUNTS[eps]:8d} {s.coverage_radius:13.4f} "
            f"{s.delta:10.4f} {t:9.3f}"
        )

    dense = robot.dense_surface(0.05)[5]
    order = np.random.default_rng(0).permutation(len(dense))
    fast = _median(lambda: poisson_disk(dense, 0.05, np.random.default_rng(0)), 50, warmup=3)
    slow = _median(lambda: _naive_poisson(dense, order, 0.05), 3, warmup=0)
    assert np.array_equal(
        poisson_disk(dense, 0.05, np.random.default_rng(0)), _naive_poisson(dense, order, 0.05)
    )
    out["poisson_disk"] = {"points": len(dense), "numba_s": fast, "numpy_loop_s": slow}
    print(
        f"\nPoisson-disk on fr3_link5's dense cloud ({len(dense)} pts, eps 0.05): "
        f"numba {fast * 1e3:.2f} ms, numpy loop {slow * 1e3:.1f} ms, x{slow / fast:.0f}"
    )

    samples = robot.sample_surface(0.05)
    data = robot.pin_model.createData()
    qs = np.random.default_rng(1).uniform(robot.q_min, robot.q_max, (64, robot.nq))
    for q in qs[:8]:
        a, b = robot.kinematics(q, samples), _pinocchio_kinematics(robot, data, q, samples)
        assert np.abs(a[0] - b[0]).max() < 1e-12 and np.abs(a[1] - b[1]).max() < 1e-12
    it = iter(range(10**9))
    kin = _median(lambda: robot.kinematics(qs[next(it) % 64], samples), repeats)
    posn = _median(lambda: robot.positions(qs[next(it) % 64], samples), repeats)
    ee = _median(lambda: robot.ee_jacobian(qs[next(it) % 64]), repeats)
    base = _median(
        lambda: _pinocchio_kinematics(robot, data, qs[next(it) % 64], samples),
        max(repeats // 10, 200),
    )
    out["kinematics"] = {
        "samples": len(samples.link),
        "kinematics_s": kin,
        "positions_s": posn,
        "ee_jacobian_s": ee,
        "pinocchio_numpy_s": base,
    }
    print(f"\nkinematics of {len(samples.link)} samples (median of {repeats}):")
    print(f"  kinematics (pos + jac) {kin * 1e6:8.1f} us   <- budget 50 us")
    print(f"  positions only         {posn * 1e6:8.1f} us")
    print(f"  ee_jacobian            {ee * 1e6:8.1f} us")
    print(f"  pinocchio + numpy      {base * 1e6:8.1f} us   (baseline, x{base / kin:.1f} slower)")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20000)
    main(parser.parse_args().repeats)
