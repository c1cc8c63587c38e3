"""The virtual h-signature: Gauss linking numbers of closed polylines, batched in torch.

The paper's signature is ``h^v = Lk(L_t, O)``: the linking number of the robot--object loop ``L_t``
(physical paths closed by straight *virtual edges*) with a fixed obstacle loop ``O``. It runs inside every
simulation step for every environment, so it is computed exactly (no quadrature) and fully batched:

* ``linking_number(a, b)`` sums, over every segment pair, the signed solid angle that the pair's
  Minkowski-difference parallelogram subtends at the origin, divided by ``4 pi``. Each pair's solid angle is
  two Van Oosterom--Strackee triangles whose half-angles are combined with *one* ``atan2`` of a complex
  product (the parallelogram lies in an open half-space, so the total stays in ``(-2 pi, 2 pi)`` and no
  branch is lost). Two kernels: *eager* gets every per-pair scalar from two GEMMs of per-point features
  and finishes with a short chain of scalar passes; *compiled* is one ``torch.compile``d loop with no
  per-pair buffers. ``backend="auto"`` compiles only large CPU calls, and sends small ones (one env's
  loops inside a simulation step, <= 2048 segment pairs) to a third, single-pass kernel on exact corner
  differences (numpy on the CPU, where per-op dispatch is the whole cost). Not differentiable (piecewise
  constant by nature): computed under ``no_grad``. With Numba installed, the CPU small-input path is one
  compiled loop instead (``topovla_ms/linking_jit.py``, ~5x faster at one env's size).
* ``min_segment_distance(a, b)`` is the smallest segment-segment distance between two closed polylines;
  a linking number is only meaningful away from contact.
* ``hv_signature(loop, obstacle)`` combines both in one pass and returns an ``HvResult`` whose ``valid``
  flag says whether the integer can be trusted (at contact the class genuinely changes).
* ``VirtualLoop`` assembles ``L_t`` from named paths and endpoint pairings, which are *data* per task.

``gauss_integral_quadrature`` is an independent numerical-quadrature reference, for tests and benchmarks.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "HvResult",
    "VirtualLoop",
    "gauss_integral_quadrature",
    "hv_signature",
    "linking_number",
    "min_segment_distance",
]

_TWO_PI = 2.0 * math.pi
# Default segment pairs per chunk. On the CPU a chunk's scalar planes (8 bytes x pairs each) should stay
# in L2 cache; on CUDA bigger chunks only bound peak memory (~25 planes of 8 bytes per pair: ~0.8 GB).
_CPU_CHUNK_PAIRS = 1 << 15
_CUDA_CHUNK_PAIRS = 1 << 22
# The compiled kernel keeps no per-pair planes, so its chunks only bound the size of one kernel launch.
_FUSED_CHUNK_PAIRS = 1 << 22
# "auto" compiles only calls at least this large (e.g. 1024 envs x 32 x 32 segments): there a one-off
# compile (20-60 s on a busy machine) pays for itself, while one-env calls inside a simulation step or
# labelling an episode's frames (~1e5 pairs, a few ms eager) never wait for the compiler.
_AUTO_COMPILE_PAIRS = 1 << 20
# "auto" sends calls up to this many segment pairs (one env's loops inside a simulation step: 19 x 6 for
# Box Pickup, 25 x 4 for Rope Pulling, 39 x 32 for Cable Threading) to the single-pass small-input
# kernel, which skips chunking, the GEMM features and (on the CPU) torch's dispatcher; measured on this
# CPU it is ~2x faster at 100 pairs, ~1.2x at 1250 and slower than the GEMM kernels by 4096.
_SMALL_PAIRS = 1 << 11
_BACKENDS = ("auto", "eager", "compiled")


# --------------------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------------------


def _as_points(x: Tensor, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        try:
            x = torch.as_tensor(x)
        except Exception as e:
            raise TypeError(f"{name} must be a tensor of shape [..., N, 3], got {type(x).__name__}") from e
    if x.ndim < 2 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [..., N, 3], got {tuple(x.shape)}")
    if x.shape[-2] < 3:
        raise ValueError(f"{name} is a closed polyline and needs at least 3 points, got {x.shape[-2]}")
    if x.is_complex() or x.dtype == torch.bool:
        raise TypeError(f"{name} must be real-valued, got dtype {x.dtype}")
    return x


def _broadcast(x: torch.Size, y: torch.Size, what: str) -> torch.Size:
    """``torch.broadcast_shapes`` for two shapes without its Python-level overhead in the common cases."""
    if x == y or y.numel() == 1 and len(y) <= len(x):
        return x
    if x.numel() == 1 and len(x) <= len(y):
        return y
    try:
        return torch.broadcast_shapes(x, y)
    except RuntimeError as e:
        raise ValueError(f"{what} do not broadcast") from e


def _compute_dtype(a: Tensor, b: Tensor, accurate: bool) -> torch.dtype:
    if not accurate and a.dtype == torch.float32 and b.dtype == torch.float32:
        return torch.float32
    return torch.float64


def _prepare(
    a: Tensor, b: Tensor, accurate: bool, check_finite: bool, cast: bool = True
) -> tuple[Tensor, Tensor, torch.Size]:
    """Validate, broadcast leading dims, cast; return ``a [Ba, N, 3]``, ``b [Bb, M, 3]``, batch shape.

    ``Ba`` and ``Bb`` are each either the full batch or 1, so a shared obstacle is never copied per env.
    Not centred: the Gram-based kernels centre in ``_dispatch``; the small-input kernel works on exact
    coordinate differences and needs no shift.
    """
    a = _as_points(a, "a")
    b = _as_points(b, "b")
    if a.device != b.device:
        raise ValueError(f"a and b must be on the same device, got {a.device} and {b.device}")
    # one fused reduction (one host sync) on the good path; the message is only built on failure
    if check_finite and not bool(torch.isfinite(a).all() & torch.isfinite(b).all()):
        bad = [n for n, x in (("a", a), ("b", b)) if not bool(torch.isfinite(x).all())]
        raise ValueError(
            f"{' and '.join(bad)} contain NaN or inf; pass check_finite=False to get NaN for those "
            "entries instead (hv_signature marks them invalid)"
        )
    batch = _broadcast(a.shape[:-2], b.shape[:-2], f"leading dims of a {tuple(a.shape)} and b {tuple(b.shape)}")
    if cast:  # (cast=False: the numpy small-input path casts on its side, one call cheaper)
        dtype = _compute_dtype(a, b, accurate)
        a, b = a.to(dtype), b.to(dtype)
    if batch.numel() == 0:  # an empty batch: both sides empty, so no kernel reads a shared side's row
        a = a.expand(*batch, *a.shape[-2:])
        b = b.expand(*batch, *b.shape[-2:])
    # keep a side whose leading dims are all 1 (e.g. one obstacle for every env) unexpanded
    if a.shape[:-2].numel() != 1 and a.shape[:-2] != batch:
        a = a.expand(*batch, *a.shape[-2:])
    if b.shape[:-2].numel() != 1 and b.shape[:-2] != batch:
        b = b.expand(*batch, *b.shape[-2:])
    if a.ndim != 3:
        a = a.reshape(-1, *a.shape[-2:])
    if b.ndim != 3:
        b = b.reshape(-1, *b.shape[-2:])
    return a, b, batch


def _centred(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Shift both loops by the obstacle's centroid.

    The Gram-based kernels expand dot products from coordinates; centring keeps their cancellation error
    relative to the loops' size, not to the distance from the world origin.
    """
    centre = b.mean(dim=-2, keepdim=True)
    return a - centre, b - centre


def _chunks(B: int, n_seg: int, m_seg: int, chunk_pairs: int) -> Iterator[tuple[slice, slice]]:
    """Yield (batch slice, segment-row slice of ``a``) covering ``B x n_seg`` with <= chunk_pairs pairs each."""
    per_env = n_seg * m_seg
    if per_env <= chunk_pairs:
        step = max(1, chunk_pairs // per_env)
        for s in range(0, B, step):
            yield slice(s, min(B, s + step)), slice(0, n_seg)
    else:
        rows = max(1, chunk_pairs // m_seg)
        for s in range(B):
            for r in range(0, n_seg, rows):
                yield slice(s, s + 1), slice(r, min(n_seg, r + rows))


def _resolve_chunk(chunk_pairs: int | None, device: torch.device, fused: bool) -> int:
    if chunk_pairs is None:
        if fused:
            return _FUSED_CHUNK_PAIRS
        return _CUDA_CHUNK_PAIRS if device.type == "cuda" else _CPU_CHUNK_PAIRS
    if int(chunk_pairs) < 1:
        raise ValueError(f"chunk_pairs must be a positive integer, got {chunk_pairs}")
    return int(chunk_pairs)


# --------------------------------------------------------------------------------------------------
# kernels: a is [Ba, n + 1, 3] (points of n consecutive segments), b is [Bb, M + 1, 3] (closed)
# --------------------------------------------------------------------------------------------------


# Every scalar a segment pair needs is a bilinear form of per-point features. Point x_i of a closed
# polyline with segment s_i = x_{i+1} - x_i has the features
#     [x (3), s (3), |x|^2, x.s, 1, x cross s (3), |s|^2]
# (b uses s cross x), and for D_ij = b_j - a_i every quantity below is phi_a(i)^T W_q phi_b(j). So two
# GEMMs produce all of them for a whole chunk, and what is left per pair is a short chain of scalar ops
# on long contiguous arrays: few passes over memory and no per-env Python loop in eager mode.
_NF = 13
_X, _S, _SQ, _XS, _ONE, _XC, _SS = slice(0, 3), slice(3, 6), 6, 7, 8, slice(9, 12), 12
_LK_PLANES = ("rr", "H", "V", "G", "T")
_DIST_PLANES = ("rr", "bb", "c", "f", "aa", "ee")
_W_CACHE: dict[tuple[tuple[str, ...], torch.dtype, torch.device], Tensor] = {}


def _plane_weights(names: tuple[str, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[Q * 13, 13]``: the transposed W_q stacked, with plane_q[i, j] = phi_a(i) . W_q . phi_b(j).

    rr = |D_ij|^2, H = D_ij . D_i,j+1, V = D_ij . D_i+1,j, G = D_ij . D_i+1,j+1,
    T = D_ij . (sA_i x sB_j), bb = sA_i . sB_j, c = sA_i . (a_i - b_j), f = sB_j . (a_i - b_j),
    aa = |sA_i|^2, ee = |sB_j|^2.
    """
    key = (names, dtype, device)
    if key in _W_CACHE:
        return _W_CACHE[key]
    eye = torch.eye(3, dtype=torch.float64)
    mats = []
    for name in names:
        w = torch.zeros(_NF, _NF, dtype=torch.float64)
        if name in ("rr", "H", "V", "G"):  # |b - a|^2 = |a|^2 + |b|^2 - 2 a.b
            w[_SQ, _ONE] += 1.0
            w[_ONE, _SQ] += 1.0
            w[_X, _X] -= 2.0 * eye
        if name in ("H", "G"):  # + (b - a) . sB
            w[_ONE, _XS] += 1.0
            w[_X, _S] -= eye
        if name in ("V", "G"):  # - (b - a) . sA
            w[_S, _X] -= eye
            w[_XS, _ONE] += 1.0
        if name == "T":  # sA . (sB x b) - sB . (a x sA)
            w[_S, _XC] += eye
            w[_XC, _S] -= eye
        if name == "bb":
            w[_S, _S] += eye
        if name == "c":  # a . sA - sA . b
            w[_XS, _ONE] += 1.0
            w[_S, _X] -= eye
        if name == "f":  # a . sB - b . sB
            w[_X, _S] += eye
            w[_ONE, _XS] -= 1.0
        if name == "aa":
            w[_SS, _ONE] += 1.0
        if name == "ee":
            w[_ONE, _SS] += 1.0
        mats.append(w.T)
    out = torch.cat(mats, dim=0).to(dtype=dtype, device=device)
    _W_CACHE[key] = out
    return out


def _features(x: Tensor, flip_cross: bool) -> Tensor:
    """``[B, K, 3] -> [B, K + 1, 13]`` features of the closed polyline's points (row K repeats row 0)."""
    s = torch.roll(x, -1, dims=1) - x
    cr = torch.linalg.cross(s, x) if flip_cross else torch.linalg.cross(x, s)
    pairs = (torch.stack([x, x, s], dim=-2) * torch.stack([x, s, s], dim=-2)).sum(-1)  # |x|^2, x.s, |s|^2
    f = torch.cat([x, s, pairs[..., :2], torch.ones_like(x[..., :1]), cr, pairs[..., 2:]], dim=-1)
    return torch.cat([f, f[:, :1]], dim=1)


@dataclass(frozen=True)
class _Grid:
    """Flat layout of a chunk's planes: ``view`` is the grid shape, ``sj`` the flat step of ``j + 1``.

    Shared obstacle: ``[M + 1, Ba, n + 1]`` (j, env, i); per-env obstacles: ``[B, M + 1, n + 1]``. In
    both ``i + 1`` is the next flat element, so the four corners of every pair are four shifted 1-D
    views of the same buffer. Entries with ``i = n`` or ``j = M`` read past their row and are junk,
    dropped by ``valid`` before any reduction.
    """

    view: tuple[int, int, int]
    sj: int
    shared: bool

    def valid(self, flat: Tensor) -> Tensor:
        """``[L] -> [M, B, n]`` (shared) or ``[B, M, n]`` view of the real pairs."""
        g = flat.view(self.view)
        return g[:-1, :, :-1] if self.shared else g[:, :-1, :-1]

    @property
    def env_dims(self) -> tuple[int, int]:
        return (0, 2) if self.shared else (1, 2)


def _planes(fa: Tensor, fb: Tensor, wT: Tensor) -> tuple[Tensor, _Grid]:
    """``fa [Ba, n + 1, 13]``, ``fb [Bb, M + 1, 13]``, ``wT [Q * 13, 13]`` -> planes ``[Q, L]`` and layout."""
    Ba, R, F = fa.shape
    Bb, C, _ = fb.shape
    Q = wT.shape[0] // F
    leftT = wT @ fa.reshape(-1, F).T  # [Q * 13, Ba * R]: every plane's left factor
    if Bb == 1:  # shared obstacle: Q plain GEMMs over all envs at once
        out = torch.matmul(fb[0], leftT.view(Q, F, Ba * R))  # [Q, C, Ba * R]
        grid = _Grid((C, Ba, R), Ba * R, True)
    else:
        lt = leftT.view(Q, F, Ba, R).permute(0, 2, 1, 3)  # [Q, Ba, 13, R]
        out = torch.matmul(fb.unsqueeze(0), lt)  # [Q, B, C, R]
        grid = _Grid((Bb, C, R), R, False)
    return out.reshape(Q, -1), grid


def _lk_from_planes(rr: Tensor, H: Tensor, V: Tensor, G: Tensor, T: Tensor, grid: _Grid) -> Tensor:
    """Sum over the chunk's segment pairs of ``Omega_ij / (4 pi)``; planes are flat ``[L]``; returns ``[B]``.

    Corners of pair (i, j)'s parallelogram: ``v1 = D_ij``, ``v2 = D_i,j+1``, ``v3 = D_i+1,j+1``,
    ``v4 = D_i+1,j``. Triangles (v1, v2, v3) and (v1, v3, v4) share the triple product ``T``
    (Van Oosterom--Strackee: ``tan(Omega_k / 2) = T / x_k``), so the pair's half solid angle is
    ``arg((x1 + iT)(x2 + iT))``: one atan2, no asin, accurate in float32 as well.
    """
    L, sj = rr.shape[0], grid.sj
    n = L - sj - 1  # every real pair's base index is below this
    nrm = rr.clamp_min(0.0).sqrt_()
    n1, n2, n3, n4 = nrm[:n], nrm[sj : sj + n], nrm[sj + 1 : sj + 1 + n], nrm[1 : 1 + n]
    d12, d34, d14, d23 = H[:n], H[1 : 1 + n], V[:n], V[sj : sj + n]
    d13, T = G[:n], T[:n]
    u = (n1 * n3).add_(d13)
    x1 = (n2 * u).addcmul_(d12, n3).addcmul_(d23, n1)
    x2 = (n4 * u).addcmul_(d14, n3).addcmul_(d34, n1)
    im = (x1 + x2).mul_(T)
    re = x1.mul_(x2).addcmul_(T, T, value=-1.0)
    ang = torch.zeros(L, dtype=rr.dtype, device=rr.device)
    torch.atan2(im, re, out=ang[:n])
    # The parallelogram's orientation is opposite to the Gauss integrand's (r_a - r_b), hence the sign.
    return grid.valid(ang).sum(dim=grid.env_dims) / -_TWO_PI


def _dist2_from_planes(rr: Tensor, bb: Tensor, c: Tensor, f: Tensor, aa: Tensor, ee: Tensor, grid: _Grid) -> Tensor:
    """Minimum squared segment-segment distance over the chunk's pairs; flat planes; returns ``[B]``.

    Closest points of ``a_i + s sA_i`` and ``b_j + t sB_j`` (Ericson, *Real-Time Collision Detection*
    5.1.9) with the optimal ``s`` recomputed after clamping ``t``; this also covers parallel and
    zero-length segments (coincident path ends at a junction) without branches.
    """
    tiny = torch.finfo(rr.dtype).tiny
    aaee = aa * ee
    denom = aaee - bb * bb
    general = denom > 1e-12 * aaee
    s = ((bb * f).addcmul_(c, ee, value=-1.0) / torch.where(general, denom, 1.0)).clamp_(0.0, 1.0)
    s = torch.where(general, s, 0.0)
    t = (bb * s).add_(f).div_(ee.clamp_min(tiny)).clamp_(0.0, 1.0)
    s = (bb * t).sub_(c).div_(aa.clamp_min(tiny)).clamp_(0.0, 1.0)
    # |r + s sA - t sB|^2 with r = a_i - b_j
    d2 = (aa * s).addcmul_(bb, t, value=-2.0).add_(c, alpha=2.0).mul_(s)
    d2.add_((ee * t).add_(f, alpha=-2.0).mul_(t)).add_(rr)
    return grid.valid(d2).amin(dim=grid.env_dims).clamp_min_(0.0)


def _run(a: Tensor, b: Tensor, chunk_pairs: int, want_lk: bool, want_dist: bool) -> tuple[Tensor | None, Tensor | None]:
    """Chunked driver over (env, segment-row) blocks; ``a [Ba, N, 3]``, ``b [Bb, M, 3]`` prepared."""
    B = max(a.shape[0], b.shape[0])
    N, M = a.shape[1], b.shape[1]
    names = tuple(dict.fromkeys((_LK_PLANES if want_lk else ()) + (_DIST_PLANES if want_dist else ())))
    idx = {n: k for k, n in enumerate(names)}
    wT = _plane_weights(names, a.dtype, a.device)
    fa, fb = _features(a, False), _features(b, True)
    if B * N * M <= chunk_pairs:  # one block: skip the bookkeeping (this is the per-sim-step path)
        pl, grid = _planes(fa, fb, wT)
        d = _dist2_from_planes(*(pl[idx[k]] for k in _DIST_PLANES), grid) if want_dist else None
        lk = _lk_from_planes(*(pl[idx[k]] for k in _LK_PLANES), grid) if want_lk else None
        return lk, d
    lk = torch.zeros(B, dtype=a.dtype, device=a.device) if want_lk else None
    d2 = torch.full((B,), math.inf, dtype=a.dtype, device=a.device) if want_dist else None
    for bs, rs in _chunks(B, N, M, chunk_pairs):
        fac = fa[bs if fa.shape[0] > 1 else slice(None), rs.start : rs.stop + 1]
        pl, grid = _planes(fac, fb[bs] if fb.shape[0] > 1 else fb, wT)
        if want_dist:  # first: the linking number's sqrt overwrites its own copy only
            d = _dist2_from_planes(*(pl[idx[k]] for k in _DIST_PLANES), grid)
            d2[bs] = torch.minimum(d2[bs], d)
        if want_lk:
            lk[bs] += _lk_from_planes(*(pl[idx[k]] for k in _LK_PLANES), grid)
    return lk, d2


# --------------------------------------------------------------------------------------------------
# small-input kernel: one fused pass over [B, N + 1, M + 1, 3] corner vectors (the per-sim-step path)
# --------------------------------------------------------------------------------------------------


def _np_triple(v: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``v . (x cross y)`` over the last axis, written out: 2x faster than ``np.cross`` + a dot here."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    y0, y1, y2 = y[..., 0], y[..., 1], y[..., 2]
    return v[..., 0] * (x1 * y2 - x2 * y1) + v[..., 1] * (x2 * y0 - x0 * y2) + v[..., 2] * (x0 * y1 - x1 * y0)


class _TorchOps:
    """Array primitives of the small-input kernel on torch tensors (any device)."""

    cat = staticmethod(lambda x: torch.cat([x, x[:, :1]], dim=1))
    dot = staticmethod(torch.linalg.vecdot)
    triple = staticmethod(lambda v, x, y: torch.linalg.vecdot(v, torch.linalg.cross(x, y)))  # v . (x cross y)
    sqrt = staticmethod(torch.sqrt)
    atan2 = staticmethod(torch.atan2)
    where = staticmethod(torch.where)
    clip01 = staticmethod(lambda x: x.clamp(0.0, 1.0))
    at_least = staticmethod(lambda x, lo: x.clamp_min(lo))
    sum2 = staticmethod(lambda x: x.sum(dim=(-1, -2)))
    min2 = staticmethod(lambda x: x.amin(dim=(-1, -2)))
    tiny = staticmethod(lambda x: torch.finfo(x.dtype).tiny)


class _NumpyOps:
    """The same primitives in numpy: for one env's loops on the CPU, numpy's per-call cost is ~1/2 of
    torch's dispatcher, and per-call cost is all there is at ~100 segment pairs."""

    cat = staticmethod(lambda x: np.concatenate([x, x[:, :1]], axis=1))
    dot = staticmethod(lambda x, y: np.einsum("...k,...k->...", x, y))  # 2x (x * y).sum(-1) on [..., 3]
    triple = staticmethod(lambda v, x, y: _np_triple(v, x, y))
    sqrt = staticmethod(np.sqrt)
    atan2 = staticmethod(np.arctan2)
    where = staticmethod(np.where)
    clip01 = staticmethod(lambda x: np.clip(x, 0.0, 1.0))
    at_least = staticmethod(np.maximum)
    sum2 = staticmethod(lambda x: x.sum(axis=(-1, -2)))
    min2 = staticmethod(lambda x: x.min(axis=(-1, -2)))
    tiny = staticmethod(lambda x: float(np.finfo(x.dtype).tiny))


def _small_pairs(a, b, want_lk: bool, want_dist: bool, ops=_TorchOps):
    """Linking sum and min squared distance of ``a [Ba, N, 3]``, ``b [Bb, M, 3]`` in ~60 whole-array ops.

    Same mathematics as the eager planes and the compiled loop (identical corner formula and closest-point
    scheme), but for one env's ~100 segment pairs the cost is per-op dispatch, not arithmetic: so all
    corner vectors ``D_ij = b_j - a_i`` are formed once and every per-pair scalar is one dot product of
    slices of it. Exact differences instead of Gram expansions: no centring needed and, like the compiled
    path, accurate close to contact. Written once against ``ops`` (torch or numpy arrays alike).
    """
    A, Bc = ops.cat(a), ops.cat(b)  # [Ba, N + 1, 3], [Bb, M + 1, 3] closed
    D = Bc[:, None] - A[:, :, None]  # [B, N + 1, M + 1, 3]
    v1 = D[:, :-1, :-1]
    sA = (A[:, 1:] - A[:, :-1])[:, :, None]  # [Ba, N, 1, 3]
    sB = (Bc[:, 1:] - Bc[:, :-1])[:, None]  # [Bb, 1, M, 3]
    lk = d2 = None
    if want_lk:
        nrm = ops.sqrt(ops.dot(D, D))  # [B, N + 1, M + 1]
        H = ops.dot(D[:, :, :-1], D[:, :, 1:])  # D_ij . D_i,j+1: d12 = H[i], d34 = H[i + 1]
        V = ops.dot(D[:, :-1], D[:, 1:])  # D_ij . D_i+1,j: d14 = V[:, j], d23 = V[:, j + 1]
        T = ops.triple(v1, sA, sB)
        n1, n3 = nrm[:, :-1, :-1], nrm[:, 1:, 1:]
        u = n1 * n3 + ops.dot(v1, D[:, 1:, 1:])
        x1 = nrm[:, :-1, 1:] * u + H[:, :-1] * n3 + V[:, :, 1:] * n1
        x2 = nrm[:, 1:, :-1] * u + V[:, :, :-1] * n3 + H[:, 1:] * n1
        # the parallelogram's orientation is opposite to the Gauss integrand's (r_a - r_b), hence the sign
        lk = ops.sum2(ops.atan2((x1 + x2) * T, x1 * x2 - T * T)) / -_TWO_PI
    if want_dist:
        # closest points of a_i + s sA_i and b_j + t sB_j, as in _dist2_from_planes, with r = a_i - b_j
        tiny = ops.tiny(a)
        r = -v1
        aa, ee, bb = ops.dot(sA, sA), ops.dot(sB, sB), ops.dot(sA, sB)  # [Ba, N, 1], [Bb, 1, M], [B, N, M]
        c, f = ops.dot(sA, r), ops.dot(sB, r)
        aaee = aa * ee
        denom = aaee - bb * bb
        general = denom > 1e-12 * aaee
        s = ops.where(general, ops.clip01((bb * f - c * ee) / ops.where(general, denom, 1.0)), 0.0)
        t = ops.clip01((bb * s + f) / ops.at_least(ee, tiny))
        s = ops.clip01((bb * t - c) / ops.at_least(aa, tiny))
        p = r + s[..., None] * sA - t[..., None] * sB
        d2 = ops.min2(ops.dot(p, p))
    return lk, d2


_NUMPY_CASTABLE = (
    torch.float64,
    torch.float32,
    torch.float16,
    torch.int64,
    torch.int32,
    torch.int16,
    torch.int8,
    torch.uint8,
)


def _np64(x: Tensor) -> np.ndarray:
    """A CPU tensor as a float64 numpy array (cast by numpy where it can: cheaper than a torch cast)."""
    if x.dtype in _NUMPY_CASTABLE:
        return x.detach().numpy().astype(np.float64, copy=False)
    return x.detach().to(torch.float64).numpy()


def _jit_ready() -> bool:
    """Whether the Numba loop (``topovla_ms.linking_jit``) serves the CPU small-input path; set
    ``TOPOVLA_TOPOLOGY_JIT=0`` to use the numpy kernel instead (same results to ~1e-12)."""
    import os

    if os.environ.get("TOPOVLA_TOPOLOGY_JIT", "1") == "0":
        return False
    from . import linking_jit

    return linking_jit.available()


def _small_np(
    a: np.ndarray, b: np.ndarray, want_lk: bool, want_dist: bool
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The small-input kernel on numpy arrays: the compiled loop for float64 (both outputs, a few us),
    else the numpy whole-array kernel (~60 ops: ~0.1-0.3 ms at one env's size)."""
    if a.dtype == np.float64 and b.dtype == np.float64 and _jit_ready():
        from . import linking_jit

        return linking_jit.small_pairs(a, b)
    with np.errstate(all="ignore"):  # NaN/inf input propagates to NaN, as in torch, without warnings
        return _small_pairs(a, b, want_lk, want_dist, ops=_NumpyOps)


def _small_cpu(a: Tensor, b: Tensor, want_lk: bool, want_dist: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The small-input kernel for CPU tensors (numpy arrays out; callers wrap them)."""
    return _small_np(a.detach().numpy(), b.detach().numpy(), want_lk, want_dist)


def _use_small(a: Tensor, b: Tensor, chunk_pairs: int | None, backend: str | None, as_f64: bool = False) -> bool:
    """Whether ``auto`` sends this prepared call to the small-input kernel (validates ``backend``).

    Up to ``_SMALL_PAIRS`` everywhere; on the CPU with the Numba loop, every float64 call below the
    compile threshold too (``as_f64``: the caller casts to float64 itself): the loop keeps no per-pair
    buffers and beats the eager planes at every size there (BENCHMARKS.md, "Linking number").
    """
    backend = _default_backend() if backend is None else backend
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend != "auto" or chunk_pairs is not None:
        return False
    pairs = max(a.shape[0], b.shape[0]) * a.shape[1] * b.shape[1]
    if pairs <= _SMALL_PAIRS:
        return True
    f64 = as_f64 or (a.dtype == torch.float64 and b.dtype == torch.float64)
    return a.device.type == "cpu" and f64 and pairs < _AUTO_COMPILE_PAIRS and _jit_ready()


def _small(a: Tensor, b: Tensor, want_lk: bool, want_dist: bool) -> tuple[Tensor | None, Tensor | None]:
    if a.device.type == "cpu":
        lk, d2 = _small_cpu(a, b, want_lk, want_dist)
        return (None if lk is None else torch.from_numpy(lk)), (None if d2 is None else torch.from_numpy(d2))
    with torch.no_grad():
        return _small_pairs(a, b, want_lk, want_dist)


# --------------------------------------------------------------------------------------------------
# fused kernel (torch.compile): one loop over segment pairs, coordinates as structure-of-arrays
# --------------------------------------------------------------------------------------------------


def _fused_pairs(a: Tensor, b: Tensor, want_lk: bool, want_dist: bool) -> tuple[Tensor | None, Tensor | None]:
    """Same mathematics as the eager planes, written per component so inductor emits one vectorised loop.

    ``a [B, 3, n + 1]`` (points of n consecutive segments), ``b [Bb, 3, M + 1]`` (closed). Corner
    vectors are recomputed from the loaded coordinates instead of expanded from Gram products, so this
    path is also the more accurate one close to contact.
    """
    ax, ay, az = a[:, 0, :, None], a[:, 1, :, None], a[:, 2, :, None]
    bx, by, bz = b[:, 0, None, :], b[:, 1, None, :], b[:, 2, None, :]
    n, m = a.shape[-1] - 1, b.shape[-1] - 1
    Dx, Dy, Dz = bx - ax, by - ay, bz - az  # [B, n + 1, M + 1], fused away by inductor

    def corner(di: int, dj: int) -> tuple[Tensor, Tensor, Tensor]:
        return Dx[:, di : di + n, dj : dj + m], Dy[:, di : di + n, dj : dj + m], Dz[:, di : di + n, dj : dj + m]

    def dot(p: tuple[Tensor, ...], q: tuple[Tensor, ...]) -> Tensor:
        return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]

    v1 = corner(0, 0)
    sA = (ax[:, 1:] - ax[:, :-1], ay[:, 1:] - ay[:, :-1], az[:, 1:] - az[:, :-1])  # [B, n, 1]
    sB = (bx[..., 1:] - bx[..., :-1], by[..., 1:] - by[..., :-1], bz[..., 1:] - bz[..., :-1])  # [Bb, 1, M]
    lk = d2 = None
    if want_lk:
        v2, v3, v4 = corner(0, 1), corner(1, 1), corner(1, 0)
        n1, n2, n3, n4 = (dot(v, v).sqrt() for v in (v1, v2, v3, v4))
        cx = sA[1] * sB[2] - sA[2] * sB[1]
        cy = sA[2] * sB[0] - sA[0] * sB[2]
        cz = sA[0] * sB[1] - sA[1] * sB[0]
        T = v1[0] * cx + v1[1] * cy + v1[2] * cz
        u = n1 * n3 + dot(v1, v3)
        x1 = n2 * u + dot(v1, v2) * n3 + dot(v2, v3) * n1
        x2 = n4 * u + dot(v1, v4) * n3 + dot(v3, v4) * n1
        lk = torch.atan2(T * (x1 + x2), x1 * x2 - T * T).sum(dim=(-1, -2)) / -_TWO_PI
    if want_dist:
        r = (-v1[0], -v1[1], -v1[2])  # a_i - b_j
        aa, ee, bb = dot(sA, sA), dot(sB, sB), dot(sA, sB)
        c, f = dot(sA, r), dot(sB, r)
        tiny = torch.finfo(a.dtype).tiny
        aaee = aa * ee
        denom = aaee - bb * bb
        general = denom > 1e-12 * aaee
        s = torch.where(general, ((bb * f - c * ee) / torch.where(general, denom, 1.0)).clamp(0.0, 1.0), 0.0)
        t = ((bb * s + f) / ee.clamp_min(tiny)).clamp(0.0, 1.0)
        s = ((bb * t - c) / aa.clamp_min(tiny)).clamp(0.0, 1.0)
        px, py, pz = (r[k] + s * sA[k] - t * sB[k] for k in range(3))
        d2 = (px * px + py * py + pz * pz).amin(dim=(-1, -2))
    return lk, d2


def _fused_lk(a: Tensor, b: Tensor) -> tuple[Tensor | None, Tensor | None]:
    return _fused_pairs(a, b, True, False)


def _fused_dist(a: Tensor, b: Tensor) -> tuple[Tensor | None, Tensor | None]:
    return _fused_pairs(a, b, False, True)


def _fused_both(a: Tensor, b: Tensor) -> tuple[Tensor | None, Tensor | None]:
    return _fused_pairs(a, b, True, True)


_FUSED = {(True, False): _fused_lk, (False, True): _fused_dist, (True, True): _fused_both}
# (device type, want_lk, want_dist) -> compiled kernel, None where compiling failed; one graph per entry
# (plus one specialisation for batch size 1), so dynamo's recompile limit is never approached.
_COMPILED: dict[tuple[str, bool, bool], object] = {}
_COMPILED_OK: set[tuple[str, bool, bool]] = set()  # kernels that ran once: later errors are real


def _compiled_kernel(device_type: str, want_lk: bool, want_dist: bool):
    """The compiled fused kernel, or None if compiling is unavailable on this device type (warned once)."""
    key = (device_type, want_lk, want_dist)
    if key not in _COMPILED:
        if any(k[0] == device_type and v is None for k, v in _COMPILED.items()):
            _COMPILED[key] = None
        else:
            try:
                _COMPILED[key] = torch.compile(_FUSED[(want_lk, want_dist)], dynamic=True)
            except Exception as e:
                _disable_compiled(device_type, e)
    return _COMPILED.get(key)


def _disable_compiled(device_type: str, err: BaseException) -> None:
    import warnings

    for k in [*_COMPILED, *((device_type, l, d) for l, d in _FUSED)]:
        if k[0] == device_type:
            _COMPILED[k] = None
    warnings.warn(
        f"topovla_ms.topology: torch.compile is unavailable on {device_type} ({type(err).__name__}: {err}); "
        "using the eager kernels",
        RuntimeWarning,
        stacklevel=4,
    )


def _soa_closed(x: Tensor) -> Tensor:
    """``[B, K, 3] -> [B, 3, K + 1]`` contiguous, first point repeated."""
    return torch.cat([x, x[:, :1]], dim=1).transpose(1, 2).contiguous()


def _run_fused(
    fn, a: Tensor, b: Tensor, chunk_pairs: int, want_lk: bool, want_dist: bool
) -> tuple[Tensor | None, Tensor | None]:
    B = max(a.shape[0], b.shape[0])
    N, M = a.shape[1], b.shape[1]
    A, Bt = _soa_closed(a), _soa_closed(b)
    lk = torch.zeros(B, dtype=a.dtype, device=a.device) if want_lk else None
    d2 = torch.full((B,), math.inf, dtype=a.dtype, device=a.device) if want_dist else None
    for bs, rs in _chunks(B, N, M, chunk_pairs):
        ac = A[bs if A.shape[0] > 1 else slice(None), :, rs.start : rs.stop + 1]
        if ac.shape[0] == 1 and bs.stop - bs.start > 1:  # shared loop, per-env obstacles
            ac = ac.expand(bs.stop - bs.start, -1, -1)
        l, d = fn(ac, Bt[bs] if Bt.shape[0] > 1 else Bt)
        if want_lk:
            lk[bs] += l
        if want_dist:
            d2[bs] = torch.minimum(d2[bs], d)
    return lk, d2


def _default_backend() -> str:
    import os

    name = os.environ.get("TOPOVLA_TOPOLOGY_BACKEND", "auto")
    if name not in _BACKENDS:
        raise ValueError(f"TOPOVLA_TOPOLOGY_BACKEND must be one of {_BACKENDS}, got {name!r}")
    return name


@torch.no_grad()
def _dispatch(
    a: Tensor, b: Tensor, chunk_pairs: int | None, backend: str | None, want_lk: bool, want_dist: bool
) -> tuple[Tensor | None, Tensor | None]:
    """Pick the kernel: ``eager`` planes, or the ``compiled`` fused loop (``auto``: large CPU calls)."""
    backend = _default_backend() if backend is None else backend
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    pairs = max(a.shape[0], b.shape[0]) * a.shape[1] * b.shape[1]
    a, b = _centred(a, b)
    use = backend == "compiled" or (backend == "auto" and a.device.type == "cpu" and pairs >= _AUTO_COMPILE_PAIRS)
    if use:
        dev = a.device.type
        fn = _compiled_kernel(dev, want_lk, want_dist)
        if fn is not None:
            try:
                out = _run_fused(fn, a, b, _resolve_chunk(chunk_pairs, a.device, True), want_lk, want_dist)
            except Exception as e:
                if (dev, want_lk, want_dist) in _COMPILED_OK:
                    raise
                _disable_compiled(dev, e)
            else:
                _COMPILED_OK.add((dev, want_lk, want_dist))
                return out
    return _run(a, b, _resolve_chunk(chunk_pairs, a.device, False), want_lk, want_dist)


# --------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------


def linking_number(
    a: Tensor,
    b: Tensor,
    *,
    chunk_pairs: int | None = None,
    accurate: bool = True,
    check_finite: bool = True,
    backend: str | None = None,
) -> Tensor:
    """Exact Gauss linking number of closed polylines ``a [..., N, 3]`` and ``b [..., M, 3]``.

    The closing segments ``a[-1] -> a[0]`` and ``b[-1] -> b[0]`` are implied (do not repeat the first
    point; a repeated point only adds a harmless zero-length segment). Leading dims broadcast. The result
    is the real-valued sum, shape ``broadcast(a.shape[:-2], b.shape[:-2])``; it is within rounding error of
    an integer unless the loops (nearly) touch, which is why it is not rounded here.

    Args:
        chunk_pairs: segment pairs processed per block (bounds memory and, on the CPU, keeps the work in
            cache); default depends on the device.
        accurate: compute in float64 (default). ``False`` keeps float32 inputs in float32 -- faster,
            about 1e-5 absolute error on well-separated loops, unreliable close to contact.
        check_finite: raise ``ValueError`` on NaN/inf input (default). ``False`` returns NaN for those
            entries instead, so one blown-up environment does not stop a batch.
        backend: ``"eager"`` (plain torch ops), ``"compiled"`` (one fused ``torch.compile`` loop, ~3x
            faster, compiles once per process on first use) or ``"auto"``: compiled for CPU calls with
            at least 2**20 segment pairs, a single-pass small-input kernel (numpy on the CPU) without
            ``chunk_pairs`` up to 2048 pairs, eager otherwise. Default: env ``TOPOVLA_TOPOLOGY_BACKEND``
            or ``"auto"``. If compiling fails the eager kernels are used, with one warning.
    """
    a, b, batch = _prepare(a, b, accurate, check_finite)
    if _use_small(a, b, chunk_pairs, backend):
        lk, _ = _small(a, b, want_lk=True, want_dist=False)
    else:
        lk, _ = _dispatch(a, b, chunk_pairs, backend, want_lk=True, want_dist=False)
    return lk.reshape(batch)


def min_segment_distance(
    a: Tensor,
    b: Tensor,
    *,
    chunk_pairs: int | None = None,
    check_finite: bool = True,
    backend: str | None = None,
) -> Tensor:
    """Smallest distance between any segment of closed polyline ``a [..., N, 3]`` and any of ``b [..., M, 3]``.

    Float64, broadcasting like ``linking_number``; returns shape ``broadcast(a.shape[:-2], b.shape[:-2])``.
    """
    a, b, batch = _prepare(a, b, True, check_finite)
    if _use_small(a, b, chunk_pairs, backend):
        _, d2 = _small(a, b, want_lk=False, want_dist=True)
    else:
        _, d2 = _dispatch(a, b, chunk_pairs, backend, want_lk=False, want_dist=True)
    return d2.sqrt().reshape(batch)


@dataclass
class HvResult:
    """Per-environment virtual h-signature.

    ``hv`` is ``round(value)``; treat it as *unknown* where ``valid`` is False: the loops are within ``tol``
    of each other (the class changes at contact), the value is not within 0.25 of an integer, or the input
    was not finite (then ``hv`` is 0 and ``value``/``min_distance`` are NaN).
    """

    hv: Tensor  # long [...]
    value: Tensor  # float [...], the raw linking number
    valid: Tensor  # bool [...]
    min_distance: Tensor  # float [...], smallest segment-segment distance between the loops


def hv_signature(
    loop: Tensor,
    obstacle: Tensor,
    *,
    tol: float = 1e-3,
    chunk_pairs: int | None = None,
    backend: str | None = None,
) -> HvResult:
    """``h^v = Lk(L_t, O)`` with a validity flag; ``loop [..., N, 3]``, ``obstacle [..., M, 3]`` (broadcast).

    Never raises on NaN input: such environments come back invalid. ``tol`` is in the loops' length unit.
    """
    if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be a finite non-negative number, got {tol!r}")
    a, b, batch = _prepare(loop, obstacle, True, check_finite=False, cast=False)
    if _use_small(a, b, chunk_pairs, backend, as_f64=True) and a.device.type == "cpu":
        # the per-sim-step path on the CPU: kernel and bookkeeping in numpy, four tensors out
        lk, d2 = _small_np(_np64(a), _np64(b), True, True)
        with np.errstate(all="ignore"):  # NaN propagates without warnings
            dist = np.sqrt(d2)
            finite = np.isfinite(lk) & np.isfinite(dist)
            hv = np.where(finite, lk, 0.0).round()  # half to even, like torch.round
            valid = finite & (dist > tol) & (np.abs(lk - hv) < 0.25)
        out = (hv.astype(np.int64), lk, valid, dist)
        flat = tuple(batch) == lk.shape
        hv_t, lk_t, valid_t, dist_t = (
            torch.from_numpy(x) if flat else torch.from_numpy(np.ascontiguousarray(x)).reshape(batch) for x in out
        )
        return HvResult(hv=hv_t, value=lk_t, valid=valid_t, min_distance=dist_t)
    a, b = a.to(torch.float64), b.to(torch.float64)
    if _use_small(a, b, chunk_pairs, backend):
        lk, d2 = _small(a, b, want_lk=True, want_dist=True)
    else:
        lk, d2 = _dispatch(a, b, chunk_pairs, backend, want_lk=True, want_dist=True)
    dist = d2.sqrt()
    finite = torch.isfinite(lk) & torch.isfinite(dist)
    hv = torch.where(finite, lk, 0.0).round()
    valid = finite & (dist > tol) & ((lk - hv).abs() < 0.25)
    return HvResult(
        hv=hv.long().reshape(batch),
        value=lk.reshape(batch),
        valid=valid.reshape(batch),
        min_distance=dist.reshape(batch),
    )


# --------------------------------------------------------------------------------------------------
# virtual loops
# --------------------------------------------------------------------------------------------------

_ENDS = ("start", "end")


def _parse_end(spec: str | tuple[str, str]) -> tuple[str, str]:
    if isinstance(spec, str):
        name, sep, end = spec.rpartition(":")
        if not sep:
            raise ValueError(f"path endpoint {spec!r} must look like 'name:start' or 'name:end'")
    else:
        name, end = spec
    if end not in _ENDS or not name:
        raise ValueError(f"path endpoint {spec!r} must look like 'name:start' or 'name:end'")
    return name, end


@dataclass(frozen=True)
class VirtualLoop:
    """A closed loop ``L_t`` made of named physical paths joined end-to-end by straight virtual edges.

    ``paths`` names the physical polylines (robot link chains, object centrelines), each given at assembly
    time as ``[..., K_i, 3]`` ordered from its ``start`` to its ``end``. ``pairings`` says which endpoints
    a virtual edge joins, e.g. ``("left_arm:end", "box:start")`` for a gripper holding a handle. Every
    endpoint must appear in exactly one pairing and the pairings must chain all paths into *one* cycle;
    the traversal (order and direction of each path) is derived from that, so a task only writes data::

        VirtualLoop(
            paths=("left_arm", "box", "right_arm"),
            pairings=(("left_arm:end", "box:start"), ("box:end", "right_arm:end"),
                      ("right_arm:start", "left_arm:start")),
        )

    traverses left_arm forward, box forward, right_arm reversed. A single path closed on itself is
    ``pairings=(("rope:end", "rope:start"),)``.
    """

    paths: tuple[str, ...]
    pairings: tuple[tuple[str, str], ...]
    traversal: tuple[tuple[str, bool], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        paths = tuple(self.paths)
        if not paths:
            raise ValueError("VirtualLoop needs at least one path")
        if len(set(paths)) != len(paths):
            raise ValueError(f"path names must be unique, got {paths}")
        pairs = tuple((_parse_end(p), _parse_end(q)) for p, q in self.pairings)
        partner: dict[tuple[str, str], tuple[str, str]] = {}
        for p, q in pairs:
            for e in (p, q):
                if e[0] not in paths:
                    raise ValueError(f"pairing {p}-{q} names unknown path {e[0]!r}; paths are {paths}")
                if e in partner:
                    raise ValueError(f"endpoint {e[0]}:{e[1]} appears in more than one pairing")
            if p == q:
                raise ValueError(f"pairing joins endpoint {p[0]}:{p[1]} to itself")
            partner[p], partner[q] = q, p
        missing = [f"{n}:{e}" for n in paths for e in _ENDS if (n, e) not in partner]
        if missing:
            raise ValueError(f"endpoints without a pairing: {missing}; each needs exactly one virtual edge")
        # Walk the cycle: enter a path at one end, leave at the other, follow the pairing.
        traversal: list[tuple[str, bool]] = []
        name, end_in = paths[0], "start"
        while True:
            traversal.append((name, end_in == "end"))
            out = (name, "start" if end_in == "end" else "end")
            name, end_in = partner[out]
            if name == paths[0]:
                if end_in != "start":  # pragma: no cover - impossible with one partner per endpoint
                    raise ValueError("inconsistent pairings")
                break
        if len(traversal) != len(paths):
            seen = {n for n, _ in traversal}
            raise ValueError(
                f"pairings form more than one loop: {sorted(seen)} close without {sorted(set(paths) - seen)}"
            )
        object.__setattr__(self, "paths", paths)
        object.__setattr__(self, "pairings", tuple((f"{p[0]}:{p[1]}", f"{q[0]}:{q[1]}") for p, q in pairs))
        object.__setattr__(self, "traversal", tuple(traversal))

    @classmethod
    def chain(cls, order: Sequence[str | tuple[str, bool]]) -> VirtualLoop:
        """Build from an explicit traversal: names, optionally ``(name, reversed)``; last joins first."""
        steps = [(o, False) if isinstance(o, str) else (o[0], bool(o[1])) for o in order]
        exits = [(n, "start" if r else "end") for n, r in steps]
        entries = [(n, "end" if r else "start") for n, r in steps]
        pairings = tuple(
            (f"{exits[k][0]}:{exits[k][1]}", f"{entries[(k + 1) % len(steps)][0]}:{entries[(k + 1) % len(steps)][1]}")
            for k in range(len(steps))
        )
        return cls(paths=tuple(n for n, _ in steps), pairings=pairings)

    def assemble(self, paths: Mapping[str, Tensor]) -> Tensor:
        """Concatenate the paths along the traversal into ``[..., sum K_i, 3]`` (leading dims broadcast).

        Consecutive points are joined by straight segments, so the virtual edges are simply the segments
        between one path's last traversed point and the next path's first. Extra entries are ignored.
        """
        missing = [n for n in self.paths if n not in paths]
        if missing:
            raise KeyError(f"VirtualLoop needs paths {missing}; got {sorted(paths)}")
        parts = []
        for name, rev in self.traversal:
            x = paths[name]
            if not isinstance(x, Tensor) or x.ndim < 2 or x.shape[-1] != 3 or x.shape[-2] < 1:
                shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                raise ValueError(f"path {name!r} must be a tensor [..., K, 3] with K >= 1, got {shape}")
            parts.append(x.flip(-2) if rev else x)
        lead, dtype, dev = parts[0].shape[:-2], parts[0].dtype, parts[0].device
        if all(p.shape[:-2] == lead and p.dtype == dtype and p.device == dev for p in parts):
            # the per-step case (every path [B, K_i, 3] of one dtype): one cat, no broadcast bookkeeping
            loop = torch.cat(parts, dim=-2)
            if loop.shape[-2] < 3:
                raise ValueError(f"assembled loop has {loop.shape[-2]} points; a closed loop needs at least 3")
            return loop
        devices = {p.device for p in parts}
        if len(devices) > 1:
            raise ValueError(f"paths are on different devices: {sorted(map(str, devices))}")
        try:
            batch = torch.broadcast_shapes(*(p.shape[:-2] for p in parts))
        except RuntimeError as e:
            shapes = {n: tuple(paths[n].shape) for n in self.paths}
            raise ValueError(f"path leading dims do not broadcast: {shapes}") from e
        dtype = parts[0].dtype
        for p in parts[1:]:
            dtype = torch.promote_types(dtype, p.dtype)
        parts = [p.to(dtype).expand(*batch, *p.shape[-2:]) for p in parts]
        loop = torch.cat(parts, dim=-2)
        if loop.shape[-2] < 3:
            raise ValueError(f"assembled loop has {loop.shape[-2]} points; a closed loop needs at least 3")
        return loop


# --------------------------------------------------------------------------------------------------
# reference
# --------------------------------------------------------------------------------------------------


@torch.no_grad()
def gauss_integral_quadrature(a: Tensor, b: Tensor, *, nodes: int = 8) -> Tensor:
    """Gauss double integral by Gauss--Legendre quadrature on every segment pair (tests/benchmarks only).

    ``(1 / 4 pi) sum_ij int int (r_a - r_b) . (dr_a x dr_b) / |r_a - r_b|^3`` with ``nodes`` points per
    segment. Converges like the quadrature rule, i.e. slowly when the loops come close; independent of the
    exact solid-angle formula, so agreement cross-checks signs and conventions.
    """
    a, b, batch = _prepare(a, b, True, True)
    a, b = _centred(a, b)
    x, w = (torch.as_tensor(v, dtype=torch.float64) for v in _legendre(nodes))
    x, w = (x + 1) / 2, w / 2  # map to [0, 1]
    ae, be = torch.cat([a, a[:, :1]], dim=1), torch.cat([b, b[:, :1]], dim=1)
    sA, sB = ae[:, 1:] - ae[:, :-1], be[:, 1:] - be[:, :-1]
    pa = (ae[:, :-1, None, :] + x[:, None] * sA[:, :, None, :]).flatten(1, 2)  # [Ba, N*q, 3]
    pb = (be[:, :-1, None, :] + x[:, None] * sB[:, :, None, :]).flatten(1, 2)
    ta = (sA[:, :, None, :] * w[:, None]).flatten(1, 2)  # weighted tangents
    tb = (sB[:, :, None, :] * w[:, None]).flatten(1, 2)
    out = []
    for k in range(max(pa.shape[0], pb.shape[0])):
        ka, kb = min(k, pa.shape[0] - 1), min(k, pb.shape[0] - 1)
        r = pa[ka][:, None, :] - pb[kb][None, :, :]
        cr = torch.linalg.cross(ta[ka][:, None, :].expand_as(r), tb[kb][None, :, :].expand_as(r))
        out.append(((r * cr).sum(-1) / r.norm(dim=-1).pow(3)).sum() / (4 * math.pi))
    return torch.stack(out).reshape(batch)


def _legendre(n: int) -> tuple[list[float], list[float]]:
    if n < 1:
        raise ValueError(f"nodes must be >= 1, got {n}")
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(n)
    return x.tolist(), w.tolist()
