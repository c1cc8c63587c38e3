"""Native VLM throughput: training examples/s and inference calls/s (f_hv, f_way) for a preset's model.

    .venv/bin/python benchmarks/bench_vlm.py --config configs/vlm/quickstart.yaml --threads 1 2
    .venv/bin/python benchmarks/bench_vlm.py --config configs/vlm/paper.yaml --device cuda

One training example is one frame supervising both calls (h^v and waypoints). Synthetic batches with the
contract's shapes; half the frames carry 4-point prompts, half are nominal.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from topovla_ms.learners.factory import make_config, make_model
from topovla_ms.learners.train import load_run_config
from topovla_ms.learners.vla.processor import Processor
from topovla_ms.learners.vlm.modeling_native import NativeVLMPolicy


def batch(b: int, cfg) -> TensorDict:
    n = torch.where(torch.arange(b) % 2 == 0, 4, 0)
    return TensorDict(
        rgb=torch.randint(0, 255, (b, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8),
        task_index=torch.zeros(b, dtype=torch.long),
        hv=torch.tensor(cfg.hv_values)[torch.arange(b) % len(cfg.hv_values)],
        h_star=torch.full((b,), cfg.hv_values[0]),
        waypoints=torch.rand(b, cfg.max_waypoints, 2),
        waypoints_len=n,
        prompt_kind=(n > 0).long(),
        batch_size=[b],
    )


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, calls: int, device: torch.device) -> float:
    fn()
    ts = []
    for _ in range(calls):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/vlm/quickstart.yaml")
    p.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--calls", type=int, default=10)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--precision", choices=["fp32", "bf16"])
    args = p.parse_args()
    run = load_run_config(args.config)
    cfg = make_config(run.get("policy", "native_vlm"), run["model"])
    bs = args.batch_size or int(run["train"].get("batch_size", 32))
    precision = args.precision or run["train"].get("precision", "fp32")
    device = torch.device(args.device)
    data = batch(bs, cfg)
    proc = Processor(cfg.image_size, ["pick up the box by its handles"])
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"# {args.config}: image {cfg.image_size}, dim {cfg.dim}, batch {bs}, {precision}, device {name}")
    ins = ["pick up the box by its handles"]
    for threads in args.threads:
        torch.set_num_threads(threads)
        torch.manual_seed(0)
        model = make_model("native_vlm", cfg).to(device)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        auto = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

        def step():
            with auto:
                loss = model(proc.preprocess(data, device))["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()

        step_s = timed(step, args.steps, device)
        policy = NativeVLMPolicy(model, proc, device)
        rgb = data["rgb"][:1]
        with auto:
            hv_s = timed(lambda: policy.predict_hv(rgb, ins), args.calls, device)
            wp_s = timed(
                lambda: policy.predict_waypoints(rgb, ins, torch.tensor([cfg.hv_values[0]]), cfg.hv_values[0]),
                args.calls,
                device,
            )
        print(
            f"threads {threads}: {sum(x.numel() for x in model.parameters()) / 1e6:.2f} M params | train "
            f"{bs / step_s:.1f} examples/s ({step_s * 1e3:.0f} ms/step) | f_hv {1 / hv_s:.1f} calls/s, "
            f"f_way {1 / wp_s:.1f} calls/s (B=1; both calls per policy update: {1 / (hv_s + wp_s):.1f}/s)"
        )


if __name__ == "__main__":
    main()
