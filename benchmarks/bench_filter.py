"""Benchmark of the full-body safety filter on the FR3 in a cluttered PSF scene.

Figures (median wall time per call, warm, after compilation; one run):

* whole ``SafetyFilter.filter`` call (kinematics, Jacobians, PSF queries, QP build, solve,
  result) at ε = 0.1 and ε = 0.05, DAQP and OSQP, over states near obstacles with
  adversarial commands — both over every call and over the calls that needed the QP;
* the same calls through the stage-by-stage reference path (``filter(..., reference=True)``,
  the pre-fusion pipeline; ratio = reference / fused) and the fused call's stages: the
  fused front kernel (kinematics → field → bounds → rows → check of v_nom), the DAQP
  update + solve, the certification of its x and the result;
* the QP solve alone at 1,700 CBF rows (ε = 0.01 samples, every k-th kept) and at all
  ε = 0.01 samples, DAQP and OSQP (the same-run baseline; ratio = OSQP / DAQP).

Run: ``python benchmarks/bench_filter.py [--quick]``.
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np

from psf_gym.filter import FilterStatus, SafetyFilter
from psf_gym.geometry import Box, Sphere
from psf_gym.grid import VoxelGrid
from psf_gym.pipeline import PSFPipeline
from psf_gym.robot import fr3

DT = 0.01
ALPHA = 10.0
SHAPES = (Box((0.55, 0.35, 0.3), (0.08, 0.08, 0.3)), Sphere((0.45, -0.35, 0.7), 0.1),
          Box((-0.3, 0.5, 0.9), (0.1, 0.1, 0.05)), Sphere((0.1, -0.55, 0.35), 0.12))


@functools.lru_cache(maxsize=4)
def scene(robot, eps: float, resolution: float = 0.02):
    """The robot's samples at ε and the PSF of :data:`SHAPES` inflated for them."""
    samples = robot.sample_surface(eps)
    n = round(2.0 / resolution)
    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (n, n, n))
    pipe = PSFPipeline(grid, samples.coverage_radius, border=(True,) * 4 + (False, True))
    pipe.build_from_shapes(SHAPES)
    return samples, pipe.psf


def states(robot, samples, psf, count: int, seed: int = 0):
    """Configurations around q_home with every movable h in (0, 0.02]: close to obstacles."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        q = np.clip(robot.q_home + rng.normal(size=robot.nq) * 0.5, robot.q_min, robot.q_max)
        h = psf.query(robot.positions(q, samples)).value[samples.movable]
        if 0.0 < h.min() <= 0.02:
            out.append(q)
    return out


def adversarial(robot, samples, psf, q, rng):
    """A full-speed command pushing the closest sample down its gradient, plus noise."""
    pos, jac = robot.kinematics(q, samples)
    fq = psf.query(pos)
    m = np.flatnonzero(samples.movable)
    i = m[np.argmin(fq.value[m])]
    g = fq.gradient[i] @ jac[i]
    v = -g / (np.linalg.norm(g) + 1e-12) + rng.normal(size=robot.nq) * 0.3
    return np.clip(v, -1, 1) * robot.v_max


def _median_us(times) -> float:
    return float(np.median(times) * 1e6)


def bench_filter_call(robot, eps: float, calls: int, repeats: int) -> dict:
    samples, psf = scene(robot, eps)
    qs = states(robot, samples, psf, calls)
    rng = np.random.default_rng(1)
    cmds = [adversarial(robot, samples, psf, q, rng) for q in qs]
    out = {"eps": eps, "movable": int(samples.movable.sum())}
    for solver in ("daqp", "osqp"):
        f = SafetyFilter(robot, samples, alpha=ALPHA, dt=DT, solver=solver)
        for q, v in zip(qs[:20], cmds[:20], strict=True):  # compile and warm the workspace
            f.filter(q, v, psf)
        wall, solved, qp = [], [], []
        for _ in range(repeats):
            for q, v in zip(qs, cmds, strict=True):
                t0 = time.perf_counter()
                res = f.filter(q, v, psf)
                t = time.perf_counter() - t0
                wall.append(t)
                if res.status is FilterStatus.SOLVED:
                    solved.append(t)
                    qp.append(res.solve_time)
        out[solver] = {"call_us": _median_us(wall), "solved_call_us": _median_us(solved),
                       "qp_us": _median_us(qp), "solved_fraction": len(solved) / len(wall)}
        if solver == "daqp":
            out["reference_us"] = _reference_call(f, qs, cmds, psf, repeats)
            out["stages_us"] = _stages(f, qs, cmds, psf, repeats)
    return out


def _reference_call(f, qs, cmds, psf, repeats: int) -> float:
    """Median whole call [µs] through the stage-by-stage reference path, interleaved with
    nothing else so that it sees the same machine state as the fused calls just before."""
    times = []
    for _ in range(repeats):
        for q, v in zip(qs, cmds, strict=True):
            t0 = time.perf_counter()
            f.filter(q, v, psf, reference=True)
            times.append(time.perf_counter() - t0)
    return _median_us(times)


def _stages(f, qs, cmds, psf, repeats: int) -> dict:
    """Median time [µs] of each stage of the fused call, re-run stage by stage: the front
    kernel, DAQP (update + solve, Python wrapper included) and the compiled certification
    of its x together with the result arrays (``FusedStep.finish``)."""
    from psf_gym.filter.escape import VERIFY_TOL
    from psf_gym.filter.safety_filter import ACTIVE_TOL

    fused, qp = f._fused, f.builder.qp
    stages = {"front kernel": [], "DAQP update+solve": [], "certify + result": []}
    for _ in range(repeats):
        for q, v in zip(qs, cmds, strict=True):
            t0 = time.perf_counter()
            outcome, _ = fused.run(f, q, v, psf, 0.0)
            t1 = time.perf_counter()
            stages["front kernel"].append(t1 - t0)
            if outcome != 0:  # only the calls that need the QP (SOLVE)
                continue
            out = f.solver.solve(qp)
            t2 = time.perf_counter()
            fused.finish(f, out.x, out.time, 0.0, t2, True, VERIFY_TOL, ACTIVE_TOL)
            stages["DAQP update+solve"].append(t2 - t1)
            stages["certify + result"].append(time.perf_counter() - t2)
    return {k: _median_us(x) for k, x in stages.items() if x}


def bench_qp_alone(robot, rows: int | None, calls: int, repeats: int) -> dict:
    samples, psf = scene(robot, 0.01)
    if rows is not None:
        m = np.flatnonzero(samples.movable)
        keep = m[np.linspace(0, len(m) - 1, rows).round().astype(int)]
        mov = np.zeros_like(samples.movable)
        mov[keep] = True
        samples = samples._replace(movable=mov)
    qs = states(robot, samples, psf, calls, seed=2)
    rng = np.random.default_rng(3)
    out = {"rows": int(samples.movable.sum())}
    for solver in ("daqp", "osqp"):
        f = SafetyFilter(robot, samples, alpha=ALPHA, dt=DT, solver=solver)
        problems = []
        for q in qs:
            v = adversarial(robot, samples, psf, q, rng)
            res = f.filter(q, v, psf)
            if res.status is FilterStatus.SOLVED:
                problems.append((q, v))
        times = []
        for _ in range(repeats):
            for q, v in problems:
                f.filter(q, v, psf)  # rebuilds this problem's QP in place
                t0 = time.perf_counter()
                f.solver.solve(f.builder.qp)
                times.append(time.perf_counter() - t0)
        out[solver] = {"qp_us": _median_us(times), "problems": len(problems)}
    return out


def main(quick: bool = False) -> dict:
    """Run every case; return the figures (µs) as a nested dict and print a table."""
    robot = fr3()
    calls, repeats = (20, 3) if quick else (100, 10)
    print(f"SafetyFilter on FR3, dt = {DT} s, alpha = {ALPHA} 1/s; median µs per call")
    print(f"{'case':<28}{'rows':>6}{'DAQP':>10}{'OSQP':>10}{'OSQP/DAQP':>11}", flush=True)
    figures = {}
    for key, eps in (("eps_0.1", 0.1), ("eps_0.05", 0.05)):
        figures[key] = r = bench_filter_call(robot, eps, calls, repeats)
        for what, label in (("call_us", "whole call"), ("solved_call_us", "whole call, QP solved"),
                            ("qp_us", "QP solve in call")):
            d, o = r["daqp"][what], r["osqp"][what]
            print(f"{'ε=' + str(r['eps']) + ' ' + label:<28}{r['movable']:>6}{d:>10.1f}{o:>10.1f}"
                  f"{o / d:>11.1f}")
        print(f"{'':<28}  QP needed in {100 * r['daqp']['solved_fraction']:.0f}% of calls",
              flush=True)
        ref = r["reference_us"]
        print(f"{'ε=' + str(r['eps']) + ' reference path':<28}{r['movable']:>6}{ref:>10.1f}"
              f"{'':>10}{ref / r['daqp']['call_us']:>11.2f}  (reference / fused, DAQP)")
        for stage, us in r["stages_us"].items():
            print(f"{'  fused: ' + stage:<34}{us:>10.1f}")
    for key, label, rows, n in (("qp_1700", "QP alone, ε=0.01 subset", 1700, calls // 4 + 5),
                                ("qp_eps_0.01", "QP alone, ε=0.01", None, calls // 10 + 3)):
        figures[key] = r = bench_qp_alone(robot, rows, n, max(repeats // 3, 1))
        d, o = r["daqp"]["qp_us"], r["osqp"]["qp_us"]
        print(f"{label:<28}{r['rows']:>6}{d:>10.1f}{o:>10.1f}{o / d:>11.1f}", flush=True)
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer states and repeats")
    main(quick=parser.parse_args().quick)
