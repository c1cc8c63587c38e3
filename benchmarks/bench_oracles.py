"""Scripted-oracle success rate on fresh seeds, measured by the env's own ``evaluate()``.

    .venv/bin/python benchmarks/bench_oracles.py --task box_pickup --episodes 50
    .venv/bin/python benchmarks/bench_oracles.py --task box_pickup --episodes 20 --mismatch-prob 1.0

An episode succeeds when ``info["success"]`` is true at any step before the time limit (state-only obs,
physx_cpu, one env). Seeds are ``--seed-offset + i``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

import topovla_ms.tasks as tasks
from topovla_ms.planning.oracle import make_oracle


def run(
    task: str,
    episodes: int,
    seed_offset: int = 0,
    mismatch_prob: float | None = None,
    noise_std: float = 0.0,
    verbose: bool = False,
) -> dict:
    if task not in tasks.TASKS:
        raise SystemExit(f"unknown task {task!r}; known: {sorted(tasks.TASKS)}")
    env_id = tasks.TASKS[task]
    if env_id not in REGISTERED_ENVS:
        raise SystemExit(f"{env_id} is not registered in this checkout")
    max_steps = REGISTERED_ENVS[env_id].max_episode_steps
    env = gym.make(env_id, obs_mode="state", sim_backend="physx_cpu", num_envs=1)
    oracle = make_oracle(env, noise_std=noise_std, generator=torch.Generator().manual_seed(seed_offset))
    results = []
    t0 = time.perf_counter()
    for i in range(episodes):
        opts = {} if mismatch_prob is None else dict(mismatch_prob=mismatch_prob)
        _, info = env.reset(seed=seed_offset + i, options=opts)
        oracle.reset(env)
        ok, steps, ever = False, 0, bool(info.get("ever_hv_correct", torch.tensor([True]))[0])
        for steps in range(1, max_steps + 1):  # noqa: B007 (read after the loop)
            _, _, _, _, info = env.step(oracle.act(env))
            if bool(info["success"][0]):
                ok = True
                break
        ever = bool(info.get("ever_hv_correct", torch.tensor([ever]))[0])
        results.append((ok, steps, ever))
        if verbose:
            print(f"seed {seed_offset + i}: success={ok} steps={steps} ever_hv_correct={ever}", flush=True)
    dt = time.perf_counter() - t0
    env.close()
    n_ok = sum(r[0] for r in results)
    return dict(
        task=task,
        episodes=episodes,
        successes=n_ok,
        rate=n_ok / episodes,
        mean_steps_success=sum(r[1] for r in results if r[0]) / max(n_ok, 1),
        ever_hv_correct=sum(r[2] for r in results) / episodes,
        seconds=dt,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=sorted(tasks.TASKS))
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument(
        "--mismatch-prob",
        type=float,
        default=None,
        help="Box Pickup only: override the env's mismatch_prob (default: the env's, 0)",
    )
    ap.add_argument("--noise-std", type=float, default=0.0)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    r = run(args.task, args.episodes, args.seed_offset, args.mismatch_prob, args.noise_std, args.verbose)
    print(
        f"{r['task']}: {r['successes']}/{r['episodes']} = {100 * r['rate']:.0f}% success, "
        f"{r['mean_steps_success']:.0f} steps per successful episode, ever h^v = h* in "
        f"{100 * r['ever_hv_correct']:.0f}%, {r['seconds']:.0f} s "
        f"({60 * r['episodes'] / r['seconds']:.1f} episodes/min)"
    )


if __name__ == "__main__":
    main()
