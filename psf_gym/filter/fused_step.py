"""The per-filter state of the fused step: its arena, the field lookup and the result.

:class:`FusedStep` packs every array :func:`~psf_gym.filter.fused._front` reads into one
:class:`~psf_gym.filter.arena.Arena` and rebinds the filter's own buffers to its views, so
the compiled call takes a dozen arguments instead of ~60 and the Python stages after it
(solve, certification, fallbacks) read the very same memory.
"""

from __future__ import annotations

import time

import numpy as np

from psf_gym.field import SafetyFunction
from psf_gym.filter.arena import Arena
from psf_gym.filter.base import FilterContext, _qp_from_stacked
from psf_gym.filter.fused import _BSPEED, _LIP, _LOCAL, _STALE, ENTRIES, _finish, _front
from psf_gym.filter.local_bounds import dhdt_lipschitz, global_bounds, uses_local_bounds
from psf_gym.filter.result import FilterResult, FilterStatus
from psf_gym.robot.model import RobotModel


def _no_kinematics() -> tuple:
    """Empty stand-ins of ``RobotModel.kernel_arguments`` for a robot the kernel cannot fuse."""
    i, b = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.bool_)
    return (i, np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)), b, i,
            np.zeros((0, 0), dtype=np.bool_), i, np.zeros((0, 3, 3)), np.zeros((0, 3)), i,
            np.zeros((0, 3)))


class FusedStep:
    """The arena and constants of :func:`_front` for one :class:`SafetyFilter` ``filt``.

    The arena becomes the storage of the filter's per-call buffers: the filter's (h, ∂h/∂t,
    reach, margin), the cbf's (d̄, c, secant, nominal), the builder's QP (A, f, bounds, x)
    and the limits the constraints read are rebound to its views, so the fused kernel and
    every Python stage after it share them (the reference path too).
    """

    def __init__(self, filt) -> None:
        p, robot = filt.params, filt.robot
        self.enabled = type(robot) is RobotModel  # its kinematics is what the kernel fuses
        kin_samples = filt._kin_samples
        N, n, M = len(kin_samples.link), p.n, filt._h.shape[0]
        kin = robot.kernel_arguments(kin_samples) if self.enabled else _no_kinematics()
        b = filt._block
        cons = {type(c).__name__: c for c in filt.constraints}
        vel, jl, box, cbf = cons["VelocityLimit"], cons["JointPositionLimit"], filt._box, filt.cbf
        builder = filt.builder
        qp, lay = builder.qp, builder.layout
        clf_row = builder.rows_of(filt.clf).start if filt.clf is not None else -1
        speed_row = next((off for c, off in zip(builder.constraints, builder.offsets,
                                                strict=True)
                          if type(c).__name__ == "SpeedScale"), -1)
        par = np.array([0.0, p.level, 0.0, p.dt or 0.0, p.robustness, cbf.const, 0.0, jl.alpha])
        ipar = np.array([b.start, b.stop, filt._mode, 0, lay.s, lay.delta, clf_row,
                         filt._rows.start, speed_row], dtype=np.int64)
        parent, rot0, pos0, axis, prismatic, idx_q, csup, fjoint, frot, fpos, plink, pts = kin
        box_vmax = box.v_max if box is not None else np.zeros(n)
        values = {
            "par": par, "rot0": rot0, "pos0": pos0, "axis": axis, "frot": frot, "fpos": fpos,
            "pts": pts, "alpha": cbf.alpha, "neg_vmax": vel._neg, "vmax": vel.v_max,
            "box_vmax": box_vmax, "q_min": jl.q_min, "q_max": jl.q_max, "jl_vmax": jl.v_max,
            "vabs": filt._v_max, "pos": np.zeros((N, 3)), "jac": np.zeros((N, 3, n)),
            "value": np.zeros(N), "gradient": np.zeros((N, 3)), "rate": np.zeros(N),
            "h": filt._h, "dhdt": filt._dhdt, "reach": filt._reach, "hess": np.zeros(M),
            "grad_r": np.zeros(M), "dbar": cbf.dbar, "c": cbf.c, "secant": cbf.secant,
            "nominal": cbf.nominal, "margin": filt._margin, "A": qp.A, "blower": qp.blower,
            "bupper": qp.bupper, "f": qp.f, "x": builder._x, "ipar": ipar, "parent": parent,
            "idx_q": idx_q, "fjoint": fjoint, "plink": plink, "order": filt._order_k,
            "prismatic": prismatic, "csup": csup, "support": cbf.support,
            "wide": np.zeros(M, dtype=np.bool_)}
        arena = Arena([np.ascontiguousarray(values[k], dtype=np.int64)
                       if values[k].dtype.kind in "iu" else np.ascontiguousarray(values[k])
                       for k in ENTRIES])
        v = dict(zip(ENTRIES, arena.views, strict=True))
        self._args = (*arena.buffers, arena.layout)
        # rebind the owners' arrays to the arena (see the class docstring)
        filt._h, filt._dhdt, filt._reach, filt._margin = v["h"], v["dhdt"], v["reach"], v["margin"]
        filt._v_max, filt._order_k = v["vabs"], v["order"]
        cbf.dbar, cbf.c, cbf.secant, cbf.nominal = v["dbar"], v["c"], v["secant"], v["nominal"]
        cbf.alpha, cbf.support = v["alpha"], v["support"]
        vel._neg, vel.v_max = v["neg_vmax"], v["vmax"]
        jl.q_min, jl.q_max, jl.v_max = v["q_min"], v["q_max"], v["jl_vmax"]
        if box is not None:
            box.v_max = v["box_vmax"]
        builder.qp = _qp_from_stacked(lay, qp.H, v["f"], v["A"], v["blower"], v["bupper"])
        builder._x = v["x"]
        filt.solver.template = builder.qp
        self._box = box
        self.pos, self.jac, self.value = v["pos"], v["jac"], v["value"]
        self.gradient, self.rate = v["gradient"], v["rate"]
        self._jb, self._gb = self.jac[b], self.gradient[b]  # the movable block, as views
        self.hess, self.grad_bound = v["hess"], v["grad_r"]
        self._par, self._ipar = v["par"], v["ipar"]
        self._zero_floor = np.zeros(n)
        # stands in for the block cache without local bounds (never read); read-only like a
        # field's coefficients, so both cases share one compiled specialization of _front
        self._no_cache = (np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 9)), np.zeros(3), 1.0)
        self._no_cache[0].setflags(write=False)
        self._psf_key: tuple = ()
        self._psf_state: tuple = ()

    def supports(self, psf, ee_target) -> bool:
        """Whether this call can take the fused path."""
        return self.enabled and ee_target is None and type(psf) is SafetyFunction

    def _field_state(self, filt, psf) -> tuple:
        """(local, L_t, field arrays, cache arrays, M_h, L_h) of ``psf``, recomputed only when
        the field changed: ``update``/``reset`` replace its coefficient arrays (read-only),
        and the block cache and the bounds live exactly as long as they do."""
        arrays = psf.kernel_arrays()
        key = (psf, arrays[0], arrays[1])  # (h, previous samples): they fix ∂h/∂t too
        old = self._psf_key
        if len(old) == 3 and old[0] is key[0] and old[1] is key[1] and old[2] is key[2]:
            return self._psf_state
        local = uses_local_bounds(filt.params, psf)
        if local:
            hess, grad, lip = 0.0, 0.0, dhdt_lipschitz(filt.params, psf)
            cache = psf.block_bounds().kernel_arrays()
        else:
            hess, grad, lip = global_bounds(filt.params, psf)
            cache = self._no_cache
        self._psf_key = key
        self._psf_state = (local, lip, arrays, cache, hess, grad)
        return self._psf_state

    def run(self, filt, q, v_nom, psf, stale: float) -> tuple[int, bool]:
        """Fill the builder's QP for this call; (outcome, approaching) as in :func:`_front`.

        With local bounds the per-row (M_h, L_h) come from the field's block cache inside
        the kernel; otherwise the filter's scalar bounds are broadcast into the rows first.
        """
        local, lip, field, cache, hess, grad = self._field_state(filt, psf)
        par = self._par
        par[_STALE] = stale
        par[_BSPEED] = psf.boundary_speed
        par[_LIP] = lip
        self._ipar[_LOCAL] = local
        if not local:
            self.hess.fill(hess)
            self.grad_bound.fill(grad)
        box = self._box
        floor = box.floor if box is not None else self._zero_floor
        fb, ib, bb, lay = self._args
        return _front(q, v_nom, fb, ib, bb, lay, floor, field, cache)

    def context(self, filt, q, v_nom) -> FilterContext:
        """The :class:`FilterContext` of the call :meth:`run` just prepared (views)."""
        return FilterContext(q, filt._h, self._gb, filt._dhdt, self._jb, self.hess,
                             self.grad_bound, self._par[_LIP], None, None, None, v_nom)

    def finish(self, filt, x, qp_time: float, clf_slack: float, t0: float,
               nominal_valid: bool, verify_tol: float, active_tol: float):
        """The SOLVED :class:`FilterResult` of the solver's x (nx,) if the exact margin
        certifies it, in one compiled call; else None (``filt._margin`` then holds the
        margins at x, as after ``SampleCBF.verify``)."""
        N, n = self.value.shape[0], filt.n
        v, h, active, full = np.empty(n), np.empty(N), np.empty(N, dtype=np.bool_), np.empty(N)
        fb, ib, bb, lay = self._args
        viol, h_min = _finish(x, fb, ib, bb, lay, verify_tol, active_tol, v, h, active, full)
        if not viol <= verify_tol:
            return None
        return FilterResult(v, FilterStatus.SOLVED, h_min, h, active, qp_time, full, 0.0,
                            float(clf_slack), nominal_valid, time.perf_counter() - t0)
