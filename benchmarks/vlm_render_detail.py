"""Does the h^v VLM depend on detail the CPU render path drops? (issue 18's "no loss" check for the VLM)

The same simulator-labelled configurations (same seeds, so the same states: the render path changes no
physics) are recorded twice, once with ManiSkill's full Panda meshes and once with the low-poly CPU path,
and one VLM calls h^v on both. Reported: accuracy per rendering and per true class (Wilson 95 %), how
many configurations get the same call, and the mean per-pixel difference of the two renderings.

    .venv/bin/python benchmarks/vlm_render_detail.py --vlm <run>/train_vlm --task box_pickup \
        --configurations 100 --split val --out results/rendering/box_vlm_render_detail

Two Table II sets per rendering: the reset states (half mismatched on Box Pickup) and the states along
oracle rollouts through every subgoal (Table II's `oracle` set), both on the split's seeds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from topovla_ms import splits
from topovla_ms.data.loader import iter_frames
from topovla_ms.learners.factory import load_policy
from topovla_ms.vlm_eval import SET_DEFAULTS, default_mismatch_prob, hv_metrics, sample_configurations

DETAILS = ("full", "low")


def sample(task: str, n: int, split: str, image: int, detail: str, root: Path) -> dict[str, Path]:
    sets = {}
    for name in ("reset", "oracle"):
        kw = {} if name == "reset" else dict(SET_DEFAULTS["oracle"])
        sets[name] = sample_configurations(
            task,
            n,
            seed=splits.first_seed("eval_vlm", split, name),
            image_size=(image, image),
            mismatch_prob=default_mismatch_prob(task),
            out=root / detail / name,
            env_kwargs={"render_detail": detail},
            progress=True,
            **kw,
        )
    return sets


def frames(folder: Path) -> tuple[np.ndarray, list[int], list[str]]:
    fr = [f for f in iter_frames(folder, success_only=False, include_last=False) if f.hv_valid]
    return np.stack([f.image for f in fr]), [f.hv for f in fr], [f.instruction for f in fr]


def calls(vlm, images: np.ndarray, instr: list[str], batch: int = 32) -> list[int]:
    out = []
    for i in range(0, len(images), batch):
        out += torch.as_tensor(vlm.predict_hv(torch.from_numpy(images[i : i + batch]), instr[i : i + batch])).tolist()
    return [int(x) for x in out]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vlm", required=True, help="VLM checkpoint or run folder")
    p.add_argument("--task", default="box_pickup")
    p.add_argument("--configurations", type=int, default=100, help="per set and rendering")
    p.add_argument("--split", choices=("val", "test"), default="val")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    vlm = load_policy(args.vlm, kind="vlm")
    cache = args.out / "configs"
    res: dict = {
        "vlm": str(args.vlm),
        "task": args.task,
        "split": args.split,
        "image_size": args.image_size,
        "sets": {},
    }
    for name in ("reset", "oracle"):
        per = {}
        for detail in DETAILS:
            folder = sample(args.task, args.configurations, args.split, args.image_size, detail, cache)[name]
            img, hv, instr = frames(folder)
            per[detail] = {"images": img, "hv": hv, "pred": calls(vlm, img, instr)}
        full, low = per["full"], per["low"]
        if full["hv"] != low["hv"]:
            raise RuntimeError(f"{name}: the two renderings' configurations have different h^v labels")
        diff = np.abs(full["images"].astype(np.int16) - low["images"].astype(np.int16))
        res["sets"][name] = {
            "configurations": len(full["hv"]),
            "hv": {d: hv_metrics(per[d]["hv"], per[d]["pred"]) for d in DETAILS},
            "same_call": int(sum(a == b for a, b in zip(full["pred"], low["pred"]))),
            "mean_abs_pixel_diff": round(float(diff.mean()), 3),
            "pixels_differing_over_32": round(float((diff.max(-1) > 32).mean()), 4),
        }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=1) + "\n")
    lines = [
        f"# h^v VLM on full vs low-poly renderings ({args.task}, {args.split} split, {args.image_size} px)",
        "",
        f"VLM: `{args.vlm}`. Same configurations (seeds) rendered both ways; 95 % Wilson intervals.",
        "",
        "| set | n | accuracy, full meshes | accuracy, low-poly | per class (full / low) | same call "
        "| mean abs pixel diff (/255) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]

    def pct(m: dict) -> str:
        return f"{100 * m['accuracy']:.0f} % [{100 * m['ci95'][0]:.0f}, {100 * m['ci95'][1]:.0f}]"

    for name, r in res["sets"].items():
        hv = r["hv"]
        classes = "; ".join(
            f"h^v={c}: {hv['full']['per_class'][c]['correct']}/{hv['full']['per_class'][c]['n']} / "
            f"{hv['low']['per_class'][c]['correct']}/{hv['low']['per_class'][c]['n']}"
            for c in hv["full"]["per_class"]
        )
        n = r["configurations"]
        lines.append(
            f"| {name} | {n} | {pct(hv['full'])} | {pct(hv['low'])} | {classes} | {r['same_call']} / {n} "
            f"| {r['mean_abs_pixel_diff']} |"
        )
    (args.out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
