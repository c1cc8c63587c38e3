"""Closed-loop evaluator: every method's rollout loop on real envs, seeding, the crash-safe trial log,
report files, ground-truth prompts and clear errors. Tiny random native checkpoints, short episodes."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict

import pytest
import torch
from _learner_synthetic import save_random_vla

from topovla_ms import evaluate as ev
from topovla_ms.evaluate import EvalConfig, MethodSpec, evaluate
from topovla_ms.learners.vla.processor import Processor
from topovla_ms.learners.vlm.configuration_native import (
    NativePeekVLMConfig,
    NativeVLMConfig,
)
from topovla_ms.learners.vlm.modeling_native import NativePeekVLM, NativeVLM
from topovla_ms.prompts import PromptKind
from topovla_ms.report import load_trials

IMAGE = 32  # camera and model resolution: rendering and inference stay cheap


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    """Randomly initialised native VLA and VLM, saved through the learners' own save path."""
    from topovla_ms.tasks import TopoBoxPickupEnv

    root = tmp_path_factory.mktemp("ckpts")
    save_random_vla(root / "vla", IMAGE)
    instructions = [TopoBoxPickupEnv.instruction]
    vlm = NativeVLM(
        NativeVLMConfig(
            image_size=IMAGE, encoder_channels=(16, 32), dim=32, heads=2, depth=1, waypoint_depth=1, max_waypoints=4
        )
    )
    vlm.save_pretrained(root / "vlm")
    Processor(IMAGE, instructions).save_pretrained(root / "vlm")
    peek = NativePeekVLM(
        NativePeekVLMConfig(image_size=IMAGE, encoder_channels=(16, 32), dim=32, heads=2, depth=1, waypoint_depth=1)
    )
    peek.save_pretrained(root / "peek_vlm")
    Processor(IMAGE, instructions).save_pretrained(root / "peek_vlm")
    return {"vla": str(root / "vla"), "vlm": str(root / "vlm"), "peek_vlm": str(root / "peek_vlm")}


def small(**kw) -> EvalConfig:
    base = {"task": "box_pickup", "trials": 2, "seed": 7, "max_steps": 20, "image_size": IMAGE, "videos": 0}
    base.update(kw)
    return EvalConfig(**base)


def without_video(trials):
    return [{k: v for k, v in asdict(t).items() if k != "video"} for t in trials]


@pytest.mark.sim
def test_methods_run_seeded_and_write_reports(ckpts, tmp_path):
    names = ("base", "ours", "peek", "ours-gt", "oracle")
    methods = [
        MethodSpec("base", vla=ckpts["vla"]),
        MethodSpec("ours", vla=ckpts["vla"], vlm=ckpts["vlm"]),
        MethodSpec("peek", vla=ckpts["vla"], vlm=ckpts["peek_vlm"]),
        MethodSpec("ours-gt", vla=ckpts["vla"]),
        MethodSpec("oracle"),
    ]
    cfg = small(videos=1, gt_prompts={"num_candidates": 1, "rrt": {"time_limit_s": 1.0}})
    paths = evaluate(cfg, methods, tmp_path / "a", progress=False)
    trials = load_trials(paths["json"])
    assert [(t.method, t.seed) for t in trials] == [(m, s) for m in names for s in (7, 8)]
    for t in trials:
        assert t.task == "box_pickup" and 1 <= t.length <= 20
    # the same seeds give the same starts for every method; seed 8 starts mismatched (ours-gt plans there)
    starts = {m: [t.mismatched_start for t in trials if t.method == m] for m in names}
    assert all(s == [False, True] for s in starts.values()), starts
    ours = [t for t in trials if t.method == "ours"]
    assert all(t.hv_predictions == 2 for t in ours)  # 20 steps = 2 policy updates, labels valid at the start
    assert all(0 <= t.hv_correct_predictions <= t.hv_predictions for t in ours)
    assert all(t.hv_predictions == 0 for t in trials if t.method != "ours")
    logged = {
        (r["method"], r["seed"]): r for r in map(json.loads, (tmp_path / "a" / "trials.jsonl").read_text().splitlines())
    }
    for m in ("ours", "ours-gt"):
        assert all(sum(logged[m, s]["prompts"][k] for k in ("none", "correction", "continuation")) == 2 for s in (7, 8))
    assert logged["ours-gt", 7]["prompts"] == {
        "none": 2,
        "correction": 0,
        "continuation": 0,
        "plans": 0,
        "plan_failures": 0,
    }
    assert logged["ours-gt", 8]["prompts"]["none"] == 0 and logged["ours-gt", 8]["prompts"]["plans"] >= 1

    # report files exist and parse
    with open(paths["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10 and {r["method"] for r in rows} == set(names)
    md = paths["markdown"].read_text()
    assert "Table I" in md and "Mismatched starts" in md and "Oracle" in md
    assert "Split: **custom** (evaluation seeds 7..8)" in md  # seeds outside the val / test blocks
    assert paths["plot"].stat().st_size > 1000
    summary = json.loads(paths["json"].read_text())["summaries"]
    assert {s["method"]: s["trials"] for s in summary} == dict.fromkeys(names, 2)
    timing = json.loads((tmp_path / "a" / "eval_config.json").read_text())["seconds_per_trial"]
    assert timing["base"]["updates"] == 2 and timing["base"]["steps"] == 20 and timing["oracle"]["updates"] == 0

    # one video per method, of the first seed, with a frame per policy update (oracle: every 10 steps)
    import av

    videos = {t.method: t.video for t in trials if t.video}
    assert set(videos) == set(names) and all("seed7" in v for v in videos.values())
    assert videos["ours"] == "videos/ours_seed7.mp4"  # relative to the evaluation folder
    with av.open(str(tmp_path / "a" / videos["ours"])) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 2 and frames[0].shape == (IMAGE, IMAGE, 3)

    # a second run in a fresh folder reproduces the trials exactly (ours-gt left out: its planner has a
    # wall-clock limit, so under load it may find another path)
    again = load_trials(evaluate(cfg, methods[1:2], tmp_path / "b", progress=False)["json"])
    assert without_video(again) == without_video(trials[2:4])


@pytest.mark.sim
def test_noprompt_and_peek_train_rollouts_and_the_per_update_log(ckpts, tmp_path, monkeypatch):
    """ours-noprompt is ours' VLA on raw images (same checkpoint as base here: identical trials), peek-train is
    PEEK with other checkpoints (the same here: identical to peek); every update is logged."""
    methods = [
        MethodSpec("base", vla=ckpts["vla"]),
        MethodSpec("ours-noprompt", vla=ckpts["vla"]),
        MethodSpec("peek", vla=ckpts["vla"], vlm=ckpts["peek_vlm"]),
        MethodSpec("peek-train", vla=ckpts["vla"], vlm=ckpts["peek_vlm"]),
        MethodSpec("ours", vla=ckpts["vla"], vlm=ckpts["vlm"]),
    ]
    paths = evaluate(small(), methods, tmp_path / "a", progress=False)
    trials = {(t.method, t.seed): t for t in load_trials(paths["json"])}
    strip = lambda t: {k: v for k, v in asdict(t).items() if k not in ("method", "video", "updates")}
    for s in (7, 8):
        assert strip(trials["ours-noprompt", s]) == strip(trials["base", s])
        assert strip(trials["peek-train", s]) == strip(trials["peek", s])
        for m in ("base", "ours-noprompt", "peek", "peek-train", "ours"):
            ups = trials[m, s].updates
            assert [u["step"] for u in ups] == [0, 10]  # 20 steps, chunks of 10
            assert ups[0]["hv"] == int(s == 8) and ups[0]["hv_valid"]  # seed 8 starts mismatched (h^v = 1)
            if m != "ours":
                assert all(u["hv_pred"] is None and u["kind"] is None and u["waypoint_error_px"] is None for u in ups)
        ours = trials["ours", s].updates
        assert all(u["hv_pred"] in (-1, 0, 1, 2) and u["kind"] in (0, 1, 2) for u in ours)
        assert sum(u["hv_pred"] == u["hv"] for u in ours) == trials["ours", s].hv_correct_predictions
        for u in ours:  # a reference exists only where a correction is due (h^v != h* = 0) and a prompt was drawn
            if u["hv"] == 0 or u["kind"] == 0:
                assert u["waypoint_error_px"] is None
            else:
                assert u["waypoint_error_px"] >= 0.0
    data = json.loads(paths["json"].read_text())
    assert data["split"] == "custom" and data["first_seed"] == 7 and data["n"] == 2
    assert set(data["analysis"]) == {"ours"} and "recovery" in data["analysis"]["ours"]
    with open(paths["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert all(r["split"] == "custom" and len(r["hv_true"].split()) == 2 for r in rows)
    assert {r["hv_pred"] for r in rows if r["method"] == "base"} == {"- -"}
    md = paths["markdown"].read_text()
    assert "Does the VLM's h^v accuracy track success?" in md and "recover after a wrong h^v call" in md
    # the reference-prompt errors are read-only: without them ours' rollouts are the same
    monkeypatch.setattr(ev, "_reference_errors", lambda env, hv, h_star, wp, hw: [None] * len(wp))
    again = {t.seed: t for t in load_trials(evaluate(small(), methods[-1:], tmp_path / "b", progress=False)["json"])}
    for s in (7, 8):
        assert strip(again[s]) == strip(trials["ours", s])
        assert [{**u, "waypoint_error_px": None} for u in trials["ours", s].updates] == again[s].updates


@pytest.mark.sim
def test_trial_log_survives_a_crash_and_resume_runs_only_missing_trials(ckpts, tmp_path, monkeypatch):
    cfg = small(trials=3, max_steps=5)
    methods = [MethodSpec("oracle")]
    real = ev.rollout
    calls = []

    def crashing(env, method, seeds, **kw):
        calls.append(list(seeds))
        if seeds[0] == 9:
            raise RuntimeError("simulated crash")
        return real(env, method, seeds, **kw)

    monkeypatch.setattr(ev, "rollout", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        evaluate(cfg, methods, tmp_path, progress=False)
    logged = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in logged] == [7, 8]
    (tmp_path / "trials.jsonl").open("a").write('{"method": "oracle", "se')  # a write cut short by the crash

    calls.clear()
    monkeypatch.setattr(ev, "rollout", lambda *a, **kw: (calls.append(list(a[2])), real(*a, **kw))[1])
    with pytest.warns(UserWarning, match="truncated"):
        trials = load_trials(evaluate(cfg, methods, tmp_path, progress=False)["json"])
    assert calls == [[9]]
    assert [t.seed for t in trials] == [7, 8, 9]
    fresh = load_trials(evaluate(cfg, methods, tmp_path / "fresh", progress=False)["json"])
    assert without_video(fresh) == without_video(trials)

    # a log from another config is not silently mixed in
    with pytest.raises(ValueError, match="different evaluation config.*max_steps"):
        evaluate(small(trials=3, max_steps=6), methods, tmp_path, progress=False)


@pytest.mark.sim
def test_ground_truth_prompter_corrects_then_continues(tmp_path):
    """Mismatched start: a planned correction path (cached), then after the oracle restores h* a
    continuation arrow toward the next subgoal for at most ContinueTask's budget; a nominal start gets no prompt."""
    from topovla_ms.augment import AugmentConfig
    from topovla_ms.data.loader import GRIPPER_DIMS
    from topovla_ms.gt_prompts import GroundTruthPrompter, GTPromptConfig
    from topovla_ms.planning.oracle import make_oracle

    cfg = small(mismatch_prob=1.0, max_steps=None, image_size=64)
    env = ev.make_env(cfg)
    try:
        u = env.unwrapped
        gt = GroundTruthPrompter(env, GTPromptConfig(num_candidates=4, rrt={"time_limit_s": 2.0}))
        _, info = env.reset(seed=7)
        gt.reset(env, 7)
        assert int(info["hv"][0]) != u.h_star
        state = u.get_state_dict()
        wp, kind = gt(env, info)
        assert int(kind[0]) == PromptKind.CORRECTION and gt.plans == 1 and gt.plan_failures == 0
        w = wp[0]
        assert 2 <= w.shape[0] <= 8 and float(w.min()) >= 0.0 and float(w.max()) <= 1.0
        after = u.get_state_dict()  # planning executed candidates in the simulator and put the state back
        for group in ("actors", "articulations"):
            for name, x in state[group].items():
                assert torch.allclose(after[group][name], x, atol=1e-4), name
        wp2, _ = gt(env, u.evaluate())
        assert gt.plans == 1 and torch.allclose(wp2[0], w)  # cached: no second plan for the same state
        unknown = {**u.evaluate(), "hv": torch.tensor([u.h_star]), "hv_valid": torch.tensor([False])}
        _, kind3 = gt(env, unknown)  # an ill-defined label keeps the last well-defined h^v and its plan
        assert int(kind3[0]) == PromptKind.CORRECTION and gt.plans == 1

        oracle = make_oracle(env)
        oracle.reset(env)
        for _ in range(200):  # the scripted detour restores h*
            _, _, _, _, info = env.step(oracle.act(env))
            if int(info["hv"][0]) == u.h_star and bool(info["hv_valid"][0]):
                break
        assert int(info["hv"][0]) == u.h_star and bool(info["hv_valid"][0])
        wp, kind = gt(env, info)
        assert int(kind[0]) == PromptKind.CONTINUATION and wp[0].shape == (2, 2)
        # the arrow lasts at most ContinueTask's budget (no D_cont frame is further from its x+), then nominal
        assert gt.continuation_steps == AugmentConfig().continue_steps
        gt.continuation_steps = 3
        hold = torch.zeros_like(oracle.act(env))  # zero EE deltas, the grippers as the oracle holds them
        hold[:, list(GRIPPER_DIMS)] = oracle.act(env)[:, list(GRIPPER_DIMS)]
        for _ in range(2):
            _, _, _, _, info = env.step(hold)
        _, kind = gt(env, info)
        assert int(kind[0]) == PromptKind.CONTINUATION and int(info["hv"][0]) == u.h_star
        _, _, _, _, info = env.step(hold)
        wp, kind = gt(env, info)
        assert int(kind[0]) == PromptKind.NONE and wp[0].shape[0] == 0
        with pytest.raises(ValueError, match="continuation_steps"):
            GTPromptConfig(continuation_steps=-1)

        _, info = env.reset(seed=7, options={"mismatch_prob": 0.0})
        gt.reset(env, 7)
        assert int(info["hv"][0]) == u.h_star
        wp, kind = gt(env, info)
        assert int(kind[0]) == PromptKind.NONE and wp[0].shape[0] == 0
    finally:
        env.close()


@pytest.mark.sim
def test_worker_entry_points_match_one_process(tmp_path):
    """What a spawned worker runs (pickled jobs, `_init_worker`, `_run_job`) gives the in-process trials.
    Real `spawn` pools cost ~40 s of imports on a loaded 2-core machine; benchmarks/bench_evaluate.py runs them."""
    import pickle

    cfg = small(trials=2, max_steps=5, workers=2)
    one = load_trials(evaluate(small(trials=2, max_steps=5), [MethodSpec("oracle")], tmp_path, progress=False)["json"])
    threads = torch.get_num_threads()
    try:
        ev._init_worker(pickle.loads(pickle.dumps(cfg)))
        assert torch.get_num_threads() == 1
        jobs = [pickle.loads(pickle.dumps((MethodSpec("oracle"), [s], [], None))) for s in (7, 8)]
        rows = [r for job in jobs for r in ev._run_job(job)]
    finally:
        ev._WORKER.close()
        ev._WORKER = None
        torch.set_num_threads(threads)
    assert [{k: v for k, v in r.items() if k not in ("timing", "video")} for r in rows] == without_video(one)


def test_bad_methods_and_checkpoints_are_clear_errors(ckpts, tmp_path):
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        MethodSpec("nope", vla=ckpts["vla"])
    with pytest.raises(ValueError, match="needs a VLA checkpoint"):
        MethodSpec("base")
    with pytest.raises(ValueError, match="needs a VLM checkpoint"):
        MethodSpec("ours", vla=ckpts["vla"])
    with pytest.raises(ValueError, match="expected NAME"):
        ev.parse_method("ours:a:b:c")
    cfg = small()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate(cfg, [MethodSpec("base", vla=str(tmp_path / "missing"))], tmp_path / "o", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="not a checkpoint"):
        evaluate(cfg, [MethodSpec("base", vla=str(tmp_path / "empty"))], tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="expected a VLA"):
        evaluate(cfg, [MethodSpec("base", vla=ckpts["vlm"])], tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="expected a VLM"):
        evaluate(cfg, [MethodSpec("ours", vla=ckpts["vla"], vlm=ckpts["vla"])], tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="unknown task"):
        EvalConfig(task="laundry")
    with pytest.raises(ValueError, match="physx_cuda"):
        EvalConfig(num_envs=4, sim_backend="gpu")  # physx_cpu batches through the CPU vector env
    with pytest.raises(ValueError, match="once"):
        evaluate(cfg, [MethodSpec("oracle"), MethodSpec("oracle")], tmp_path / "o", progress=False)
    assert not (tmp_path / "o" / "trials.jsonl").exists()  # nothing ran


class _BatchedFakeBox:
    """Simulator-free stand-in for a batched (``physx_cuda``-shaped) Box Pickup env: ``num_envs`` envs in
    one object, each with its own seed-determined schedule, so the evaluator's batch bookkeeping can be
    checked without a GPU. Seed ``s``: a mismatched start (h^v = 1) iff ``s`` is odd, reaching h* = 0 at
    step ``3 + s % 4``; success at step ``6 + s % 5`` unless ``s % 3 == 0`` (never)."""

    task_name, h_star, control_freq = "box_pickup", 0, 20

    def __init__(self, num_envs: int):
        import gymnasium as gym

        from topovla_ms.tasks import TopoBoxPickupEnv

        self.unwrapped, self.num_envs, self.device = self, num_envs, torch.device("cpu")
        self.instruction = TopoBoxPickupEnv.instruction
        self.action_space = gym.spaces.Box(-1.0, 1.0, (num_envs, 14))
        self.steps_seen: list[torch.Tensor] = []

    @staticmethod
    def expected(seed: int, horizon: int) -> dict:
        succeeds = seed % 3 != 0
        return {
            "success": succeeds,
            "length": 6 + seed % 5 if succeeds else horizon,
            "mismatched_start": seed % 2 == 1,
            "reached_h_star": True,
        }

    def reset(self, seed=None, options=None):
        seeds = torch.as_tensor([seed] if isinstance(seed, int) else list(seed))
        assert len(seeds) == self.num_envs
        self._s, self._t = seeds, 0
        return {}, self._info()

    def _info(self) -> dict:
        s, t = self._s, self._t
        hv = torch.where((s % 2 == 1) & (t < 3 + s % 4), 1, 0)
        return {"hv": hv, "hv_valid": torch.ones_like(hv, dtype=torch.bool), "success": (s % 3 != 0) & (t >= 6 + s % 5)}

    def step(self, action):
        assert tuple(action.shape) == (self.num_envs, 14) and torch.isfinite(action).all()
        self.steps_seen.append(action.clone())
        self._t += 1
        info = self._info()
        return {}, info["success"].float(), info["success"], torch.zeros_like(info["success"]), info

    def render_scene_rgb(self):
        img = torch.zeros(self.num_envs, IMAGE, IMAGE, 3, dtype=torch.uint8)
        img[:, :, :, 0] = (self._s % 251).to(torch.uint8)[:, None, None]
        img[:, 4:8, 4:8, 1] = 40 * self._t % 256
        return img

    def robot_state(self):
        return torch.zeros(self.num_envs, 32) + self._s[:, None].float() * 1e-3

    def close(self):
        pass


def test_batched_evaluation_matches_one_env_per_trial(ckpts, tmp_path, monkeypatch):
    """The num_envs > 1 path (physx_cuda's shape), on a batched stand-in env since no GPU is at hand: every
    method's batched rollout gives each trial the outcome it gets alone, the last batch is padded with
    extra seeds whose results are dropped, and all reports are written."""
    horizon = 24
    made = []

    def fake_env(cfg, num_envs=1):
        made.append(_BatchedFakeBox(num_envs))
        return made[-1]

    monkeypatch.setattr(ev, "make_env", fake_env)
    methods = [
        MethodSpec("base", vla=ckpts["vla"]),
        MethodSpec("peek", vla=ckpts["vla"], vlm=ckpts["peek_vlm"]),
        MethodSpec("ours", vla=ckpts["vla"], vlm=ckpts["vlm"]),
    ]
    batched = small(trials=5, max_steps=horizon, num_envs=3, sim_backend="physx_cuda", videos=1)
    paths = evaluate(batched, methods, tmp_path / "batched", progress=False)
    assert made[0].num_envs == 3
    rows = [json.loads(line) for line in (tmp_path / "batched" / "trials.jsonl").read_text().splitlines()]
    assert sorted((r["method"], r["seed"]) for r in rows) == sorted((m.name, 7 + i) for m in methods for i in range(5))
    for r in rows:
        exp = _BatchedFakeBox.expected(r["seed"], horizon)
        assert {k: r[k] for k in exp} == exp, r
        if r["method"] == "ours":  # every update scored the VLM's h^v call for every env of the batch
            assert r["hv_predictions"] > 0 and 0 <= r["hv_correct_predictions"] <= r["hv_predictions"]
            assert sum(r["prompts"].values()) == r["hv_predictions"]
    assert all(p.exists() for p in paths.values())
    assert len(list((tmp_path / "batched" / "videos").glob("*.mp4"))) == 3  # seed 7, one per method
    single = small(trials=5, max_steps=horizon, num_envs=1)
    evaluate(single, methods[:1], tmp_path / "single", progress=False)
    one = {r.seed: r for r in load_trials(tmp_path / "single" / "results.json")}
    for r in rows:
        if r["method"] == "base":
            assert (r["success"], r["length"], r["reached_h_star"]) == (
                one[r["seed"]].success,
                one[r["seed"]].length,
                one[r["seed"]].reached_h_star,
            )


def test_cli_takes_config_and_set_and_flags_override_them(tmp_path):
    import argparse

    from topovla_ms.config import ConfigError

    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    base = ["--method", "oracle", "--out", str(tmp_path / "o")]
    assert ev.config_from_args(p.parse_args(base)) == EvalConfig()  # no flags: EvalConfig's defaults, as before
    yml = tmp_path / "e.yaml"
    yml.write_text("task: cable_threading\ntrials: 3\nvideos: 0\ngt_prompts: {num_candidates: 4}\n")
    cfg = ev.config_from_args(
        p.parse_args(base + ["--config", str(yml), "--set", "trials=5", "--set", "max_steps=9", "--videos", "1"])
    )
    assert (cfg.task, cfg.trials, cfg.max_steps, cfg.videos, cfg.gt_prompts) == (
        "cable_threading",
        5,
        9,
        1,
        {"num_candidates": 4},
    )
    yml.write_text("trails: 3\n")
    with pytest.raises(ConfigError, match="trails"):
        ev.config_from_args(p.parse_args(base + ["--config", str(yml)]))
    with pytest.raises(FileNotFoundError):
        ev.config_from_args(p.parse_args(base + ["--config", str(tmp_path / "missing.yaml")]))
    # the first seed follows the split given on the command line (it was the val block's, then refused)
    cfg = ev.config_from_args(p.parse_args(base + ["--split", "test"]))
    assert (cfg.split, cfg.seed) == ("test", 2_000_000)
    yml.write_text("split: test\n")
    cfg = ev.config_from_args(p.parse_args(base + ["--config", str(yml), "--trials", "2"]))
    assert (cfg.split, cfg.seed, cfg.trials) == ("test", 2_000_000, 2)
    assert ev.config_from_args(p.parse_args(base + ["--split", "test", "--seed", "2000010"])).seed == 2_000_010
    with pytest.raises(ValueError, match="needs seeds in"):  # a val seed on the test split is still refused
        ev.config_from_args(p.parse_args(base + ["--split", "test", "--seed", "100000"]))
