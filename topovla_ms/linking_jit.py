"""The small-input linking/distance kernel as one Numba-compiled loop, for the per-simulation-step path.

Why: inside a CPU simulation step ``hv_signature`` sees one env's loops (~100-800 segment pairs). The
numpy kernel in :mod:`topovla_ms.topology` is ~60 whole-array operations, and at that size their per-call
cost (~2-4 us each) is the whole bill: ~0.15-0.3 ms, up to 6 % of a state-only step. One compiled loop
over the pairs does the same arithmetic in a few microseconds.

Same mathematics as ``topology._small_pairs`` (identical corner formula and closest-point scheme), checked
against it in ``tests/test_topology.py``. Compiled lazily on first use and cached on disk (``cache=True``),
so a new process pays ~0.1 s to load it, not a compile. :func:`available` is False where Numba is missing
or fails to compile; callers then use the numpy kernel.
"""

from __future__ import annotations

import math

import numpy as np

_KERNEL = None
_FAILED: BaseException | None = None


def _build():
    import numba

    @numba.njit(cache=True, fastmath=False, nogil=True)
    def kernel(a, b, lk_out, d2_out):  # pragma: no cover - compiled
        Ba, N = a.shape[0], a.shape[1]
        Bb, M = b.shape[0], b.shape[1]
        B = 0 if min(Ba, Bb) == 0 else max(Ba, Bb)  # an empty side: nothing to read
        tiny = np.finfo(np.float64).tiny
        nrm = np.empty((N, M))
        for k in range(B):
            ka = k if Ba > 1 else 0
            kb = k if Bb > 1 else 0
            lk = 0.0
            d2min = np.inf
            nan_seen = False
            for i in range(N):  # corner norms |b_j - a_i|, each shared by four pairs
                for j in range(M):
                    dx, dy, dz = b[kb, j, 0] - a[ka, i, 0], b[kb, j, 1] - a[ka, i, 1], b[kb, j, 2] - a[ka, i, 2]
                    nrm[i, j] = math.sqrt(dx * dx + dy * dy + dz * dz)
            for i in range(N):
                i1 = i + 1 if i + 1 < N else 0
                ax, ay, az = a[ka, i, 0], a[ka, i, 1], a[ka, i, 2]
                cx, cy, cz = a[ka, i1, 0], a[ka, i1, 1], a[ka, i1, 2]
                sax, say, saz = cx - ax, cy - ay, cz - az
                aa = sax * sax + say * say + saz * saz
                for j in range(M):
                    j1 = j + 1 if j + 1 < M else 0
                    bx, by, bz = b[kb, j, 0], b[kb, j, 1], b[kb, j, 2]
                    ex, ey, ez = b[kb, j1, 0], b[kb, j1, 1], b[kb, j1, 2]
                    sbx, sby, sbz = ex - bx, ey - by, ez - bz
                    # corners D = b - a: 00 = (i, j), 01 = (i, j + 1), 10 = (i + 1, j), 11 = (i + 1, j + 1)
                    d00x, d00y, d00z = bx - ax, by - ay, bz - az
                    d01x, d01y, d01z = ex - ax, ey - ay, ez - az
                    d10x, d10y, d10z = bx - cx, by - cy, bz - cz
                    d11x, d11y, d11z = ex - cx, ey - cy, ez - cz
                    n00, n01, n10, n11 = nrm[i, j], nrm[i, j1], nrm[i1, j], nrm[i1, j1]
                    h0 = d00x * d01x + d00y * d01y + d00z * d01z  # H[i, j]
                    h1 = d10x * d11x + d10y * d11y + d10z * d11z  # H[i + 1, j]
                    v0 = d00x * d10x + d00y * d10y + d00z * d10z  # V[i, j]
                    v1 = d01x * d11x + d01y * d11y + d01z * d11z  # V[i, j + 1]
                    crx = say * sbz - saz * sby
                    cry = saz * sbx - sax * sbz
                    crz = sax * sby - say * sbx
                    t = d00x * crx + d00y * cry + d00z * crz
                    u = n00 * n11 + d00x * d11x + d00y * d11y + d00z * d11z
                    x1 = n01 * u + h0 * n11 + v1 * n00
                    x2 = n10 * u + v0 * n11 + h1 * n00
                    lk += math.atan2((x1 + x2) * t, x1 * x2 - t * t)
                    # closest points of a_i + s sA and b_j + t sB, r = a_i - b_j = -D00
                    ee = sbx * sbx + sby * sby + sbz * sbz
                    bb = sax * sbx + say * sby + saz * sbz
                    c = -(sax * d00x + say * d00y + saz * d00z)
                    f = -(sbx * d00x + sby * d00y + sbz * d00z)
                    aaee = aa * ee
                    denom = aaee - bb * bb
                    s = 0.0
                    if denom > 1e-12 * aaee:
                        s = min(max((bb * f - c * ee) / denom, 0.0), 1.0)
                    tt = min(max((bb * s + f) / max(ee, tiny), 0.0), 1.0)
                    s = min(max((bb * tt - c) / max(aa, tiny), 0.0), 1.0)
                    px = -d00x + s * sax - tt * sbx
                    py = -d00y + s * say - tt * sby
                    pz = -d00z + s * saz - tt * sbz
                    dd = px * px + py * py + pz * pz
                    if dd != dd:
                        nan_seen = True
                    elif dd < d2min:
                        d2min = dd
            lk_out[k] = lk / (-2.0 * math.pi)
            d2_out[k] = np.nan if nan_seen else d2min  # NaN propagates, as in the array kernels

    return kernel


def available() -> bool:
    """Whether the compiled kernel can be used (compiling it on the first call)."""
    global _KERNEL, _FAILED
    if _KERNEL is None and _FAILED is None:
        try:
            kernel = _build()
            z = np.zeros((1, 3, 3))
            z[0, :, 0] = (0.0, 1.0, 0.0)
            z[0, :, 1] = (0.0, 0.0, 1.0)
            kernel(z, z + 5.0, np.empty(1), np.empty(1))  # compile (or load the cache) now
            _KERNEL = kernel
        except Exception as e:  # ImportError, or a Numba/LLVM failure on an odd platform
            _FAILED = e
            if not isinstance(e, ImportError):
                import warnings

                warnings.warn(
                    f"the Numba h^v kernel failed to build ({type(e).__name__}: {e}); using the numpy "
                    "kernel (same results, ~5x slower at one env's size)",
                    RuntimeWarning,
                    stacklevel=2,
                )
    return _KERNEL is not None


def small_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linking sum and min squared segment distance of closed ``a [Ba, N, 3]``, ``b [Bb, M, 3]`` (float64,
    ``Ba`` or ``Bb`` is 1 or both equal), as ``[B]`` arrays. Call :func:`available` first."""
    B = 0 if min(a.shape[0], b.shape[0]) == 0 else max(a.shape[0], b.shape[0])
    lk, d2 = np.empty(B), np.empty(B)
    _KERNEL(np.ascontiguousarray(a), np.ascontiguousarray(b), lk, d2)
    return lk, d2
