"""Time `linking_number` / `hv_signature` against per-environment references; print a markdown table.

    .venv/bin/python benchmarks/bench_linking.py                # full table (a few minutes, compiles once)
    .venv/bin/python benchmarks/bench_linking.py --quick        # B=1 and 64 only, fewer repetitions

Implementations (all float64, same random loops):
  eager      `linking_number(..., backend="eager")`: the feature-matmul planes + one atan2 per pair
  compiled   `linking_number(..., backend="compiled")`: the fused torch.compile loop (compile time reported
             separately; it is a once-per-process cost, cached on disk by inductor)
  hv auto    `hv_signature(...)` with the default backend: linking number + segment distances + flags,
             what a simulation step calls
  numpy      the same solid-angle formula, vectorised per environment in numpy, looped over environments
             (the shape of the public per-environment codes)
  quadrature `gauss_integral_quadrature(nodes=4)`, looped over environments (only up to B = 64)
  pyknotid / topoly if importable (pyknotid's Link.linking_number returns 2|Lk| -- unsigned, see docs).

Times are the median over repetitions of wall-clock and of this thread's CPU time; on a shared machine
the CPU time is the meaningful figure (wall time includes waiting for a core). torch runs on
`--threads` intra-op threads (default 1, see BENCHMARKS.md for why).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np
import torch

from topovla_ms.topology import gauss_integral_quadrature, hv_signature, linking_number


def numpy_per_env(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-environment numpy version of the same one-atan2 formula (direct corner vectors)."""
    out = np.empty(a.shape[0])
    for k in range(a.shape[0]):
        ae = np.concatenate([a[k], a[k][:1]])
        be = np.concatenate([b[k], b[k][:1]])
        D = be[None, :, :] - ae[:, None, :]  # [N + 1, M + 1, 3]
        v1, v2, v3, v4 = D[:-1, :-1], D[:-1, 1:], D[1:, 1:], D[1:, :-1]
        n1, n2, n3, n4 = (np.sqrt((v * v).sum(-1)) for v in (v1, v2, v3, v4))
        sA = (ae[1:] - ae[:-1])[:, None, :]
        sB = (be[1:] - be[:-1])[None, :, :]
        T = (v1 * np.cross(sA, sB)).sum(-1)
        u = n1 * n3 + (v1 * v3).sum(-1)
        x1 = n2 * u + (v1 * v2).sum(-1) * n3 + (v2 * v3).sum(-1) * n1
        x2 = n4 * u + (v1 * v4).sum(-1) * n3 + (v3 * v4).sum(-1) * n1
        out[k] = np.arctan2(T * (x1 + x2), x1 * x2 - T * T).sum() / (-2 * math.pi)
    return out


def _time(fn, reps: int) -> tuple[float, float]:
    wall, cpu = [], []
    for _ in range(reps):
        w, c = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(wall) * 1e3, statistics.median(cpu) * 1e3


def _loops(B: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """B random smooth closed curves (a few Fourier modes) against one shared ring, like a sim batch."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    k = torch.arange(1, 4, dtype=torch.float64)
    coef = torch.randn(B, 3, 3, 2, generator=g, dtype=torch.float64) / k[:, None]
    basis = torch.stack([torch.cos(k[:, None] * t), torch.sin(k[:, None] * t)], -1)  # [3, n, 2]
    a = torch.einsum("bckp,knp->bnc", coef, basis)
    ring = torch.stack([1.5 * torch.cos(t), 1.5 * torch.sin(t), 0.2 * torch.sin(2 * t)], -1)
    return a, ring


def _optional_references():
    refs = {}
    try:  # pragma: no cover - optional
        from pyknotid.spacecurves import Link

        refs["pyknotid (2|Lk|)"] = lambda a, b: [Link([x, y]).linking_number() for x, y in zip(a, b)]
    except Exception as e:
        print(f"pyknotid: not usable here ({type(e).__name__}: {e})", file=sys.stderr)
    try:  # pragma: no cover - optional
        import topoly

        refs["topoly gln"] = lambda a, b: [topoly.gln(x.tolist(), y.tolist()) for x, y in zip(a, b)]
    except Exception as e:
        print(f"topoly: not usable here ({type(e).__name__}: {e})", file=sys.stderr)
    return refs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="B in {1, 64} and fewer repetitions")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--no-compiled", action="store_true", help="skip the torch.compile backend")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    batches = [1, 64] if args.quick else [1, 64, 1024]
    sizes = [32, 128]
    refs = _optional_references()
    rows, notes = [], []
    compile_s = None
    for n in sizes:
        for B in batches:
            a, ring = _loops(B, n, seed=B * 1000 + n)
            pairs = B * n * n
            reps = max(3, min(200, int(2e6 // pairs))) if not args.quick else max(2, min(50, int(5e5 // pairs)))
            ref = linking_number(a, ring, backend="eager")
            res = {}
            res["eager"] = _time(lambda: linking_number(a, ring, backend="eager"), reps)
            if not args.no_compiled:
                if compile_s is None:
                    t0 = time.perf_counter()
                    linking_number(a, ring, backend="compiled")
                    compile_s = time.perf_counter() - t0
                linking_number(a, ring, backend="compiled")  # per-shape specialisation, if any
                res["compiled"] = _time(lambda: linking_number(a, ring, backend="compiled"), reps)
                err = (linking_number(a, ring, backend="compiled") - ref).abs().max().item()
                notes.append(f"B={B} N={n}: max |compiled - eager| = {err:.1e}")
            hv_signature(a, ring)
            res["hv auto"] = _time(lambda: hv_signature(a, ring), reps)
            an, bn = a.numpy(), ring.expand(B, -1, -1).numpy()
            res["numpy per env"] = _time(lambda: numpy_per_env(an, bn), max(1, reps // 4))
            err = np.abs(numpy_per_env(an, bn) - ref.numpy()).max()
            notes.append(f"B={B} N={n}: max |numpy - ours| = {err:.1e}")
            if B <= 64:
                res["quadrature (4 nodes)"] = _time(lambda: gauss_integral_quadrature(a, ring, nodes=4), 1)
                err = (gauss_integral_quadrature(a, ring, nodes=4) - ref).abs().max().item()
                notes.append(f"B={B} N={n}: max |quadrature - exact| = {err:.1e}")
            for name, fn in refs.items():
                if B <= 64:
                    res[name] = _time(lambda fn=fn: fn(an, bn), 1)
            for name, (wall, cpu) in res.items():
                rows.append((name, B, n, pairs, wall, cpu))
            print(f"done B={B} N=M={n}", file=sys.stderr, flush=True)

    load = os.getloadavg()
    print(
        f"torch {torch.__version__}, {args.threads} intra-op thread(s), {os.cpu_count()} CPUs, "
        f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"
    )
    if compile_s is not None:
        print(f"compiled backend: first call (trace + compile, or load from inductor's disk cache) {compile_s:.1f} s")
    print()
    print("| implementation | B | N = M | segment pairs | wall ms / call | CPU ms / call | M pairs / CPU s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, B, n, pairs, wall, cpu in sorted(rows, key=lambda r: (r[2], r[1])):
        rate = pairs / (cpu * 1e-3) / 1e6 if cpu > 0 else float("nan")
        print(f"| {name} | {B} | {n} | {pairs} | {wall:.3f} | {cpu:.3f} | {rate:.1f} |")
    print()
    for line in notes:
        print(f"- {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
