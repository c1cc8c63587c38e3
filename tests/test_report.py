import json

import pytest

from topovla_ms.report import TrialResult, load_trials, markdown_tables, summarize, wilson_interval, write_report


def test_wilson_interval_brackets_rate_and_handles_extremes():
    lo, hi = wilson_interval(8, 10)
    assert lo < 0.8 < hi and 0.0 <= lo and hi <= 1.0
    lo0, hi0 = wilson_interval(0, 10)
    assert lo0 == 0.0 and 0.0 < hi0 < 0.35
    lo1, hi1 = wilson_interval(10, 10)
    assert hi1 == 1.0 and 0.65 < lo1 < 1.0
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def _trials():
    ts = []
    for seed in range(10):
        mm = seed % 2 == 0
        ts.append(
            TrialResult(
                "base", "box_pickup", seed, success=not mm, mismatched_start=mm, reached_h_star=not mm, length=100
            )
        )
        ts.append(
            TrialResult(
                "ours",
                "box_pickup",
                seed,
                success=seed != 0,
                mismatched_start=mm,
                reached_h_star=True,
                length=120,
                hv_predictions=10,
                hv_correct_predictions=9,
            )
        )
    return ts


def test_summaries_and_tables(tmp_path):
    s = {m.method: m for m in summarize(_trials())}
    assert s["base"].success_rate == 0.5 and s["base"].correction_rate == 0.0
    assert s["ours"].success_rate == 0.9 and s["ours"].mismatched_success_rate == 0.8
    assert s["ours"].hv_accuracy == 0.9 and s["base"].hv_accuracy != s["base"].hv_accuracy
    md = markdown_tables(list(s.values()))
    assert "Table I" in md and "Box Pickup" in md and "| Ours | 90 [" in md
    paths = write_report(_trials(), tmp_path)
    assert all(p.exists() for p in paths.values())
    back = load_trials(paths["json"])
    assert back == _trials()
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_trials(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError):
        load_trials(tmp_path / "missing.json")
    assert json.loads(paths["json"].read_text())["summaries"][0]["task"] == "box_pickup"


def test_replace_method_swaps_one_method_after_an_identity_check(tmp_path):
    """results/replace_method.py: the replaced method's trials come from the re-evaluation, every other
    method's stay; a check method that differs in any trial, or other seeds / splits, refuse the swap."""
    import importlib.util
    from dataclasses import replace
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "results" / "replace_method.py"
    spec = importlib.util.spec_from_file_location("replace_method", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    meta = dict(split="test", first_seed=0, last_seed=9, n=10, task="box_pickup", mismatch_prob=0.5)
    old = _trials()
    write_report(old, tmp_path / "run", meta=meta)
    rerun = [replace(t, success=True, length=90) if t.method == "ours" else t for t in old]
    write_report(rerun, tmp_path / "new", meta=meta)
    out = mod.replace_method(tmp_path / "run", tmp_path / "new", ["ours"], ["base"])
    assert (out["ours"]["success_before"], out["ours"]["success_after"]) == (9, 10)
    got = {(t.method, t.seed): t for t in load_trials(tmp_path / "run" / "results.json")}
    assert all(got[("ours", s)].length == 90 for s in range(10))
    assert [got[("base", s)] for s in range(10)] == [t for t in old if t.method == "base"]

    moved = [replace(t, length=101) if (t.method, t.seed) == ("base", 3) else t for t in rerun]
    write_report(moved, tmp_path / "moved", meta=meta)
    with pytest.raises(ValueError, match=r"check method 'base' differs on seeds \[3\]"):
        mod.replace_method(tmp_path / "run", tmp_path / "moved", "ours", ["base"])
    write_report(rerun, tmp_path / "val", meta={**meta, "split": "val"})
    with pytest.raises(ValueError, match="split differs"):
        mod.replace_method(tmp_path / "run", tmp_path / "val", "ours", ["base"])
    with pytest.raises(ValueError, match="--check"):
        mod.replace_method(tmp_path / "run", tmp_path / "new", "ours", [])
    with pytest.raises(ValueError, match="distinct"):
        mod.replace_method(tmp_path / "run", tmp_path / "new", ["ours", "base"], ["base"])
