"""Evaluation results -> numbers people read: confidence intervals, the paper's tables, a bar plot.

Kept free of the simulator so that reports can be rebuilt from saved `results.json` files alone.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

METHOD_LABELS = {
    "base": "Base policy",
    "peek": "PEEK (D_nominal)",
    "peek-train": "PEEK (D_train)",
    "ours": "Ours",
    "ours-noprompt": "Ours' VLA, no prompts",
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
    h_star: int | None = None  # the task's target signature
    # one dict per policy update: step, hv (simulator), hv_valid, hv_pred (None: no h^v call), kind (prompt
    # kind drawn, None: the method draws none of ours), waypoint_error_px (None: no reference / no prompt)
    updates: list = field(default_factory=list)


# trials.csv columns holding the per-update log, space-separated per update ("-" where not applicable)
UPDATE_COLUMNS = {
    "update_steps": "step",
    "hv_true": "hv",
    "hv_valid": "hv_valid",
    "hv_pred": "hv_pred",
    "prompt_kind": "kind",
    "waypoint_error_px": "waypoint_error_px",
}


def _seq(updates: Sequence[dict], key: str) -> str:
    def f(v):
        if v is None:
            return "-"
        if isinstance(v, bool):
            return str(int(v))
        return f"{v:g}" if isinstance(v, float) else str(v)

    return " ".join(f(u.get(key)) for u in updates)


def parse_seq(text: str) -> list[float | None]:
    """A trials.csv per-update column back to values (None for '-')."""
    return [None if v == "-" else float(v) for v in (text or "").split()]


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


def _wrong(u: dict) -> bool:
    return u.get("hv_pred") is not None and bool(u.get("hv_valid", True)) and u["hv_pred"] != u["hv"]


def update_analysis(trials: Sequence[TrialResult], h_star: int | None = None) -> dict:
    """From the per-update logs, per method with h^v calls: does the VLM's accuracy track success, and does
    the loop recover after a wrong h^v call?

    - `accuracy_vs_success`: per-trial h^v accuracy, mean over successful vs failed trials, and success over
      trials whose every call was right vs trials with at least one wrong call (Wilson CIs).
    - `recovery`: wrong calls (valid label, prediction != simulator's h^v) split into misses (true h^v != h*,
      predicted h*: no correction drawn when one was due) and false alarms (true h^v == h*, predicted != h*);
      `next_call_right`: share of wrong calls whose next update's call is right; `trials_with_wrong_call`
      and their task success; `mismatched_wrong_then_h_star`: of mismatched starts with a wrong call, how
      many still reached h*.
    - `waypoint_error_px`: mean / median over the updates with a reference prompt.
    `h_star`: the task's h* (default: each trial's `h_star`; trials without one: the most frequent
    valid h^v at the first update of nominal starts, else 0).
    """
    out: dict = {}
    by_method: dict[str, list[TrialResult]] = {}
    for t in trials:
        by_method.setdefault(t.method, []).append(t)
    for method, ts in by_method.items():
        called = [t for t in ts if any(u.get("hv_pred") is not None for u in t.updates)]
        if not called:
            continue
        hs = h_star
        if hs is None:
            known = {t.h_star for t in ts if t.h_star is not None}
            firsts = [
                t.updates[0]["hv"]
                for t in ts
                if t.updates and not t.mismatched_start and t.updates[0].get("hv") is not None
            ]
            hs = known.pop() if len(known) == 1 else (max(set(firsts), key=firsts.count) if firsts else 0)
        acc = []
        for t in called:
            scored = [u for u in t.updates if u.get("hv_pred") is not None and u.get("hv_valid", True)]
            acc.append(sum(u["hv_pred"] == u["hv"] for u in scored) / len(scored) if scored else float("nan"))
        succ = [a for a, t in zip(acc, called) if t.success and a == a]
        fail = [a for a, t in zip(acc, called) if not t.success and a == a]
        clean = [t for t, a in zip(called, acc) if a == 1.0]
        wrong_trials = [t for t in called if any(_wrong(u) for u in t.updates)]
        misses = alarms = next_right = with_next = 0
        for t in called:
            for j, u in enumerate(t.updates):
                if not _wrong(u):
                    continue
                if u["hv"] != hs:
                    misses += 1
                else:
                    alarms += 1
                if j + 1 < len(t.updates) and t.updates[j + 1].get("hv_pred") is not None:
                    with_next += 1
                    nxt = t.updates[j + 1]
                    next_right += int(nxt["hv_pred"] == nxt["hv"])
        mm_wrong = [t for t in wrong_trials if t.mismatched_start]
        errs = [u["waypoint_error_px"] for t in ts for u in t.updates if u.get("waypoint_error_px") is not None]
        errs.sort()
        out[method] = {
            "h_star": hs,
            "accuracy_vs_success": {
                "mean_accuracy_successful": sum(succ) / len(succ) if succ else float("nan"),
                "mean_accuracy_failed": sum(fail) / len(fail) if fail else float("nan"),
                "successful_trials": len(succ),
                "failed_trials": len(fail),
                "success_all_calls_right": _rate(sum(t.success for t in clean), len(clean)),
                "success_some_call_wrong": _rate(sum(t.success for t in wrong_trials), len(wrong_trials)),
            },
            "recovery": {
                "wrong_calls": misses + alarms,
                "misses": misses,
                "false_alarms": alarms,
                "next_call_right": _rate(next_right, with_next),
                "trials_with_wrong_call": len(wrong_trials),
                "mismatched_wrong_then_h_star": _rate(sum(t.reached_h_star for t in mm_wrong), len(mm_wrong)),
            },
            "waypoint_error_px": {
                "n": len(errs),
                "mean": sum(errs) / len(errs) if errs else None,
                "median": errs[len(errs) // 2] if errs else None,
            },
        }
    return out


def _rate(k: int, n: int) -> dict:
    return {"k": int(k), "n": int(n), "rate": k / n if n else float("nan"), "ci95": list(wilson_interval(k, n))}


def _r(r: dict) -> str:
    return (
        "-"
        if not r["n"]
        else f"{100 * r['rate']:.0f} [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}] ({r['k']}/{r['n']})"
    )


def analysis_markdown(analysis: dict) -> str:
    """The two questions the per-update logs answer, one row per method with h^v calls."""
    if not analysis:
        return ""
    f = lambda x: "-" if x is None or x != x else f"{100 * x:.0f}"
    lines = [
        "",
        "**Does the VLM's h^v accuracy track success?** (per-trial accuracy over its valid calls)",
        "",
        "| Method | mean accuracy, successful trials | mean accuracy, failed trials | success, all calls right "
        "| success, some call wrong |",
        "|---|---|---|---|---|",
    ]
    for m, a in analysis.items():
        v = a["accuracy_vs_success"]
        lines.append(
            f"| {METHOD_LABELS.get(m, m)} | {f(v['mean_accuracy_successful'])} ({v['successful_trials']}) | "
            f"{f(v['mean_accuracy_failed'])} ({v['failed_trials']}) | {_r(v['success_all_calls_right'])} | "
            f"{_r(v['success_some_call_wrong'])} |"
        )
    lines += [
        "",
        "**Does the loop recover after a wrong h^v call?**",
        "",
        "| Method | wrong calls (misses / false alarms) | next call right | trials with a wrong call "
        "| mismatched starts with a wrong call that reached h* | waypoint error px (mean / median, n) |",
        "|---|---|---|---|---|---|",
    ]
    for m, a in analysis.items():
        r, w = a["recovery"], a["waypoint_error_px"]
        wp = "-" if not w["n"] else f"{w['mean']:.1f} / {w['median']:.1f} ({w['n']})"
        lines.append(
            f"| {METHOD_LABELS.get(m, m)} | {r['wrong_calls']} ({r['misses']} / {r['false_alarms']}) | "
            f"{_r(r['next_call_right'])} | {r['trials_with_wrong_call']} | "
            f"{_r(r['mismatched_wrong_then_h_star'])} | {wp} |"
        )
    lines += [
        "",
        "A miss: h^v != h* but h* predicted (no correction drawn); a false alarm: h^v = h* but a "
        "correction drawn. Waypoint error: against the oracle's next-subgoal arrow where a correction was due.",
    ]
    return "\n".join(lines) + "\n"


def _pct(x: float, ci: tuple[float, float] | None = None) -> str:
    if x != x:  # nan
        return "-"
    if ci is None:
        return f"{100 * x:.0f}"
    return f"{100 * x:.0f} [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def split_line(meta: dict | None) -> str:
    if not meta or "split" not in meta:
        return ""
    return f"Split: **{meta['split']}** (evaluation seeds {meta['first_seed']}..{meta['last_seed']})."


def markdown_tables(summaries: Sequence[MethodSummary], meta: dict | None = None) -> str:
    """The paper's Table I layout (task success), the VLM's closed-loop h^v accuracy, and task and
    h^v-correction success on mismatched starts (a table of ours: the paper's Table III is its hardware
    experiment), with 95% Wilson intervals in brackets. `meta` (the split record) is stated under Table I."""
    lines = ["**Table I. Task success (%) in simulation, 95% CI**", ""]
    if split_line(meta):
        lines += [split_line(meta), ""]
    lines += ["| Task | Method | Success | Trials |", "|---|---|---|---|"]
    for m in summaries:
        lines.append(
            f"| {TASK_LABELS.get(m.task, m.task)} | {METHOD_LABELS.get(m.method, m.method)} | "
            f"{_pct(m.success_rate, m.success_ci)} | {m.trials} |"
        )
    lines += [
        "",
        "**Closed-loop VLM h^v accuracy (%) over all calls** (Table II proper: `topovla eval-vlm`)",
        "",
        "| Task | Method | h^v accuracy |",
        "|---|---|---|",
    ]
    for m in summaries:
        if m.hv_accuracy == m.hv_accuracy:
            lines.append(
                f"| {TASK_LABELS.get(m.task, m.task)} | {METHOD_LABELS.get(m.method, m.method)} | "
                f"{_pct(m.hv_accuracy)} |"
            )
    lines += [
        "",
        "**Mismatched starts: task success and h^v-correction success (%), 95% CI**",
        "",
        "| Task | Method | Success (mismatched) | h^v-correction success | Mismatched trials |",
        "|---|---|---|---|---|",
    ]
    for m in summaries:
        lines.append(
            f"| {TASK_LABELS.get(m.task, m.task)} | {METHOD_LABELS.get(m.method, m.method)} | "
            f"{_pct(m.mismatched_success_rate, m.mismatched_success_ci)} | "
            f"{_pct(m.correction_rate, m.correction_ci)} | {m.mismatched_trials} |"
        )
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
        for off, key, ci_key, label in (
            (-0.2, "success_rate", "success_ci", "task success"),
            (0.2, "correction_rate", "correction_ci", "h^v correction"),
        ):
            vals = [getattr(m, key) for m in ms]
            cis = [getattr(m, ci_key) for m in ms]
            vals_ = [0.0 if v != v else 100 * v for v in vals]
            err = [
                [0.0 if v != v else 100 * (v - c[0]) for v, c in zip(vals, cis)],
                [0.0 if v != v else 100 * (c[1] - v) for v, c in zip(vals, cis)],
            ]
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


def write_report(trials: Iterable[TrialResult], out_dir: str | Path, meta: dict | None = None) -> dict[str, Path]:
    """Write results.json, trials.csv, report.md and success.png into `out_dir`. `meta` (the split record
    of `topovla_ms.splits.describe`, plus anything else) goes into results.json and the report."""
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
    analysis = update_analysis(trials)
    meta = dict(meta or {})
    tmp.write_text(
        json.dumps(
            _json_safe(
                {
                    **meta,
                    "summaries": [asdict(s) for s in summaries],
                    "analysis": analysis,
                    "trials": [asdict(t) for t in trials],
                }
            ),
            indent=2,
            allow_nan=False,
        )
    )
    tmp.replace(paths["json"])
    with open(paths["csv"], "w", newline="") as f:
        fields = [k for k in (asdict(trials[0]) if trials else {"method": 0}) if k != "updates"]
        w = csv.DictWriter(f, fieldnames=["split", *fields, *UPDATE_COLUMNS])
        w.writeheader()
        for t in trials:
            row = {k: v for k, v in asdict(t).items() if k != "updates"}
            row.update({col: _seq(t.updates, key) for col, key in UPDATE_COLUMNS.items()})
            w.writerow({"split": meta.get("split", ""), **row})
    paths["markdown"].write_text(markdown_tables(summaries, meta) + analysis_markdown(analysis))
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
