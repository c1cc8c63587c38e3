"""Native VLA throughput: training samples/s and inference chunks/s for a preset's model.

    .venv/bin/python benchmarks/bench_vla.py --config configs/vla/quickstart.yaml --threads 1 2
    .venv/bin/python benchmarks/bench_vla.py --config configs/vla/paper.yaml --device cuda

Synthetic batches with the contract's shapes (the loader's cost is measured by bench_data.py). Training
steps include preprocessing (resize, normalisation), forward, backward, clipping and AdamW; inference
is `NativeVLAPolicy.act` (10 Euler steps of the action expert over one encoded context).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from topovla_ms.learners.factory import make_config, make_model
from topovla_ms.learners.train import load_run_config
from topovla_ms.learners.vla.modeling_native import NativeVLAPolicy
from topovla_ms.learners.vla.processor import Processor
from topovla_ms.policies import PolicyObservation


def batch(b: int, cfg, raw: int) -> TensorDict:
    return TensorDict(
        rgb=torch.randint(0, 255, (b, raw, raw, 3), dtype=torch.uint8),
        state=torch.randn(b, cfg.state_dim),
        action_chunk=torch.rand(b, cfg.chunk_size, cfg.action_dim) * 2 - 1,
        action_is_pad=torch.zeros(b, cfg.chunk_size, dtype=torch.bool),
        task_index=torch.zeros(b, dtype=torch.long),
        batch_size=[b],
    )


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/vla/quickstart.yaml")
    p.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=10, help="timed training steps (after 2 warm-up steps)")
    p.add_argument("--calls", type=int, default=10, help="timed inference calls")
    p.add_argument("--batch-size", type=int, help="override train.batch_size")
    p.add_argument("--precision", choices=["fp32", "bf16"], help="override train.precision")
    args = p.parse_args()
    run = load_run_config(args.config)
    cfg = make_config(run.get("policy", "native_vla"), run["model"])
    bs = args.batch_size or int(run["train"].get("batch_size", 32))
    precision = args.precision or run["train"].get("precision", "fp32")
    device = torch.device(args.device)
    data = batch(bs, cfg, cfg.image_size)
    stats = Processor.compute_stats([data])
    proc = Processor(cfg.image_size, ["pick up the box by its handles"], state_stats=stats[0], action_stats=stats[1])
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(
        f"# {args.config}: image {cfg.image_size}, dim {cfg.dim}, objective {cfg.objective}, batch {bs}, "
        f"{precision}, device {name}"
    )
    for threads in args.threads:
        torch.set_num_threads(threads)
        torch.manual_seed(0)
        model = make_model("native_vla", cfg).to(device)
        n_params = sum(x.numel() for x in model.parameters())
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        auto = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
        times = []
        for i in range(args.steps + 2):
            sync(device)
            t = time.perf_counter()
            with auto:
                loss = model(proc.preprocess(data, device))["loss"]
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sync(device)
            if i >= 2:
                times.append(time.perf_counter() - t)
        step = statistics.median(times)
        policy = NativeVLAPolicy(model, proc, device)
        results = []
        for b in (1, 8):
            obs = PolicyObservation(
                data["rgb"][:b].repeat(max(1, b // bs + 1), 1, 1, 1)[:b],
                data["state"][:b].repeat(b, 1)[:b],
                ["pick up the box by its handles"] * b,
            )
            policy.act(obs)
            ct = []
            for _ in range(args.calls):
                sync(device)
                t = time.perf_counter()
                with auto:
                    policy.act(obs)
                sync(device)
                ct.append(time.perf_counter() - t)
            results.append((b, statistics.median(ct)))
        inf = ", ".join(f"B={b}: {1 / c:.1f} calls/s = {b / c:.1f} chunks/s ({c * 1e3:.0f} ms)" for b, c in results)
        print(
            f"threads {threads}: {n_params / 1e6:.2f} M params | train {bs / step:.1f} samples/s "
            f"({step * 1e3:.0f} ms/step median of {args.steps}) | inference {inf}"
        )


if __name__ == "__main__":
    main()
