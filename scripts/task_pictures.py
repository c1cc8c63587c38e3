"""Render each registered task's initial scene-camera observation, with and without domain randomization.

    .venv/bin/python scripts/task_pictures.py --out docs/tasks --tasks box_pickup

Writes ``<task>_initial.png`` (nominal start, no DR), ``<task>_initial_dr.png`` (4 DR seeds side by side)
and, for Box Pickup, ``box_pickup_mismatched.png`` (right arm through the gate, h^v = 1).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

import topovla_ms.tasks as tasks


def _frame(env, seed: int, **options) -> np.ndarray:
    env.reset(seed=seed, options=options)
    return env.unwrapped.render_scene_rgb()[0].cpu().numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/tasks"))
    ap.add_argument("--tasks", nargs="*", default=list(tasks.TASKS))
    ap.add_argument("--size", type=int, default=224)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.tasks:
        kw = dict(
            obs_mode="state", sim_backend="physx_cpu", num_envs=1, camera_width=args.size, camera_height=args.size
        )
        env = gym.make(tasks.TASKS[name], **kw)
        cv2.imwrite(str(args.out / f"{name}_initial.png"), _frame(env, 0)[..., ::-1])
        if name == "box_pickup":
            cv2.imwrite(str(args.out / f"{name}_mismatched.png"), _frame(env, 0, mismatch=True)[..., ::-1])
        env.close()
        env = gym.make(tasks.TASKS[name], domain_randomization=True, **kw)
        row = np.concatenate([_frame(env, s) for s in range(4)], 1)
        cv2.imwrite(str(args.out / f"{name}_initial_dr.png"), row[..., ::-1])
        env.close()
        print("wrote", name)


if __name__ == "__main__":
    main()
