"""Red-black SOR on torch tensors (float64), on CUDA when available: the paper's GPU solver.

The iteration is the same as :mod:`psf_gym.poisson.sor` (same colour order, same ω, same
residual checks), so on the CPU it reproduces the numba backend to rounding. Each half sweep is
a handful of whole-grid tensor ops on a zero-padded tensor; the colour/free masks are built
once per solve.
"""

from __future__ import annotations

import math

import numpy as np

from psf_gym.errors import InvalidInputError, SolverError
from psf_gym.poisson._problem import Problem, bad_initial_error, worse_than_none
from psf_gym.poisson.sor import CHECK_EVERY, box_optimal_omega, check_omega, default_max_sweeps


def _device(torch, device):
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InvalidInputError(f"device must be a torch device such as 'cpu' or 'cuda', "
                                f"got {device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SolverError("device 'cuda' was requested but torch reports no CUDA device")
    return dev


def solve_torch(
    prob: Problem, omega: float | None = None, device=None
) -> tuple[np.ndarray, float, int, bool]:
    """Red-black SOR with torch ops; returns (h, relative residual, sweeps, converged)."""
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - torch is a dependency
        raise SolverError("method='torch' needs the torch package") from exc
    dev = _device(torch, device)
    omega = check_omega(omega, box_optimal_omega(prob.shape))
    max_iter = default_max_sweeps(prob.shape) if prob.max_iter is None else prob.max_iter
    if prob.initial is not None:
        bad = int(np.size(prob.initial) - np.count_nonzero(np.isfinite(prob.initial)))
        if bad:
            raise bad_initial_error(bad)
    h_out = np.zeros(prob.shape)
    if prob.fnorm == 0.0:
        return h_out, 0.0, 0, True
    nx, ny, nz = prob.shape
    free = torch.from_numpy(prob.free).to(dev)
    idx = [torch.arange(n, device=dev) for n in prob.shape]
    parity = (idx[0][:, None, None] + idx[1][None, :, None] + idx[2][None, None, :]) % 2
    # numba's colour c is padded-index parity c; padding shifts i+j+k by 3, flipping it
    colour = [free & (parity == 1 - c) for c in range(2)]
    s2 = prob.spacing**2
    if prob.forcing is None:
        rhs = torch.tensor(prob.fconst * s2, dtype=torch.float64, device=dev)
    else:
        rhs = torch.from_numpy(prob.forcing).to(dev) * s2
    x = torch.zeros((nx + 2, ny + 2, nz + 2), dtype=torch.float64, device=dev)
    inner = x[1:-1, 1:-1, 1:-1]
    if prob.initial is not None:
        inner.copy_(torch.from_numpy(prob.initial).to(dev))
        inner.mul_(free)

    def neighbour_sum():
        return (x[:-2, 1:-1, 1:-1] + x[2:, 1:-1, 1:-1] + x[1:-1, :-2, 1:-1]
                + x[1:-1, 2:, 1:-1] + x[1:-1, 1:-1, :-2] + x[1:-1, 1:-1, 2:])

    def rel_residual() -> float:
        r = (rhs - (neighbour_sum() - 6.0 * inner)) * free
        return float(torch.linalg.vector_norm(r)) / (s2 * prob.fnorm)

    sweeps = 0
    warm = prob.initial is not None
    while True:
        rel = rel_residual()
        if warm and worse_than_none(rel):
            inner.zero_()
            warm = False
            continue
        warm = False
        if rel <= prob.tol or sweeps >= max_iter or not math.isfinite(rel):
            break
        for _ in range(min(CHECK_EVERY, max_iter - sweeps)):
            for c in range(2):
                g = (neighbour_sum() - rhs) * (1.0 / 6.0)
                inner.copy_(torch.where(colour[c], inner + omega * (g - inner), inner))
            sweeps += 1
    if not math.isfinite(rel):
        raise SolverError(f"torch red-black SOR diverged (omega={omega})")
    h_out[...] = inner.cpu().numpy()
    return h_out, rel, sweeps, rel <= prob.tol
