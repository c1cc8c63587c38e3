import json

import pytest

from topovla_ms.stages import Stage, run_stages


def _make(calls, fail_on=None):
    def collect(section, inputs, out):
        calls.append("collect")
        (out / "data.txt").write_text(str(section["episodes"]))
        return {"episodes": section["episodes"]}

    def train(section, inputs, out):
        calls.append("train")
        if fail_on == "train":
            raise RuntimeError("boom")
        n = int((inputs["collect"] / "data.txt").read_text())
        (out / "model.txt").write_text(str(n * section["steps"]))

    return collect, train


def _stages(calls, episodes=3, steps=10, fail_on=None):
    collect, train = _make(calls, fail_on)
    return [
        Stage("collect", collect, {"episodes": episodes}),
        Stage("train", train, {"steps": steps}, deps=["collect"]),
    ]


def test_caching_skips_done_stages_and_config_change_reruns_downstream(tmp_path):
    calls = []
    run_stages(_stages(calls), tmp_path, log=lambda m: None)
    assert calls == ["collect", "train"]
    assert (tmp_path / "train" / "model.txt").read_text() == "30"
    run_stages(_stages(calls), tmp_path, log=lambda m: None)
    assert calls == ["collect", "train"]  # all cached
    run_stages(_stages(calls, steps=20), tmp_path, log=lambda m: None)
    assert calls == ["collect", "train", "train"]  # only the changed stage
    run_stages(_stages(calls, episodes=4, steps=20), tmp_path, log=lambda m: None)
    assert calls[-2:] == ["collect", "train"]  # upstream change re-runs downstream
    assert (tmp_path / "train" / "model.txt").read_text() == "80"
    marker = json.loads((tmp_path / "train" / "_stage.json").read_text())
    assert marker["status"] == "done" and "collect" in marker["deps"]


def test_crash_leaves_no_done_marker_and_rerun_completes(tmp_path):
    calls = []
    with pytest.raises(RuntimeError, match="boom"):
        run_stages(_stages(calls, fail_on="train"), tmp_path, log=lambda m: None)
    assert not (tmp_path / "train").exists() and (tmp_path / "train.partial").exists()
    run_stages(_stages(calls), tmp_path, log=lambda m: None)
    assert calls == ["collect", "train", "train"]
    assert (tmp_path / "train" / "model.txt").exists() and not (tmp_path / "train.partial").exists()


def test_only_and_force_and_bad_names(tmp_path):
    calls = []
    with pytest.raises(RuntimeError, match="collect"):
        run_stages(_stages(calls), tmp_path, only=["train"], log=lambda m: None)
    run_stages(_stages(calls), tmp_path, only=["collect"], log=lambda m: None)
    run_stages(_stages(calls), tmp_path, only=["train"], log=lambda m: None)
    run_stages(_stages(calls), tmp_path, force=["collect"], log=lambda m: None)
    assert calls == ["collect", "train", "collect", "train"]
    with pytest.raises(ValueError, match="unknown stage"):
        run_stages(_stages(calls), tmp_path, only=["nope"], log=lambda m: None)


def _first(section, inputs, out):
    (out / "v.txt").write_text("a")


def _meet(section, inputs, out):
    """Announce this stage started, then wait for the sibling stage to start too: only concurrent runs meet."""
    import time as _t

    rendezvous = inputs["a"].parent / "rendezvous"
    rendezvous.mkdir(exist_ok=True)
    (rendezvous / section["me"]).touch()
    deadline = _t.time() + 30
    while not (rendezvous / section["other"]).exists() and _t.time() < deadline:
        _t.sleep(0.05)
    met = (rendezvous / section["other"]).exists()
    (out / "v.txt").write_text("b" + (inputs["a"] / "v.txt").read_text())
    return {"met": met}


def test_parallel_jobs_run_independent_stages_concurrently(tmp_path):
    stages = [
        Stage("a", _first, {}),
        Stage("b1", _meet, {"me": "b1", "other": "b2"}, deps=["a"]),
        Stage("b2", _meet, {"me": "b2", "other": "b1"}, deps=["a"]),
    ]
    outs = run_stages(stages, tmp_path, jobs=2, log=lambda m: None)
    assert [o.name for o in outs] == ["a", "b1", "b2"]
    assert (tmp_path / "b1" / "v.txt").read_text() == "ba" and (tmp_path / "b2" / "v.txt").read_text() == "ba"
    assert outs[1].summary["met"] and outs[2].summary["met"]
    assert all(o.skipped for o in run_stages(stages, tmp_path, jobs=2, log=lambda m: None))


def _fails(section, inputs, out):
    raise RuntimeError("stage failed on purpose")


def _slowish(section, inputs, out):
    import time as _t

    _t.sleep(1.0)
    (out / "v.txt").write_text("ok")


def test_a_failing_parallel_stage_lets_its_sibling_finish_and_be_saved(tmp_path):
    stages = [Stage("a", _first, {}), Stage("bad", _fails, {}, deps=["a"]), Stage("good", _slowish, {}, deps=["a"])]
    with pytest.raises(RuntimeError, match="on purpose"):
        run_stages(stages, tmp_path, jobs=2, log=lambda m: None)
    assert (tmp_path / "good" / "v.txt").read_text() == "ok"  # the sibling's work is kept
    assert not (tmp_path / "bad").exists()
