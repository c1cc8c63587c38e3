"""Success of the state probe against the number of demonstrations (issue 13, `run_scale.sh`): table and PNG.

    python results/vla_learning/rope_state_probe/plot_scale.py [DIR]   # DIR: this folder (default)

Reads `scale/d<N>_s<seed>/summary.json` and part 6's `oracle_bce/s<seed>/summary.json` (160 demonstrations),
and (on the plot, for reference) pi_base from pixels with the committed recipe (`PIXEL_RUNS`, 50 starts each);
prints one row per demonstration count (successes per fit, mean +- sd over fits, pooled rate and its Wilson
95 % interval, trials that never move the rope) and writes `scale.png`; then the training-budget rows at 640
demonstrations (`budget/d640_steps<k>_s<seed>/`, with part 7's 20,000-step fits).
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

from topovla_ms.tables import Cell

STALL = 0.02
"""A trial whose rope tip never gets this much (m) closer to the goal never moved the rope."""


PIXEL_RUNS = ("rope_cpu40", "rope_gripper_head/flow", "rope_d160")
"""pi_base from pixels (configs/vla/cpu.yaml, 3,000 steps) on Rope oracle demonstrations: `../<run>/curve.json`."""


def pixel_points() -> list[tuple[int, int, int]]:
    """(demonstrations, successes, trials) of each `PIXEL_RUNS` run committed beside this folder."""
    out = []
    for run in PIXEL_RUNS:
        f = Path(__file__).parent.parent / run / "curve.json"
        if f.is_file():
            d = json.loads(f.read_text())
            last = d["points"][-1]
            out.append((int(d["meta"]["demonstrations"]), int(last["successes"]), int(last["trials"])))
    return out


def load_fit(summary: Path) -> dict:
    """A fit's summary, with `stalls`: its trials that never move the rope (from `trials.jsonl`)."""
    try:
        row = json.loads(summary.read_text())
        trials = [json.loads(t) for t in (summary.parent / "trials.jsonl").read_text().splitlines() if t.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{summary.parent}: unreadable fit ({e}); rerun it with run_scale.sh") from e
    if len(trials) != row.get("trials"):
        raise SystemExit(f"{summary.parent}: {len(trials)} rows in trials.jsonl, summary.json says {row.get('trials')}")
    row["stalls"] = sum(t["tip_start"] - t["tip_min"] < STALL for t in trials)
    return row


def runs(root: Path) -> dict[int, list[dict]]:
    """{requested demonstration count: [summary of each fit seed]}"""
    out: dict[int, list[dict]] = {}
    for f in sorted(root.glob("scale/d*_s*/summary.json")):
        n = int(re.match(r"d(\d+)_s\d+", f.parent.name).group(1))
        out.setdefault(n, []).append(load_fit(f))
    bce160 = [load_fit(f) for f in sorted(root.glob("oracle_bce/s*/summary.json"))]
    if bce160:
        out.setdefault(160, []).extend(bce160)
    return dict(sorted(out.items()))


def main() -> None:
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent
    table = runs(root)
    if not table:
        raise SystemExit(f"no scale/d*_s*/summary.json under {root}: run run_scale.sh first")
    print(
        "| demonstrations (successful / frames) | fits | successes (30 each) | mean +- sd | pooled [95 % CI] "
        "| trials that never move the rope |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    xs, means, sds, lo, hi = [], [], [], [], []
    for n, rows in table.items():
        cell = Cell([(r["successes"], r["trials"]) for r in rows])
        m, sd = cell.mean(), cell.spread()
        sd = 0.0 if math.isnan(sd) else sd  # one fit: no spread
        k, t, (a, b) = cell.pooled()
        xs.append(n), means.append(m), sds.append(sd), lo.append(a), hi.append(b)
        print(
            f"| {n} ({rows[0]['demonstrations']} / {rows[0]['frames']:,}) | {len(rows)} | "
            f"{', '.join(str(r['successes']) for r in rows)} | {100 * m:.0f} +- {100 * sd:.0f} % | "
            f"{k}/{t} = {100 * k / t:.0f} % [{100 * a:.0f}, {100 * b:.0f}] | "
            f"{', '.join(str(r['stalls']) for r in rows)} |"
        )
    budget: dict[int, list[dict]] = {}  # every fit at 640 demonstrations, by its training steps
    for r in table.get(640, []) + [load_fit(f) for f in sorted(root.glob("budget/d640_steps*_s*/summary.json"))]:
        budget.setdefault(int(r["steps"]), []).append(r)
    if len(budget) > 1:
        print("\n| steps of batch 256 (samples), 640 demonstrations | fits | successes (30 each) | pooled |")
        print("| --- | --- | --- | --- |")
        for steps, rows in sorted(budget.items()):
            k, t, _ = Cell([(r["successes"], r["trials"]) for r in rows]).pooled()
            print(
                f"| {steps:,} ({256 * steps / 1e6:.2g} M) | {len(rows)} | "
                f"{', '.join(str(r['successes']) for r in rows)} | {k}/{t} = {100 * k / t:.0f} % |"
            )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    ax.fill_between(xs, [100 * v for v in lo], [100 * v for v in hi], alpha=0.2, label="pooled 95 % CI")
    m100, sd100 = [100 * v for v in means], [100 * v for v in sds]
    ax.errorbar(xs, m100, sd100, marker="o", capsize=3, label="mean +- sd over fits")
    pix = pixel_points()
    if pix:
        ax.scatter(
            [n for n, _, _ in pix], [100 * k / t for _, k, t in pix], marker="x", color="C3",
            label="pi_base from pixels (one run each, 50 starts)",
        )  # fmt: skip
    ax.axhline(50, color="k", ls="--", lw=0.8, label="issue 13 target (pixels)")
    ax.set_xscale("log", base=2)
    ax.set_xticks(xs, [str(x) for x in xs])
    ax.set_ylim(0, 100)
    ax.set_xlabel("oracle demonstrations")
    ax.set_ylabel("success, 30 validation starts (%)")
    ax.set_title("Rope Pulling, privileged-state BC (classified gripper)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(root / "scale.png")
    print(f"wrote {root / 'scale.png'}")


if __name__ == "__main__":
    main()
