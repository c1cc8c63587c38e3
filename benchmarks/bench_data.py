"""Data-layer timings: episode write/read, replay-buffer build, batch sampling (the figure a training step
must dominate: batch 32 at 224x224, with and without prompt drawing).

    .venv/bin/python benchmarks/bench_data.py --episodes 20 --steps 100

Uses synthetic episodes (every field filled, 224x224 frames), so it needs no simulator.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch


def timeit(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the dev machine is shared)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from topovla_ms.data.format import DatasetWriter, read_episode
    from topovla_ms.data.loader import LoaderConfig, build_replay_buffer
    from topovla_ms.data.synthetic import synthetic_episode

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "d"
        w = DatasetWriter(root, {})
        t0 = time.perf_counter()
        for i in range(args.episodes):
            src = ("nominal", "correction", "continuation")[i % 3]
            w.add(synthetic_episode(args.steps, seed=i, source=src, image_size=(args.size, args.size)), index=i)
        t_write = (time.perf_counter() - t0) / args.episodes
        t_read, _ = timeit(lambda: read_episode(root / "ep_000000.h5"), 5)
        mb = sum(p.stat().st_size for p in root.glob("*.h5")) / args.episodes / 2**20
        print(
            f"episode of {args.steps} steps at {args.size}x{args.size}: write {t_write * 1e3:.0f} ms, "
            f"read {t_read * 1e3:.0f} ms, {mb:.1f} MiB on disk"
        )

        t0 = time.perf_counter()
        cfg = LoaderConfig(image_size=(args.size, args.size), batch_size=args.batch, scratch_dir=str(Path(tmp) / "mm"))
        buf, info = build_replay_buffer(root, cfg)
        t_build = time.perf_counter() - t0
        print(
            f"replay buffer: {info.num_frames} frames from {info.num_episodes} episodes built in {t_build:.1f} s "
            f"({info.num_frames / t_build:.0f} frames/s)"
        )
        raw, _ = build_replay_buffer(
            root,
            LoaderConfig(
                image_size=(args.size, args.size),
                batch_size=args.batch,
                draw_prompts=False,
                scratch_dir=str(Path(tmp) / "mm2"),
            ),
        )
        med, best = timeit(raw.sample, args.repeats)
        print(
            f"sample batch {args.batch} @ {args.size}x{args.size}, no prompts:   "
            f"median {med * 1e3:.1f} ms (min {best * 1e3:.1f})"
        )
        med, best = timeit(buf.sample, args.repeats)
        n_prompted = float((buf.sample()["waypoints_len"] > 0).float().mean())
        print(
            f"sample batch {args.batch} @ {args.size}x{args.size}, with prompts: median {med * 1e3:.1f} ms "
            f"(min {best * 1e3:.1f}; ~{n_prompted:.0%} of frames prompted)"
        )


if __name__ == "__main__":
    main()
