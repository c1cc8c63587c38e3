"""Closed-loop evaluation cost: seconds per trial per method, split into physics steps, rendering,
prompting (VLM calls / ground-truth planning + drawing) and VLA inference.

    .venv/bin/python benchmarks/bench_evaluate.py --trials 2 --max-steps 100
    .venv/bin/python benchmarks/bench_evaluate.py --trials 4 --workers 2 --methods base oracle
    .venv/bin/python benchmarks/bench_evaluate.py --trials 2 --methods base ours --render-detail full

The policies are randomly initialised native models of the quickstart size (96 px, dim 128; what they do
does not change the cost of a step much, but a random VLA never finishes early, so trials run to the step
limit). Rendering happens only at policy updates (every 10 steps); the first render of a process pays a
one-off shader compilation, reported separately as `first render` and excluded from the per-trial rows.
Seeds start at 100000 with half the starts mismatched, as in the quickstart preset.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from topovla_ms.evaluate import EvalConfig, MethodSpec, evaluate, make_env
from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
from topovla_ms.learners.vla.modeling_native import NativeVLA
from topovla_ms.learners.vla.processor import NormStats, Processor
from topovla_ms.learners.vlm.configuration_native import NativeVLMConfig
from topovla_ms.learners.vlm.modeling_native import NativeVLM


def checkpoints(root: Path, instruction: str) -> dict[str, str]:
    torch.manual_seed(0)
    NativeVLA(NativeVLAConfig()).save_pretrained(root / "vla")
    Processor(
        96,
        [instruction],
        state_stats=NormStats(torch.zeros(32), torch.ones(32)),
        action_stats=NormStats(torch.zeros(14), torch.full((14,), 0.3)),
    ).save_pretrained(root / "vla")
    NativeVLM(NativeVLMConfig()).save_pretrained(root / "vlm")
    Processor(96, [instruction]).save_pretrained(root / "vlm")
    return {"vla": str(root / "vla"), "vlm": str(root / "vlm")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="box_pickup")
    p.add_argument("--methods", nargs="+", default=["base", "ours", "ours-gt", "oracle"])
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument(
        "--render-detail",
        default="auto",
        choices=["auto", "full", "low"],
        help="the tasks' render_detail (docs/rendering.md), passed as env_kwargs",
    )
    p.add_argument("--vla", help="a real VLA checkpoint instead of the random one")
    p.add_argument("--vlm", help="a real VLM checkpoint instead of the random one")
    args = p.parse_args()

    cfg = EvalConfig(
        task=args.task,
        trials=args.trials,
        max_steps=args.max_steps,
        image_size=args.image_size,
        workers=args.workers,
        videos=0,
        env_kwargs={"render_detail": args.render_detail},
    )
    with tempfile.TemporaryDirectory() as tmp:
        env = make_env(cfg)
        env.reset(seed=0)
        t0 = time.perf_counter()
        env.unwrapped.render_scene_rgb()
        first = time.perf_counter() - t0
        instruction = env.unwrapped.instruction
        env.close()
        ck = checkpoints(Path(tmp), instruction)
        vla, vlm = args.vla or ck["vla"], args.vlm or ck["vlm"]
        specs = {
            "base": MethodSpec("base", vla=vla),
            "ours": MethodSpec("ours", vla=vla, vlm=vlm),
            "ours-gt": MethodSpec("ours-gt", vla=vla),
            "oracle": MethodSpec("oracle"),
        }
        t0 = time.perf_counter()
        evaluate(cfg, [specs[m] for m in args.methods], Path(tmp) / "out", progress=False)
        wall = time.perf_counter() - t0
        timing = json.loads((Path(tmp) / "out" / "eval_config.json").read_text())["seconds_per_trial"]
    print(
        f"task {args.task}, {args.trials} trials x {args.max_steps} steps, {args.image_size} px, "
        f"workers {args.workers}, render_detail {args.render_detail}, torch threads 1; "
        f"first render of a process {first:.1f} s; "
        f"evaluate() wall {wall:.1f} s"
    )
    print("| method | s / trial | env steps | renders | prompts (VLM / GT planning) | VLA / oracle | reset |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for m in args.methods:
        t = timing[m]
        print(
            f"| {m} | {t['total_s']:.1f} | {t['step_s']:.1f} ({1000 * t['step_s'] / max(t['steps'], 1):.0f} ms/step) "
            f"| {t['render_s']:.1f} ({t['updates']:.0f} updates) | {t['prompt_s']:.1f} | {t['policy_s']:.1f} "
            f"| {t['reset_s']:.1f} |"
        )


if __name__ == "__main__":
    main()
