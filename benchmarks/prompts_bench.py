"""Throughput of prompt drawing and parsing, the per-sample cost the data loader and deployment pay.

Run: .venv/bin/python benchmarks/prompts_bench.py [--batch 64] [--size 224] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from topovla_ms.peek import PeekPrompt, draw_peek_batch, pack_peek
from topovla_ms.prompts import (
    Camera,
    PromptKind,
    draw_prompts,
    episode_waypoints,
    format_waypoints,
    pad_waypoints,
    parse_waypoints,
)


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    g = torch.Generator().manual_seed(0)
    b, s = a.batch, a.size
    imgs = torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g)
    seqs = [torch.rand(8, 2, generator=g) for _ in range(b)]
    w, n = pad_waypoints(seqs, 8)
    kinds = torch.tensor([1 + i % 2 for i in range(b)])
    t = best_of(lambda: draw_prompts(imgs, w, n, kinds), a.repeats)
    print(f"draw_prompts        B={b} {s}x{s}, 8 waypoints: {t * 1e3:8.2f} ms/batch  {t / b * 1e6:8.1f} us/image")
    packed = pack_peek(
        [PeekPrompt(paths=(seqs[i],), mask_points=torch.rand(12, 2, generator=g)) for i in range(b)], max_mask_points=16
    )
    t = best_of(lambda: draw_peek_batch(imgs, packed), a.repeats)
    print(f"draw_peek_batch     B={b} {s}x{s}, 12 mask pts:  {t * 1e3:8.2f} ms/batch  {t / b * 1e6:8.1f} us/image")
    texts = [format_waypoints(x) for x in seqs]
    t = best_of(lambda: [parse_waypoints(x) for x in texts], a.repeats)
    print(f"parse_waypoints     {b} outputs:                 {t * 1e3:8.2f} ms        {t / b * 1e6:8.1f} us/output")
    cam = Camera.look_at((1.05, -0.55, 0.85), (0.35, 0.0, 0.1), 0.95, (s, s))
    traj = torch.from_numpy(
        np.stack([np.linspace(0.2, 0.5, 200), np.sin(np.linspace(0, 3, 200)) * 0.2, np.full(200, 0.2)], -1)
    )
    t = best_of(lambda: episode_waypoints(PromptKind.CORRECTION, traj, cam), a.repeats)
    print(f"episode_waypoints   T=200 correction frames:     {t * 1e3:8.2f} ms/episode")


if __name__ == "__main__":
    main()
