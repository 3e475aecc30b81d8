"""The numba warm-up: its parts run in their own processes, failures are reported."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from psf_gym import warmup


def test_parts_run_in_processes_and_report_their_times():
    times = warmup.warm_up(["poisson"])
    assert list(times) == ["poisson"] and times["poisson"] > 0.0


def test_unknown_part_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"valid: \['poisson', 'envs'\]"):
        warmup.warm_up(["gpu"])


def test_a_failing_part_raises_naming_it(monkeypatch, tmp_path):
    failing = tmp_path / "python"
    failing.write_text("#!/bin/sh\necho broken interpreter\nexit 1\n")
    failing.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(failing))  # the part's process exits 1
    with pytest.raises(RuntimeError, match=r"(?s)warm-up part 'poisson' failed \(exit 1\).*broken"):
        warmup.warm_up(["poisson"], parallel=False)


def test_stand_in_solve_keeps_the_solver_contract():
    free = np.zeros((4, 4, 4), dtype=bool)
    free[1:3, 1:3, 1:3] = True
    out = warmup._stand_in_solve(free, 0.1)
    assert out.converged and np.all(out.h[~free] == 0.0) and np.all(out.h[free] > 0.0)


def test_escape_warm_up_reaches_the_compiled_line_search(monkeypatch):
    # A few filtered steps rarely need an escape: without this part the search compiled at
    # the first approaching obstacle, mid-episode.
    from psf_gym.envs import ENV_IDS
    from psf_gym.filter import certify, constraints, qp

    calls = []
    scan = constraints.SampleCBF.scan

    def counting(self, *args):
        calls.append(1)
        return scan(self, *args)

    monkeypatch.setattr(constraints.SampleCBF, "scan", counting)
    warmup._warm_escape(ENV_IDS[1])
    assert calls and certify.scan_line.signatures and qp._lift.signatures
    assert certify._certify.signatures


def test_moving_sphere_warm_up_patches_the_hierarchy_on_float32_coarse_levels(monkeypatch):
    # What the moving scene's steps run: hierarchy patches (no rebuild) and float32 coarse
    # kernels, serial and parallel; the random masks of the other solves have no level 2.
    from psf_gym.poisson import _patch, _stencil, hierarchy

    rebuilt = []
    coarsen = hierarchy.Hierarchy._coarsen

    def counting(self):
        rebuilt.append(1)
        coarsen(self)

    monkeypatch.setattr(hierarchy.Hierarchy, "_coarsen", counting)
    hierarchy.invalidate_cache()
    warmup._warm_moving_sphere()
    # The cold solve's build and the closing 3-cell jump's (too many changed cells to
    # patch): every warm step in between patched.
    assert rebuilt == [1, 1]
    for fn in (_patch._coefficients_par, _patch._coefficients_ser, _stencil.prolong_add_par,
               _stencil.residual_restrict_par, _stencil.residual_restrict_ser):
        assert any("float32" in str(s) for s in fn.signatures), fn


def test_side_warm_up_runs_sor_array_forcing_and_read_only_warm_starts(record_calls):
    from psf_gym import poisson

    seen = record_calls(poisson, "solve")
    warmup.warm_poisson_side()
    methods = {r.method for r in seen}
    assert methods == {"sor", "multigrid"}
    assert all(np.isfinite(r.h).all() for r in seen)
    # 2 grids x (SOR from zero, SOR from a read-only start, array forcing, 2 x 4 alternating)
    assert len(seen) == 2 * (3 + 8)
