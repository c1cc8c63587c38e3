"""Evaluation results -> numbers people read: confidence intervals, the paper's tables, a bar plot.

Kept free of the simulator so that reports can be rebuilt from saved `results.json` files alone.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

METHOD_LABELS = {
    "base": "Base policy",
    "peek": "PEEK",
    "ours": "Ours",
    "ours-gt": "Ours (GT h^v + waypoints)",
    "oracle": "Oracle",
}
TASK_LABELS = {"rope_pulling": "Rope Pulling", "cable_threading": "Cable Threading", "box_pickup": "Box Pickup"}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval: well-behaved at 0% / 100% and for the small trial counts we run."""
    if n <= 0:
        return (float("nan"), float("nan"))
    if successes < 0 or successes > n:
        raise ValueError(f"successes={successes} outside [0, {n}]")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class TrialResult:
    """One closed-loop episode."""

    method: str
    task: str
    seed: int
    success: bool
    mismatched_start: bool  # h^v_0 != h*
    reached_h_star: bool  # the episode ever had h^v == h*
    length: int  # env steps
    hv_predictions: int = 0  # VLM h^v calls made
    hv_correct_predictions: int = 0  # of those, equal to the simulator's h^v
    video: str | None = None


@dataclass
class MethodSummary:
    method: str
    task: str
    trials: int
    success_rate: float
    success_ci: tuple[float, float]
    mismatched_trials: int
    correction_rate: float  # reached h* among mismatched starts
    correction_ci: tuple[float, float]
    mismatched_success_rate: float
    mismatched_success_ci: tuple[float, float]
    hv_accuracy: float  # VLM signature accuracy over all its calls (nan when the method has no VLM)
    mean_length: float
    extra: dict = field(default_factory=dict)


def summarize(trials: Sequence[TrialResult]) -> list[MethodSummary]:
    """Group trials by (task, method) and compute rates with Wilson intervals."""
    groups: dict[tuple[str, str], list[TrialResult]] = {}
    for t in trials:
        groups.setdefault((t.task, t.method), []).append(t)
    out = []
    for (task, method), ts in groups.items():
        n = len(ts)
        s = sum(t.success for t in ts)
        mm = [t for t in ts if t.mismatched_start]
        c = sum(t.reached_h_star for t in mm)
        ms = sum(t.success for t in mm)
        calls = sum(t.hv_predictions for t in ts)
        hits = sum(t.hv_correct_predictions for t in ts)
        out.append(
            MethodSummary(
                method=method,
                task=task,
                trials=n,
                success_rate=s / n,
                success_ci=wilson_interval(s, n),
                mismatched_trials=len(mm),
                correction_rate=c / len(mm) if mm else float("nan"),
                correction_ci=wilson_interval(c, len(mm)),
                mismatched_success_rate=ms / len(mm) if mm else float("nan"),
                mismatched_success_ci=wilson_interval(ms, len(mm)),
                hv_accuracy=hits / calls if calls else float("nan"),
                mean_length=sum(t.length for t in ts) / n,
            )
        )
    order = list(METHOD_LABELS)
    out.sort(key=lambda m: (m.task, order.index(m.method) if m.method in order else len(order)))
    return out


def _pct(x: float, ci: tuple[float, float] | None = None) -> str:
    if x != x:  # nan
        return "-"
    if ci is None:
        return f"{100 * x:.0f}"
    return f"{100 * x:.0f} [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def markdown_tables(summaries: Sequence[MethodSummary]) -> str:
    """The paper's Table I (task success), Table II (VLM h^v accuracy) and Table III layout (success and
    h^v-correction success), with 95% Wilson intervals in brackets."""
    lines = ["**Table I. Task success (%) in simulation, 95% CI**", "", "| Task | Method | Success | Trials |",
             "|---|---|---|---|"]
    for m in summaries:
        lines.append(f"| {TASK_LABELS.get(m.task, m.task)} | {METHOD_LABELS.get(m.method, m.method)} | "
                     f"{_pct(m.success_rate, m.success_ci)} | {m.trials} |")
    lines += ["", "**Table II. VLM h^v accuracy (%) over all calls in closed loop**", "",
              "| Task | Method | h^v accuracy |", "|---|---|---|"]
    for m in summaries:
        if m.hv_accuracy == m.hv_accuracy:
            lines.append(f"| {TASK_LABELS.get(m.task, m.task)} | {METHOD_LABELS.get(m.method, m.method)} | "
                         f"{_pct(m.hv_accuracy)} |")
    lines += ["", "**Table III. Mismatched starts: task success and h^v-correction success (%), 95% CI**", "",
              "| Task | Method | Success (mismatched) | h^v-correction success | Mismatched trials |",
              "|---|---|---|---|---|"]
    for m in summaries:
        lines.append(f"| {TASK_LABELS.get(m.task, m.task)} | {METHOD_LABELS.get(m.method, m.method)} | "
                     f"{_pct(m.mismatched_success_rate, m.mismatched_success_ci)} | "
                     f"{_pct(m.correction_rate, m.correction_ci)} | {m.mismatched_trials} |")
    return "\n".join(lines) + "\n"


def bar_plot(summaries: Sequence[MethodSummary], path: str | Path) -> Path:
    """Success and correction rates per method with CI error bars, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({m.task for m in summaries})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        ms = [m for m in summaries if m.task == task]
        xs = range(len(ms))
        for off, key, ci_key, label in ((-0.2, "success_rate", "success_ci", "task success"),
                                        (0.2, "correction_rate", "correction_ci", "h^v correction")):
            vals = [getattr(m, key) for m in ms]
            cis = [getattr(m, ci_key) for m in ms]
            vals_ = [0.0 if v != v else 100 * v for v in vals]
            err = [[0.0 if v != v else 100 * (v - c[0]) for v, c in zip(vals, cis)],
                   [0.0 if v != v else 100 * (c[1] - v) for v, c in zip(vals, cis)]]
            ax.bar([x + off for x in xs], vals_, width=0.4, yerr=err, capsize=3, label=label)
        ax.set_xticks(list(xs), [METHOD_LABELS.get(m.method, m.method) for m in ms], rotation=15)
        ax.set_ylim(0, 105)
        ax.set_ylabel("%")
        ax.set_title(TASK_LABELS.get(task, task))
    axes[0][0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _json_safe(x):
    """NaN / inf (e.g. a rate over no mismatched trial) -> null: bare NaN is not JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def write_report(trials: Iterable[TrialResult], out_dir: str | Path) -> dict[str, Path]:
    """Write results.json, trials.csv, report.md and success.png into `out_dir`."""
    trials = list(trials)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summaries = summarize(trials)
    paths = {
        "json": out / "results.json",
        "csv": out / "trials.csv",
        "markdown": out / "report.md",
        "plot": out / "success.png",
    }
    tmp = paths["json"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_json_safe({"summaries": [asdict(s) for s in summaries],
                                          "trials": [asdict(t) for t in trials]}), indent=2, allow_nan=False))
    tmp.replace(paths["json"])
    with open(paths["csv"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(asdict(trials[0]).keys()) if trials else ["method"])
        w.writeheader()
        for t in trials:
            w.writerow(asdict(t))
    paths["markdown"].write_text(markdown_tables(summaries))
    if summaries:
        bar_plot(summaries, paths["plot"])
    return paths


def load_trials(path: str | Path) -> list[TrialResult]:
    """Read trials back from a results.json written by `write_report`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no results file at {path}")
    try:
        data = json.loads(path.read_text())
        return [TrialResult(**t) for t in data["trials"]]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a results file written by topovla: {e}") from e
