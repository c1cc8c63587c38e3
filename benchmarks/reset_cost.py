"""What a fresh PhysX scene at every reset costs (tasks/scene.py, ``reconfiguration_freq``).

    python benchmarks/reset_cost.py [--tasks rope_pulling box_pickup cable_threading] [--resets 5]

Seconds per seeded ``reset()`` of one env (rgb observations at 128 px, the evaluation's) with one scene
kept across resets (``reconfiguration_freq=0``) and with a new scene each reset (``1``, the default).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch

from topovla_ms.tasks import TASKS


def seconds_per_reset(env_id: str, freq: int, resets: int) -> float:
    env = gym.make(
        env_id,
        obs_mode="rgb",
        num_envs=1,
        sim_backend="physx_cpu",
        reconfiguration_freq=freq,
        camera_width=128,
        camera_height=128,
    )
    try:
        env.reset(seed=0)  # the first reset builds the scene either way
        t = time.perf_counter()
        for s in range(1, resets + 1):
            env.reset(seed=s)
        return (time.perf_counter() - t) / resets
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS), choices=sorted(TASKS))
    p.add_argument("--resets", type=int, default=5)
    a = p.parse_args()
    torch.set_num_threads(1)
    print("| task | one scene (s/reset) | fresh scene (s/reset) |")
    print("| --- | --- | --- |")
    for task in a.tasks:
        kept, fresh = (seconds_per_reset(TASKS[task], f, a.resets) for f in (0, 1))
        print(f"| {task} | {kept:.3f} | {fresh:.3f} |", flush=True)


if __name__ == "__main__":
    main()
