"""What PhysX's enhanced determinism costs per env step (docs/evaluation.md, "Parallelism and reproducibility").

    python benchmarks/enhanced_determinism_cost.py --task rope_pulling --steps 300 --rounds 2

The flag (`PhysxSceneConfig.enable_enhanced_determinism`) would make a trial's outcome independent of the
contact pairs its worker's earlier trials left in the scene; this measures its price on the CPU step, the
same random actions from the same seed with the flag off and on, interleaved rounds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from topovla_ms.tasks import make_env


def step_ms(task: str, enhanced: bool, steps: int, seed: int) -> float:
    env = make_env(task, sim_config={"scene_config": {"enable_enhanced_determinism": enhanced}})
    try:
        assert env.unwrapped.sim_config.scene_config.enable_enhanced_determinism == enhanced
        rng = np.random.default_rng(0)
        actions = [
            torch.as_tensor(rng.uniform(-1, 1, env.action_space.shape), dtype=torch.float32) for _ in range(steps)
        ]
        env.reset(seed=seed)
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        return 1000 * (time.perf_counter() - t0) / steps
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="rope_pulling")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seed", type=int, default=2000004)
    a = p.parse_args()
    print("| task | enhanced determinism | ms / step, per round |")
    print("| --- | --- | --- |")
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(a.rounds):
        for flag in (False, True):
            times[flag].append(step_ms(a.task, flag, a.steps, a.seed))
    for flag, ts in times.items():
        print(f"| {a.task} | {'on' if flag else 'off'} | {' / '.join(f'{t:.2f}' for t in ts)} |")


if __name__ == "__main__":
    main()
