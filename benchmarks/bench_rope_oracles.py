"""Success rate of the rope-task oracles on fresh nominal seeds (issue 4 target: >= 90% on 50 seeds).

    .venv/bin/python benchmarks/bench_rope_oracles.py --task cable_threading --episodes 50 --seed 1000

Prints one line per episode and a summary (success rate, mean episode length, wall time per episode);
``--json PATH`` also writes the per-episode results.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, choices=["rope_pulling", "cable_threading"])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000, help="first seed; episodes use seed, seed+1, ...")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    import gymnasium as gym
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper

    from topovla_ms.planning.oracle import make_oracle
    from topovla_ms.tasks import TASKS

    env = FlattenActionSpaceWrapper(gym.make(TASKS[args.task], obs_mode="state", sim_backend="physx_cpu"))
    oracle = make_oracle(env)
    max_steps = gym.spec(TASKS[args.task]).max_episode_steps
    rows = []
    for k in range(args.episodes):
        seed = args.seed + k
        t0 = time.time()
        env.reset(seed=seed)
        oracle.reset(env)
        for t in range(max_steps):  # noqa: B007 (read after the loop)
            _, _, _, trunc, info = env.step(oracle.act(env))
            if bool(oracle.done.all()) or bool(torch.as_tensor(trunc).any()):
                break
        row = dict(
            seed=seed,
            success=bool(info["success"]),
            steps=t + 1,
            hv=int(info["hv"]),
            tip_to_goal=float(info["tip_to_goal"]),
            seconds=round(time.time() - t0, 2),
        )
        rows.append(row)
        print(row, flush=True)
    n = len(rows)
    ok = sum(r["success"] for r in rows)
    print(
        f"{args.task}: success {ok}/{n} = {100.0 * ok / n:.0f}%, mean steps {sum(r['steps'] for r in rows) / n:.0f}, "
        f"mean wall {sum(r['seconds'] for r in rows) / n:.1f} s/episode (seeds {args.seed}..{args.seed + n - 1})"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    env.close()


if __name__ == "__main__":
    main()
