"""Learning curve of the native VLA on one task: nominal-start success against training wall time.

    python benchmarks/bench_vla_learning.py --task box_pickup --data D_NOMINAL --out /tmp/curve \
        [--config configs/vla/cpu.yaml] [--set train.steps=3000] [--eval-steps 500 1000 2000 3000] \
        [--trials 50] [--raw] [--phase all|train|eval]

Trains `pi_base` (the native VLA on D_nominal only) with the given preset, keeping a checkpoint at every
``--eval-steps`` step, then evaluates each of them closed loop on ``--trials`` nominal starts (validation
seeds ``--seed``..., no mismatch) with `topovla_ms.evaluate`. ``--raw`` also evaluates the raw (non-EMA)
weights stored beside the final EMA checkpoint: the EMA ablation at no extra training cost. Everything is
resumable (training from its last checkpoint, evaluation trial by trial); ``--phase train`` and
``--phase eval --wait`` run the two halves side by side on two cores, the evaluator picking up each
checkpoint as it appears. Writes ``curve.json`` (step, training seconds, successes, Wilson interval per
variant) and ``curve.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ckpt(out: Path, step: int) -> Path:
    return out / "train" / "checkpoints" / f"step_{step:07d}"


def raw_checkpoint(ckpt: Path) -> Path:
    """A copy of an EMA checkpoint holding the raw weights of its train state (cached beside it)."""
    import torch
    from safetensors.torch import save_file

    dst = ckpt.parent.parent / "raw" / ckpt.name
    if (dst / "model.safetensors").is_file():
        return dst
    state = torch.load(ckpt / "train_state.pt", map_location="cpu", weights_only=True)
    if "raw_model" not in state:
        raise ValueError(f"{ckpt} was trained without EMA: no raw weights to evaluate")
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(ckpt, tmp, ignore=shutil.ignore_patterns("train_state.pt", "model.safetensors"))
    save_file({k: v.contiguous() for k, v in state["raw_model"].items()}, str(tmp / "model.safetensors"))
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)
    return dst


def elapsed_at(out: Path, step: int) -> float | None:
    """Training seconds at ``step`` (the checkpoint's train state, else the metrics log)."""
    import torch

    f = _ckpt(out, step) / "train_state.pt"
    if f.is_file():
        s = torch.load(f, map_location="cpu", weights_only=True)
        if "elapsed_s" in s:
            return float(s["elapsed_s"])
    return None


def train_phase(args: argparse.Namespace, out: Path) -> None:
    from topovla_ms.learners.train import load_run_config
    from topovla_ms.train_vla import train_vla

    run = load_run_config(args.config, args.set)
    run["data"]["dirs"] = [str(d) for d in args.data]
    run["data"]["draw_prompts"] = False  # pi_base: raw nominal frames
    run["train"]["output_dir"] = str(out / "train")
    run["train"]["keep_last"] = 0
    steps = sorted(set(args.eval_steps))
    run["train"]["steps"] = max(steps)
    # a checkpoint at every evaluated step: save_every = their gcd
    from functools import reduce
    from math import gcd

    run["train"]["save_every"] = reduce(gcd, steps)
    (out / "run_config.json").write_text(json.dumps(run, indent=1))
    train_vla(run, resume=True)


def eval_phase(args: argparse.Namespace, out: Path) -> list[dict]:
    """Every checkpoint (and variant) on the same seeds, in one process that keeps its env between them;
    each trial is appended to ``eval/<variant>_step<N>.jsonl`` as it ends, so a re-run resumes."""
    import torch
    from tqdm import tqdm

    from topovla_ms.evaluate import EvalConfig, MethodSpec, _Runner
    from topovla_ms.report import wilson_interval

    cfg = EvalConfig(
        task=args.task,
        trials=args.trials,
        seed=args.seed,
        mismatch_prob=0.0,
        image_size=args.image_size,
        videos=0,
        max_steps=args.max_steps,
    )
    seeds = [args.seed + i for i in range(args.trials)]
    torch.set_num_threads(cfg.torch_threads)  # as the evaluator's workers: 2 threads beside other jobs ran ~15x slower
    runner = _Runner(cfg)
    rows = []
    variants = ["ema", "raw"] if args.raw else ["ema"]
    (out / "eval").mkdir(parents=True, exist_ok=True)
    try:
        for step in sorted(set(args.eval_steps)):
            ckpt = _ckpt(out, step)
            while args.wait and not (ckpt / "train_state.pt").is_file():
                time.sleep(20)
            if not ckpt.is_dir():
                print(f"[curve] no checkpoint at step {step}; skipped", file=sys.stderr)
                continue
            for variant in variants:
                if variant == "raw" and step != max(args.eval_steps):
                    continue  # the EMA ablation: at the final step only
                try:
                    path = ckpt if variant == "ema" else raw_checkpoint(ckpt)
                except ValueError:  # trained without EMA: the checkpoint's weights are the raw ones
                    continue
                log = out / "eval" / f"{variant}_step{step:07d}.jsonl"
                done = {}
                if log.is_file():
                    for line in log.read_text().splitlines():
                        try:
                            r = json.loads(line)
                            done[r["seed"]] = r
                        except (json.JSONDecodeError, KeyError):
                            continue  # a line cut short by a crash: that trial runs again
                spec = MethodSpec("base", vla=str(path))
                for seed in tqdm([s for s in seeds if s not in done], desc=f"{variant} step {step}"):
                    (r,) = runner.run(spec, [seed], [], None)
                    r = {k: r[k] for k in ("seed", "success", "length", "timing")}
                    with log.open("a") as f:
                        f.write(json.dumps(r) + "\n")
                    done[seed] = r
                runner.methods.clear()  # one checkpoint's models at a time
                k = sum(bool(done[s]["success"]) for s in seeds)
                lo, hi = wilson_interval(k, len(seeds))
                rows.append(
                    {
                        "variant": variant,
                        "step": step,
                        "train_s": elapsed_at(out, step),
                        "trials": len(seeds),
                        "successes": int(k),
                        "success": k / max(1, len(seeds)),
                        "ci95": [lo, hi],
                        "mean_length": sum(done[s]["length"] for s in seeds) / max(1, len(seeds)),
                    }
                )
                print(f"[curve] {variant} step {step}: {k}/{len(seeds)}", flush=True)
                _write(out, args, rows)
    finally:
        runner.close()
    return rows


def _write(out: Path, args: argparse.Namespace, rows: list[dict]) -> None:
    meta = {
        "task": args.task,
        "data": [str(d) for d in args.data],
        "config": str(args.config),
        "set": args.set,
        "split": "val",
        "seed": args.seed,
        "mismatch_prob": 0.0,
        "image_size": args.image_size,
    }
    try:
        from topovla_ms.data.format import Dataset

        meta["demonstrations"] = sum(len(Dataset(d).stored()) for d in args.data)
    except Exception:
        pass
    (out / "curve.json").write_text(json.dumps({"meta": meta, "points": rows}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for variant in sorted({r["variant"] for r in rows}):
        pts = [r for r in rows if r["variant"] == variant]
        x = [(r["train_s"] or 0) / 60 for r in pts]
        y = [100 * r["success"] for r in pts]
        lo = [100 * (r["success"] - r["ci95"][0]) for r in pts]
        hi = [100 * (r["ci95"][1] - r["success"]) for r in pts]
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=f"{variant} weights")
    ax.set_xlabel("training wall time (min, 2-core CPU)")
    ax.set_ylabel(f"nominal success (%), {args.trials} trials")
    ax.set_ylim(-2, 102)
    ax.set_title(f"pi_base on {args.task}: {meta.get('demonstrations', '?')} demos")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=["box_pickup", "cable_threading", "rope_pulling"])
    p.add_argument("--data", nargs="+", required=True, type=Path, help="D_nominal dataset folder(s)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--config", default=str(ROOT / "configs" / "vla" / "cpu.yaml"))
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--eval-steps", type=int, nargs="+", default=[500, 1000, 2000, 3000])
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--seed", type=int, default=100_000, help="first evaluation seed (validation block)")
    p.add_argument("--image-size", type=int, default=128, help="scene camera resolution (as collected)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--raw", action="store_true", help="also evaluate the final raw (non-EMA) weights")
    p.add_argument("--phase", choices=["all", "train", "eval"], default="all")
    p.add_argument("--wait", action="store_true", help="eval phase: wait for checkpoints that are not there yet")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.phase in ("all", "train"):
        train_phase(args, args.out)
    if args.phase in ("all", "eval"):
        eval_phase(args, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
