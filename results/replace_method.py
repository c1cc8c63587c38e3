"""Replace some methods' trials in a committed run with a re-evaluation on the same trials.

Why: a change to how some methods are trained or evaluated (`ours-gt`'s prompt rule, ours' fine-tune)
should not cost rerunning every stage and method of a 30-90 minute pipeline run. The re-evaluation runs
the same preset's stages (their caches or a deterministic regeneration) and evaluates the changed
methods together with a *check* method whose checkpoints and evaluation did not change; the check
method's trials must equal the committed ones trial by trial (success, length, h^v at every update),
which shows the regenerated upstream checkpoints are the committed run's. Only then are the changed
methods' trials swapped in and results.json, trials.csv, report.md and success.png rewritten by the
library's own `write_report`.

    python results/replace_method.py --run results/box_pickup/seed0 \
        --eval <pipeline out>/evaluate --replace ours-gt --check ours-noprompt
    python results/replace_method.py --run results/box_pickup/seed0 --eval <out>/evaluate \
        --replace ours --replace ours-noprompt --replace ours-gt --check base
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from topovla_ms.report import TrialResult, load_trials, write_report

_META = ("split", "seed_kind", "first_seed", "last_seed", "n", "task", "mismatch_prob")


def _load(folder: Path) -> tuple[dict, list[TrialResult]]:
    """(the run's metadata, its trials); `load_trials` raises the clear error for a missing or corrupt file."""
    path = folder / "results.json"
    trials = load_trials(path)
    meta = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("summaries", "analysis", "trials")}
    return meta, trials


def _by_seed(trials: list[TrialResult], method: str) -> dict[int, TrialResult]:
    return {int(t.seed): t for t in trials if t.method == method}


def _outcome(t: TrialResult) -> tuple:
    return (t.success, t.mismatched_start, t.reached_h_star, t.length, tuple(u["hv"] for u in t.updates))


def replace_method(run: Path, new: Path, replace: str | list[str], check: list[str]) -> dict:
    """Swap `replace`'s trials of `run/results.json` for those of `new/results.json`; returns a summary."""
    names = [replace] if isinstance(replace, str) else list(replace)
    if not names or set(names) & set(check):
        raise ValueError(f"replace {names} must be non-empty and distinct from check {check}")
    if not check:
        raise ValueError("name at least one --check method: it shows the checkpoints are the committed run's")
    (old_meta, old), (new_meta, fresh) = _load(run), _load(new)
    for k in _META:
        if old_meta.get(k) != new_meta.get(k):
            raise ValueError(f"{k} differs: committed {old_meta.get(k)!r}, re-evaluation {new_meta.get(k)!r}")
    methods = [sorted({t.method for t in ts}) for ts in (old, fresh)]
    for name in names:
        if name not in methods[0] or name not in methods[1]:
            raise ValueError(f"{name!r} must be a method of both runs ({methods[0]} / {methods[1]})")
    for m in check:
        a, b = _by_seed(old, m), _by_seed(fresh, m)
        if not a or set(a) != set(b):
            raise ValueError(f"check method {m!r}: the runs hold different trials ({len(a)} / {len(b)})")
        diff = [s for s in sorted(a) if _outcome(a[s]) != _outcome(b[s])]
        if diff:
            raise ValueError(f"check method {m!r} differs on seeds {diff[:10]}: not the committed checkpoints")
    repl = {name: _by_seed(fresh, name) for name in names}
    summary = {"run": str(run), "checked": check}
    for name in names:
        before = _by_seed(old, name)
        if set(repl[name]) != set(before):
            raise ValueError(f"{name!r}: the re-evaluation holds other seeds than the committed run")
        summary[name] = {
            "success_before": sum(t.success for t in before.values()),
            "success_after": sum(t.success for t in repl[name].values()),
        }
    trials = [repl[t.method][int(t.seed)] if t.method in repl else t for t in old]
    write_report(trials, run, meta=old_meta)
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="committed run folder (results.json)")
    p.add_argument("--eval", type=Path, required=True, help="re-evaluation folder (results.json)")
    p.add_argument("--replace", action="append", required=True, help="a method whose trials are replaced")
    p.add_argument("--check", action="append", default=[], help="a method that must match trial by trial")
    a = p.parse_args(argv)
    try:
        print(json.dumps(replace_method(a.run, a.eval, a.replace, a.check)))
    except (FileNotFoundError, ValueError) as e:  # nothing is written before every check has passed
        print(f"replace_method: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
