"""Benchmark of the PSF core: rasterize + buffer, the exact EDT, and SafetyFunction queries.

Scene: the default workspace (-1, 1)^2 x (0, 2) m at 100^3 (2 cm), 5 spheres + 5 rotated
boxes. Figures (medians of many repeats, after compilation, same run as their baselines):

* analytic path: ``buffer_shapes`` (rasterize 10 primitives inflated by 0.15 m + border) vs
  evaluating every shape on every cell centre with numpy (naive);
* voxel path: ``buffer`` of an arbitrary occupancy (the shapes plus a random point cloud):
  the windowed transform (exact below the radius, what a threshold needs) vs the same buffer
  through the envelope EDT (the previous method) vs thresholding
  :func:`scipy.ndimage.distance_transform_edt`; and the exact squared EDT itself (windowed
  when that is provably exact, else envelopes) vs the envelopes alone and scipy;
* 1000-point ``evaluate`` / ``query`` (value, gradient, dh/dt), random and clustered points,
  vs the previous path (the reference kernel ``_eval_range``, same bits, with the previous
  allocations) and scipy's ``RegularGridInterpolator`` (trilinear values only, no
  gradient); also with a cold cache (16 MB streamed before each call, as the Poisson solve
  does before the filter's query in a dynamic scene; the streaming is not timed);
* ``SafetyFunction.update`` at 100^3 (copy and finiteness check; ∂h/∂t needs no pass: the
  queries form it from the kept previous samples).

Columns: median and 10th percentile (the uncontended time on a shared machine).

Run: ``python benchmarks/bench_core.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import importlib
import time

import numpy as np
from scipy import ndimage
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial.transform import Rotation

from psf_gym.buffer import buffer, buffer_shapes, squared_edt
from psf_gym.field import SafetyFunction, _eval_range
from psf_gym.geometry import Box, Sphere
from psf_gym.grid import VoxelGrid

INFLATE = 0.15


def scene(seed: int = 7) -> list:
    """Five spheres and five rotated boxes inside the default workspace."""
    rng = np.random.default_rng(seed)
    out = []
    for n in range(10):
        c = rng.uniform([-0.7, -0.7, 0.3], [0.7, 0.7, 1.7])
        if n % 2 == 0:
            out.append(Sphere(c, float(rng.uniform(0.06, 0.14))))
        else:
            rot = Rotation.random(random_state=seed + n).as_matrix()
            out.append(Box(c, rng.uniform(0.04, 0.12, size=3), rot))
    return out


_P10: dict[str, float] = {}


def _median(fn, repeats: int, key: str | None = None, setup=None) -> float:
    fn()
    times = np.empty(repeats)
    for n in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        times[n] = time.perf_counter() - t0
    if key is not None:
        # The 10th percentile shows the uncontended time on a shared, noisy machine.
        _P10[key] = float(np.percentile(times, 10))
    return float(np.median(times))


def _naive_rasterize(grid: VoxelGrid, shapes, inflate: float) -> np.ndarray:
    centres = grid.points().reshape(-1, 3)
    occ = np.zeros(len(centres), dtype=bool)
    for s in shapes:
        occ |= s.signed_distance(centres) <= inflate
    return occ.reshape(grid.shape)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print a table and return the figures (seconds, ratios)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args(argv)
    rep = args.repeats
    grid = VoxelGrid()
    shapes = scene()
    rng = np.random.default_rng(0)
    res: dict = {}

    def timed(key: str, fn, repeats: int, setup=None) -> None:
        res[key] = _median(fn, repeats, key, setup)

    timed("rasterize_s", lambda: grid.rasterize(shapes, INFLATE), rep)
    timed("rasterize_buffer_s", lambda: buffer_shapes(grid, shapes, INFLATE), rep)
    timed("naive_rasterize_s", lambda: _naive_rasterize(grid, shapes, INFLATE),
          max(rep // 20, 5))
    assert np.array_equal(grid.rasterize(shapes, INFLATE), _naive_rasterize(grid, shapes, INFLATE))

    occ = grid.rasterize(shapes) | grid.rasterize_points(
        rng.uniform(grid.lower, grid.upper, (3000, 3)))
    edt_rep = max(rep // 4, 10)
    timed("edt_points_s", lambda: squared_edt(occ), edt_rep)
    timed("scipy_edt_s", lambda: ndimage.distance_transform_edt(~occ), edt_rep)
    timed("buffer_cells_s", lambda: buffer(occ, grid.spacing, INFLATE), edt_rep)
    timed("buffer_points_s",
          lambda: buffer(occ, grid.spacing, INFLATE, occupancy_kind="points"), edt_rep)
    bmod = importlib.import_module("psf_gym.buffer")
    # The previous method: the envelope (Felzenszwalb-Huttenlocher) transform everywhere.
    timed("edt_envelope_s", lambda: bmod._edt(occ, False), edt_rep)
    windowed = buffer(occ, grid.spacing, INFLATE)
    faces = bmod._faces(True)

    def previous_buffer():
        free = np.empty(occ.shape, dtype=bool)
        bmod._threshold(bmod._edt(occ, True), faces, grid.spacing, INFLATE, free)
        return free

    timed("buffer_cells_exact_edt_s", previous_buffer, edt_rep)
    assert np.array_equal(previous_buffer(), windowed)
    # scipy baseline of the "points" buffer: its EDT, the border planes, the threshold.
    wall = [np.minimum(np.arange(n) + 0.5, n - 0.5 - np.arange(n)) for n in grid.shape]
    ext = np.minimum(np.minimum(wall[0][:, None, None], wall[1][None, :, None]),
                     wall[2][None, None, :])  # distance [cells] to the border planes

    def scipy_buffer():
        return np.minimum(ndimage.distance_transform_edt(~occ), ext) * grid.spacing >= INFLATE

    timed("scipy_buffer_points_s", scipy_buffer, edt_rep)
    assert np.array_equal(scipy_buffer(),
                          buffer(occ, grid.spacing, INFLATE, occupancy_kind="points"))
    assert np.array_equal(np.sqrt(squared_edt(occ)), ndimage.distance_transform_edt(~occ))

    free = buffer_shapes(grid, shapes, INFLATE)
    h = np.where(free, rng.uniform(0.0, 1.0, grid.shape), 0.0)
    psf = SafetyFunction(grid, h)
    psf.update(h * 0.99, 0.01)
    y_rand = rng.uniform(grid.lower, grid.upper, (1000, 3))
    # Robot-like: 1000 samples in a 10 cm x 10 cm x 50 cm region (one arm's links).
    y_clus = rng.uniform([0.1, -0.05, 0.3], [0.2, 0.05, 0.8], (1000, 3))
    eval_rep = rep * 10
    timed("evaluate_1000_s", lambda: psf.evaluate(y_rand), eval_rep)
    timed("evaluate_1000_clustered_s", lambda: psf.evaluate(y_clus), eval_rep)
    timed("query_1000_s", lambda: psf.query(y_rand), eval_rep)
    clock = [0.01]

    def advance() -> None:
        clock[0] += 0.01
        psf.update(h, clock[0])

    timed("update_s", advance, rep)

    def previous_evaluate(pts):
        # What evaluate() ran before: three fresh outputs and the reference kernel.
        n = pts.shape[0]
        val, grad, rate = np.empty(n), np.empty((n, 3)), np.empty(n)
        h_, p_, dt_inv, lower, inv = psf.kernel_arrays()
        _eval_range(h_, p_, dt_inv, False, lower, inv, pts, val, grad, rate, 0, n)
        return val, grad

    assert all(np.array_equal(a, b) for a, b in zip(previous_evaluate(y_rand),
                                                    psf.evaluate(y_rand), strict=True))
    timed("evaluate_1000_previous_s", lambda: previous_evaluate(y_rand), eval_rep)
    timed("evaluate_1000_clustered_previous_s", lambda: previous_evaluate(y_clus), eval_rep)
    stream = np.ones(2 * 1024 * 1024)

    def flush() -> None:
        stream.sum()  # evict h from every cache level, as a solve between steps does

    cold_rep = max(rep, 50)
    timed("evaluate_1000_cold_s", lambda: psf.evaluate(y_rand), cold_rep, flush)
    timed("evaluate_1000_cold_previous_s", lambda: previous_evaluate(y_rand), cold_rep, flush)
    threaded = SafetyFunction(grid, h)
    threaded.parallel_min_points = 1
    timed("evaluate_1000_threads_s", lambda: threaded.evaluate(y_rand), eval_rep)
    axes = [grid.lower[a] + (np.arange(n) + 0.5) * grid.spacing for a, n in enumerate(grid.shape)]
    rgi = RegularGridInterpolator(axes, h, bounds_error=False, fill_value=0.0)
    timed("scipy_trilinear_1000_s", lambda: rgi(y_rand), max(rep, 20))

    res["ratio_rasterize_vs_naive"] = res["naive_rasterize_s"] / res["rasterize_s"]
    res["ratio_scipy_edt_vs_ours"] = res["scipy_edt_s"] / res["edt_points_s"]
    res["ratio_envelope_edt_vs_ours"] = res["edt_envelope_s"] / res["edt_points_s"]
    res["ratio_buffer_exact_vs_windowed"] = res["buffer_cells_exact_edt_s"] / res["buffer_cells_s"]
    res["ratio_buffer_scipy_vs_ours"] = res["scipy_buffer_points_s"] / res["buffer_points_s"]
    res["ratio_trilinear_vs_evaluate"] = res["scipy_trilinear_1000_s"] / res["evaluate_1000_s"]
    res["ratio_evaluate_previous_vs_ours"] = (res["evaluate_1000_previous_s"]
                                              / res["evaluate_1000_s"])
    res["ratio_evaluate_clustered_previous_vs_ours"] = (
        res["evaluate_1000_clustered_previous_s"] / res["evaluate_1000_clustered_s"])
    res["ratio_evaluate_cold_previous_vs_ours"] = (res["evaluate_1000_cold_previous_s"]
                                                   / res["evaluate_1000_cold_s"])

    rows = [
        ("rasterize 10 primitives (inflate 0.15 m)", "rasterize_s", ""),
        ("  + border = buffer_shapes (analytic path)", "rasterize_buffer_s", "<= 2 ms"),
        ("  naive: every shape on every cell (numpy)", "naive_rasterize_s", ""),
        ("exact squared EDT, 100^3 (ours, numba)", "edt_points_s", "<= 20 ms"),
        ("  envelope transform everywhere (previous)", "edt_envelope_s", ""),
        ("  scipy.ndimage.distance_transform_edt", "scipy_edt_s", ""),
        ("buffer(occ, cells): windowed EDT + border", "buffer_cells_s", "<= 20 ms"),
        ("  same through the envelope EDT (previous)", "buffer_cells_exact_edt_s", ""),
        ("buffer(occ, points): windowed EDT + border", "buffer_points_s", ""),
        ("  scipy EDT + border + threshold", "scipy_buffer_points_s", ""),
        ("evaluate 1000 random points (1 thread)", "evaluate_1000_s", "<= 0.1 ms"),
        ("  previous path (reference kernel)", "evaluate_1000_previous_s", ""),
        ("evaluate 1000 clustered points", "evaluate_1000_clustered_s", ""),
        ("  previous path (reference kernel)", "evaluate_1000_clustered_previous_s", ""),
        ("evaluate 1000 random points, cold cache", "evaluate_1000_cold_s", ""),
        ("  previous path (reference kernel)", "evaluate_1000_cold_previous_s", ""),
        ("query 1000 points (+ dh/dt)", "query_1000_s", ""),
        ("evaluate 1000 random points, all threads", "evaluate_1000_threads_s", ""),
        ("  scipy RegularGridInterpolator (values only)", "scipy_trilinear_1000_s", ""),
        ("SafetyFunction.update (copy + check h)", "update_s", ""),
    ]
    print(f"{'benchmark':48s} {'median':>12s} {'p10':>12s}  target")
    for label, key, target in rows:
        print(f"{label:48s} {res[key] * 1e3:9.3f} ms {_P10[key] * 1e3:9.3f} ms  {target}")
    res["p10_s"] = dict(_P10)
    print(f"ratios (same run): rasterize naive/ours {res['ratio_rasterize_vs_naive']:.1f}x, "
          f"EDT scipy/ours {res['ratio_scipy_edt_vs_ours']:.2f}x, "
          f"EDT envelope/ours {res['ratio_envelope_edt_vs_ours']:.2f}x, "
          f"buffer exact-EDT/windowed {res['ratio_buffer_exact_vs_windowed']:.2f}x, "
          f"buffer scipy/ours {res['ratio_buffer_scipy_vs_ours']:.2f}x, "
          f"trilinear scipy/evaluate {res['ratio_trilinear_vs_evaluate']:.1f}x, "
          f"evaluate previous/ours {res['ratio_evaluate_previous_vs_ours']:.2f}x "
          f"(clustered {res['ratio_evaluate_clustered_previous_vs_ours']:.2f}x, "
          f"cold {res['ratio_evaluate_cold_previous_vs_ours']:.2f}x)")
    return res


if __name__ == "__main__":
    main()
