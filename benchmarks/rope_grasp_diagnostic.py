"""Where does a Rope Pulling policy fail? One JSON line per episode, for reading a failure mode without videos.

    python benchmarks/rope_grasp_diagnostic.py CHECKPOINT --seeds 100000 100002 > diag.jsonl

Per episode (validation seeds, nominal starts, 128 px camera, up to 500 steps): the tip's distance to the
goal at the start, its minimum and at the end, the highest the tip was lifted, and how many times a
gripper command switched to closed. A policy that closes its grippers but never moves the tip does not
hold the rope; one that moves the tip but stalls short of the goal does not finish the pulls.
"""

from __future__ import annotations

import argparse
import json

import torch

from topovla_ms.augment import AugmentConfig, BasePolicy
from topovla_ms.data.loader import GRIPPER_DIMS
from topovla_ms.tasks import make_env


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", help="VLA checkpoint (or training folder)")
    p.add_argument("--seeds", type=int, nargs=2, default=(100000, 100002), metavar=("FIRST", "END"))
    p.add_argument("--max-steps", type=int, default=500)
    args = p.parse_args()
    cfg = AugmentConfig(task="rope_pulling", policy=args.checkpoint, image_size=(128, 128), progress=False)
    env = make_env("rope_pulling", image_size=(128, 128), num_envs=1, obs_mode="none", sim_backend="physx_cpu")
    policy = BasePolicy(cfg, env, torch.Generator().manual_seed(0))
    for seed in range(*args.seeds):
        env.reset(seed=seed)
        policy.reset(env)
        u = env.unwrapped
        d0 = float(u.tip_to_goal()[0])
        d_min, z_max, closes, last, info, steps = d0, 0.0, 0, None, {}, 0
        while steps < args.max_steps:
            a = policy.action(env)
            closed = a.reshape(-1)[list(GRIPPER_DIMS)] < 0
            if last is not None:
                closes += int((closed & ~last).sum())
            last = closed
            _, _, _, _, info = env.step(a)
            steps += 1
            d_min = min(d_min, float(info["tip_to_goal"]))
            z_max = max(z_max, float(u.rope.tip()[0, 2]))
            if bool(info["success"]):
                break
        row = dict(
            seed=seed,
            success=bool(info["success"]),
            steps=steps,
            tip_start=round(d0, 3),
            tip_min=round(d_min, 3),
            tip_end=round(float(info["tip_to_goal"]), 3),
            tip_zmax=round(z_max, 3),
            gripper_closes=closes,
        )
        print(json.dumps(row), flush=True)
    env.close()


if __name__ == "__main__":
    main()
