"""Side-by-side pictures of the full and the low-poly render path (docs/render_detail/) and their pixel difference.

For each task: the 128x128 scene-camera frame with ``render_detail="full"`` and ``"low"`` after the same
reset, and their absolute difference (x4), upscaled 3x; the mean per-pixel difference (|a - b| averaged
over pixels and RGB channels, 0-255) over ``--seeds`` resets, with visual DR off and on. Plus one 512x512
close-up of Box Pickup's arms (ManiSkill's human render camera) to check the meshes by eye.

    .venv/bin/python benchmarks/render_detail_pictures.py --out docs/render_detail --seeds 5
"""

from __future__ import annotations

import argparse
import os

import cv2
import gymnasium as gym
import numpy as np
import torch

import topovla_ms.tasks as tasks


def _frames(env_id: str, detail: str, seeds: list[int], dr: bool, size: int) -> list[np.ndarray]:
    env = gym.make(
        env_id,
        obs_mode="rgb",
        sim_backend="physx_cpu",
        num_envs=1,
        camera_width=size,
        camera_height=size,
        render_detail=detail,
        domain_randomization=dr,
    )
    try:
        out = []
        for s in seeds:
            env.reset(seed=s)
            out.append(env.unwrapped.render_scene_rgb()[0].cpu().numpy())
        return out
    finally:
        env.close()


def _closeup(env_id: str, detail: str) -> np.ndarray:
    env = gym.make(
        env_id, obs_mode="state", sim_backend="physx_cpu", num_envs=1, render_mode="rgb_array", render_detail=detail
    )
    try:
        env.reset(seed=0)
        return np.asarray(env.render()[0].cpu().numpy())[..., :3]
    finally:
        env.close()


def _side_by_side(a: np.ndarray, b: np.ndarray, scale: int) -> np.ndarray:
    diff = np.clip(np.abs(a.astype(np.int16) - b.astype(np.int16)) * 4, 0, 255).astype(np.uint8)
    row = np.concatenate([a, b, diff], 1)
    return cv2.resize(row, (row.shape[1] * scale, row.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/render_detail")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    seeds = list(range(args.seeds))
    print("| task | mean per-pixel difference, DR off | DR on | max over resets |")
    print("| --- | --- | --- | --- |")
    for name, env_id in tasks.TASKS.items():
        diffs = {}
        for dr in (False, True):
            full, low = (_frames(env_id, d, seeds, dr, args.size) for d in ("full", "low"))
            diffs[dr] = [float(np.abs(a.astype(np.float32) - b.astype(np.float32)).mean()) for a, b in zip(full, low)]
            if not dr:
                pic = _side_by_side(full[0], low[0], 3)
                cv2.imwrite(os.path.join(args.out, f"{name}.png"), pic[..., ::-1])
        worst = max(diffs[False] + diffs[True])
        print(
            f"| {name} | {np.mean(diffs[False]):.2f} / 255 | {np.mean(diffs[True]):.2f} / 255 | {worst:.2f} / 255 |",
            flush=True,
        )
    a, b = _closeup(tasks.TASKS["box_pickup"], "full"), _closeup(tasks.TASKS["box_pickup"], "low")
    cv2.imwrite(os.path.join(args.out, "box_pickup_closeup.png"), np.concatenate([a, b], 1)[..., ::-1])


if __name__ == "__main__":
    main()
