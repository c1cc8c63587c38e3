"""Trials per minute of the evaluator on the CPU: one process vs `workers=2` vs ManiSkill's CPU vector env
(`num_envs=2`, physx_cpu). `python benchmarks/bench_vector_eval.py TRIALS MAX_STEPS` (BENCHMARKS.md, Evaluation)."""

import sys
import tempfile
import time
from pathlib import Path

import torch

from topovla_ms.evaluate import EvalConfig, MethodSpec, evaluate
from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
from topovla_ms.learners.vla.modeling_native import NativeVLA
from topovla_ms.learners.vla.processor import NormStats, Processor
from topovla_ms.tasks import TopoBoxPickupEnv

if __name__ == "__main__":
    IMAGE = 64
    root = Path(tempfile.mkdtemp())
    torch.manual_seed(0)
    vla = NativeVLA(
        NativeVLAConfig(
            image_size=IMAGE,
            encoder_channels=(16, 32),
            dim=32,
            heads=2,
            context_depth=1,
            expert_depth=1,
            num_inference_steps=2,
        )
    )
    vla.save_pretrained(root / "vla")
    Processor(
        IMAGE,
        [TopoBoxPickupEnv.instruction],
        state_stats=NormStats(torch.zeros(32), torch.ones(32)),
        action_stats=NormStats(torch.zeros(14), torch.full((14,), 0.3)),
    ).save_pretrained(root / "vla")
    trials, steps = int(sys.argv[1]), int(sys.argv[2])
    for name, kw in [("1 process", dict()), ("workers=2", dict(workers=2)), ("vector num_envs=2", dict(num_envs=2))]:
        cfg = EvalConfig(
            task="box_pickup",
            trials=trials,
            seed=0,
            max_steps=steps,
            image_size=IMAGE,
            videos=0,
            sim_backend="physx_cpu",
            **kw,
        )
        t = time.time()
        evaluate(cfg, [MethodSpec("base", vla=str(root / "vla"))], root / name.replace(" ", "_"), progress=False)
        dt = time.time() - t
        print(f"{name}: {trials} trials x {steps} steps in {dt:.1f} s = {trials / dt * 60:.2f} trials/min", flush=True)
