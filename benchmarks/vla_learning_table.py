"""The learning-curve table of BENCHMARKS.md ("VLA learning") from committed curve files.

    python benchmarks/vla_learning_table.py results/vla_learning [--plot results/vla_learning/curves.png]

Reads every ``<run>/curve.json`` written by `bench_vla_learning.py` and prints one markdown row per
evaluated checkpoint: task, run, weights, demonstrations, optimizer steps, training minutes, successes /
trials on nominal starts with the 95 % Wilson interval, and the mean episode length.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def rows(root: Path) -> list[str]:
    out = [
        "| task | run | weights | demos | steps | train min | nominal success | 95 % CI | mean length |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in sorted(root.glob("*/curve.json")):
        d = json.loads(f.read_text())
        m = d["meta"]
        for p in sorted(d["points"], key=lambda p: (p["step"], p["variant"])):
            lo, hi = p["ci95"]
            mins = f"{p['train_s'] / 60:.1f}" if p.get("train_s") else "-"
            out.append(
                f"| {m['task']} | {f.parent.name} | {p['variant']} | {m.get('demonstrations', '?')} | {p['step']} | "
                f"{mins} | {p['successes']}/{p['trials']} ({100 * p['success']:.0f} %) | "
                f"[{100 * lo:.0f}, {100 * hi:.0f}] | {p.get('mean_length', float('nan')):.0f} |"
            )
    return out


def plot(root: Path, png: Path) -> None:
    """Every run's EMA-weight success against optimizer steps, one panel per task, with Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(f.read_text()) | {"name": f.parent.name} for f in sorted(root.glob("*/curve.json"))]
    tasks = sorted({r["meta"]["task"] for r in runs})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for r in (r for r in runs if r["meta"]["task"] == task):
            pts = sorted((p for p in r["points"] if p["variant"] == "ema"), key=lambda p: p["step"])
            y = [100 * p["success"] for p in pts]
            err = [
                [100 * (p["success"] - p["ci95"][0]) for p in pts],
                [100 * (p["ci95"][1] - p["success"]) for p in pts],
            ]
            ax.errorbar(
                [p["step"] for p in pts],
                y,
                yerr=err,
                marker="o",
                capsize=3,
                label=f"{r['name']} ({r['meta'].get('demonstrations', '?')} demos)",
            )
        ax.set_title(task)
        ax.set_xlabel("optimizer steps (batch 32)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("nominal success (%), Wilson 95 %")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    root = Path(sys.argv[1] if len(sys.argv) > 1 and not sys.argv[1].startswith("--") else "results/vla_learning")
    print("\n".join(rows(root)))
    if "--plot" in sys.argv:
        plot(root, Path(sys.argv[sys.argv.index("--plot") + 1]))
