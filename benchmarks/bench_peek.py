"""PEEK baseline data path: label building per episode, replay-buffer build and PEEK-drawn sampling.

    .venv/bin/python benchmarks/bench_peek.py [--data DATASET_DIR] [--episodes 6 --steps 120]

Without ``--data`` it times synthetic PEEK-labellable episodes (`synthetic_episode(object_points=17)`);
with ``--data`` a recorded dataset (episodes need ``extras/object_points``, i.e. recorded after the envs
exposed ``peek_object_points()``). Compares ``LoaderConfig(prompts="peek")`` with ``"ours"``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from topovla_ms.data.format import Dataset, DatasetWriter
from topovla_ms.data.loader import LoaderConfig, build_replay_buffer, episode_peek_fields
from topovla_ms.data.synthetic import synthetic_episode


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, help="a recorded dataset folder (default: synthetic episodes)")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--image", type=int, default=128, help="synthetic recorded image side")
    p.add_argument("--size", type=int, default=96, help="buffer image side (the native VLA's input)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(1)
    tmp = tempfile.TemporaryDirectory()
    data = args.data
    if data is None:
        data = Path(tmp.name) / "data"
        w = DatasetWriter(data, {"bench": "peek"})
        for i in range(args.episodes):
            w.add(
                synthetic_episode(
                    args.steps, seed=i, image_size=(args.image, args.image), object_points=17, with_env_states=False
                )
            )
    ds = Dataset(data)
    eps = [ds.read(r, load_env_states=False) for r in ds.stored()]
    frames = sum(e.length for e in eps)
    t = time.perf_counter()
    for e in eps:
        episode_peek_fields(e, LoaderConfig(prompts="peek"))
    label_s = time.perf_counter() - t
    print(f"{len(eps)} episodes, {frames} frames ({'recorded: ' + str(args.data) if args.data else 'synthetic'})")
    print(
        f"PEEK labels (episode_peek_fields): {1000 * label_s / len(eps):.0f} ms / episode, "
        f"{1000 * label_s / frames:.2f} ms / frame"
    )
    for mode in ("ours", "peek"):
        cfg = LoaderConfig(prompts=mode, image_size=(args.size, args.size), batch_size=args.batch)
        t = time.perf_counter()
        buf, _ = build_replay_buffer(data, cfg)
        build_s = time.perf_counter() - t
        ms = _median_ms(buf.sample, args.repeats)
        print(f"prompts={mode}: build {build_s:.2f} s, sample batch {args.batch} @ {args.size}px {ms:.1f} ms median")


if __name__ == "__main__":
    main()
