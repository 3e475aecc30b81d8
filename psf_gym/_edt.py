"""Exact separable Euclidean distance transform kernels of :mod:`psf_gym.buffer` (numba).

* :func:`_edt`: Felzenszwalb & Huttenlocher's lower envelope of parabolas per grid line and
  axis, parallel over lines; ``cells=True`` measures to the occupied cells as solid cubes
  (each 1D pass also queries the envelope half a cell to either side), ``False`` to their
  centres.
* :func:`_edt_window`: the same squared distances up to a half-width of ``w`` cells by a
  min-plus convolution over the taps ``|Δ| <= w`` (contiguous float32 SIMD loops): exact
  wherever the distance is below ``w + 1/2`` cells and never below the exact value.

Both return squared distances in cells²; :mod:`psf_gym.buffer` owns the thresholds, the
border planes and the public API.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _line(f, out, v, z, cells):
    """1D min-convolution of ``f`` with ``x^2`` (points) or the cube gap kernel (cells).

    Builds the lower envelope of the parabolas ``f[q] + (x - q)^2`` over finite ``f``
    (vertices ``v``) and reads it at ``p`` or at ``p -/+ 1/2``. Each boundary between two
    envelope parabolas is kept as a fraction ``z[0, k] / z[1, k]`` (denominator > 0; ``-inf`` =
    -1/0, ``+inf`` = 1/0) and compared by cross-multiplication, so no division sits on the
    critical path. Inputs are integers or quarter-integers and every product stays below
    2^53, so every comparison and output is exact in float64.
    """
    n = f.shape[0]
    k = -1
    for q in range(n):
        fq = f[q]
        if fq == np.inf:
            continue
        aq = fq + q * q
        num = 0.0
        den = 0.0
        while k >= 0:
            p = v[k]
            num = aq - (f[p] + p * p)
            den = 2.0 * (q - p)
            # Pop while the new intersection num / den lies at or left of z[k]. z[0] = -inf
            # (den 0, num -1) never pops: num * 0 > -den.
            if num * z[1, k] > z[0, k] * den:
                break
            k -= 1
        k += 1
        v[k] = q
        if k == 0:
            z[0, 0] = -1.0
            z[1, 0] = 0.0
        else:
            z[0, k] = num
            z[1, k] = den
        z[0, k + 1] = 1.0  # +inf
        z[1, k + 1] = 0.0
    if k < 0:
        out[:] = np.inf
        return
    if not cells:
        j = 0
        for p in range(n):
            while z[0, j + 1] < p * z[1, j + 1]:
                j += 1
            e = p - v[j]
            out[p] = e * e + f[v[j]]
        return
    jl = 0
    jr = 0
    for p in range(n):
        xl, xr = p - 0.5, p + 0.5
        while z[0, jl + 1] < xl * z[1, jl + 1]:
            jl += 1
        while z[0, jr + 1] < xr * z[1, jr + 1]:
            jr += 1
        el, er = xl - v[jl], xr - v[jr]
        out[p] = min(f[p], min(el * el + f[v[jl]], er * er + f[v[jr]]))


@nb.njit(cache=True)
def _pass_x(occ, d, j, cells):
    # Nearest occupied index along x by two sweeps, vectorized along the contiguous z. The
    # state is float32 (exact: indices and FAR < 2^24) and updated arithmetically, never by a
    # conditional store: those compile to masked stores, which are microcoded on AMD.
    nx, _, nz = occ.shape
    far = np.float32(1 << 22)
    half = np.float32(1 << 21)
    last = np.full(nz, -far, dtype=np.float32)
    for i in range(nx):
        fi = np.float32(i)
        for k in range(nz):
            o = np.float32(occ[i, j, k])
            last[k] = last[k] + o * (fi - last[k])
            d[i, j, k] = fi - last[k]
    last[:] = far
    for i in range(nx - 1, -1, -1):
        fi = np.float32(i)
        for k in range(nz):
            o = np.float32(occ[i, j, k])
            last[k] = last[k] + o * (fi - last[k])
            g = min(np.float32(d[i, j, k]), last[k] - fi)
            e = g - np.float32(0.5) if cells else g
            v = e * e if g > 0 else np.float32(0.0)
            d[i, j, k] = np.inf if g >= half else v


@nb.njit(cache=True)
def _pass_yz(d, i, cells):
    # y: transpose the (ny, nz) slab (fits in L2) so every line is contiguous; z: in place.
    _, ny, nz = d.shape
    buf = np.empty((nz, ny))
    out = np.empty(max(ny, nz))
    v, z = np.empty(max(ny, nz), np.int64), np.empty((2, max(ny, nz) + 1))
    for j in range(ny):
        for k in range(nz):
            buf[k, j] = d[i, j, k]
    for k in range(nz):
        _line(buf[k], out[:ny], v, z, cells)
        buf[k, :] = out[:ny]
    for j in range(ny):
        for k in range(nz):
            d[i, j, k] = buf[k, j]
    for j in range(ny):
        _line(d[i, j], out[:nz], v, z, cells)
        d[i, j, :] = out[:nz]


@nb.njit(cache=True, parallel=True)
def _edt(occ, cells):
    """Squared distance in cells^2 from each centre to the nearest occupied centre/cube."""
    nx, ny, nz = occ.shape
    d = np.empty((nx, ny, nz))
    for j in nb.prange(ny):
        _pass_x(occ, d, j, cells)
    for i in nb.prange(nx):
        _pass_yz(d, i, cells)
    return d


@nb.njit(cache=True, inline="always")
def _taps(w, cells):
    # Kernel w(Δ)^2 for Δ = 0..W: the per-axis squared gap to a point (Δ) or a cube (Δ - 1/2).
    t = np.empty(w + 1)
    t[0] = 0.0
    for a in range(1, w + 1):
        g = a - 0.5 if cells else float(a)
        t[a] = g * g
    return t


@nb.njit(cache=True)
def _min2(out, prev, lo, hi, t):
    # Its own function (not inline="always") so that LLVM vectorizes it on its own: inlined
    # into the pass loop, the aliasing of the swapped buffers kept it scalar.
    for k in range(out.shape[0]):
        out[k] = min(prev[k], min(lo[k], hi[k]) + t)


@nb.njit(cache=True, parallel=True)
def _edt_window(occ, cells, w):
    """Squared distance [cells^2] that is exact wherever it is below ``(w + 1/2)^2``.

    Same passes as :func:`_edt` (exact x pass), but the y and z passes take the minimum over
    the taps ``|Δ| <= w`` only: a brute-force min-plus convolution, one contiguous SIMD loop per
    tap. Wherever the exact value is below ``(w + 1/2)^2`` its minimizer lies within the taps of
    both passes, so the value is exact there; elsewhere the result is >= the exact value (hence
    >= ``(w + 1/2)^2``). That is all a threshold at a radius below ``w`` cells needs. Values are
    float32: they are integers or quarter-integers below 2^22, exact in float32, and 8 SIMD
    lanes instead of 4.
    """
    nx, ny, nz = occ.shape
    d = np.empty((nx, ny, nz), dtype=np.float32)
    taps = _taps(w, cells).astype(np.float32)
    for j in nb.prange(ny):
        _pass_x(occ, d, j, cells)
    inf = np.float32(np.inf)
    rz = nz + 2 * w
    size = ny * rz
    for i in nb.prange(nx):
        # Each pass is w calls of one long contiguous min-plus loop over the whole slab: the
        # source is padded with w rows (y) or w columns (z) of inf so that every cell sees
        # all taps, and the running minimum ping-pongs between two buffers (an in-place min
        # compiles to a masked store, microcoded on AMD).
        py = np.full((ny + 2 * w) * nz, inf)
        py[w * nz:(w + ny) * nz] = d[i].ravel()
        cur = py[w * nz:(w + ny) * nz].copy()
        nxt = np.empty(ny * nz, dtype=np.float32)
        for a in range(1, w + 1):
            _min2(nxt, cur, py[(w - a) * nz:(w - a + ny) * nz],
                  py[(w + a) * nz:(w + a + ny) * nz], taps[a])
            cur, nxt = nxt, cur
        pz = np.full(size, inf)
        for j in range(ny):
            pz[j * rz + w:j * rz + w + nz] = cur[j * nz:(j + 1) * nz]
        cz = pz.copy()
        tmp = np.empty(size, dtype=np.float32)
        for a in range(1, w + 1):
            _min2(tmp[w:size - w], cz[w:size - w], pz[w - a:size - w - a],
                  pz[w + a:size - w + a], taps[a])
            cz, tmp = tmp, cz
        for j in range(ny):
            d[i, j, :] = cz[j * rz + w:j * rz + w + nz]
    return d
