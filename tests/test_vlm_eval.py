"""VLM signature-accuracy evaluation: metrics, a scripted perfect VLM, a tiny trained native VLM, the CLI,
bad inputs, and (sim) sampling unseen Box Pickup configurations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _learner_synthetic import write_dataset

from topovla_ms.data.loader import iter_frames
from topovla_ms.report import wilson_interval
from topovla_ms.vlm_eval import (
    DATASET_KIND,
    evaluate_vlm,
    hv_metrics,
    polyline_error_px,
    sample_configurations,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_hv_metrics_accuracy_ci_per_class_and_confusion():
    true = [0, 0, 0, 1, 1, -1]
    pred = [0, 1, 0, 1, 0, -1]
    m = hv_metrics(true, pred)
    assert m["correct"] == 4 and m["n"] == 6 and m["accuracy"] == pytest.approx(4 / 6)
    assert m["ci95"] == list(wilson_interval(4, 6))
    assert m["confusion"]["labels"] == [-1, 0, 1]
    assert m["confusion"]["matrix"] == [[1, 0, 0], [0, 2, 1], [0, 1, 1]]
    assert m["per_class"]["0"]["accuracy"] == pytest.approx(2 / 3) and m["per_class"]["0"]["n"] == 3
    assert m["per_class"]["1"]["accuracy"] == pytest.approx(1 / 2)
    assert m["per_class"]["-1"]["accuracy"] == 1.0
    with pytest.raises(ValueError, match="labels but"):
        hv_metrics([0, 1], [0])


def test_polyline_error_is_the_resampled_distance_in_pixels():
    line = torch.tensor([[0.1, 0.2], [0.5, 0.2], [0.5, 0.6]])
    assert polyline_error_px(line, line, (100, 200)) == pytest.approx(0.0, abs=1e-9)
    shifted = line + torch.tensor([3 / 200, 0.0])  # 3 px right at W = 200
    assert polyline_error_px(shifted, line, (100, 200)) == pytest.approx(3.0, abs=1e-4)
    # the same path with a different number of points is the same polyline
    dense = torch.tensor([[0.1, 0.2], [0.3, 0.2], [0.5, 0.2], [0.5, 0.6]])
    assert polyline_error_px(dense, line, (100, 200)) == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(ValueError):
        polyline_error_px(torch.zeros(0, 2), line, (100, 200))


class LookupVLM:
    """A scripted VLMPolicy that knows each image's labels (by its bytes): a perfect VLM, optionally with
    h^v wrong on images whose label is `wrong_hv` and waypoints shifted by `shift` (normalized x)."""

    def __init__(self, dirs, shift: float = 0.0, wrong_hv: int | None = None):
        frames = list(iter_frames(dirs, success_only=False))
        self.table = {f.image.tobytes(): f for f in frames}
        assert len(self.table) == len(frames), "test images must be distinct"
        self.shift, self.wrong_hv = shift, wrong_hv
        self.hv_calls = self.wp_calls = 0

    def predict_hv(self, rgb, instruction):
        self.hv_calls += 1
        hv = [self.table[x.numpy().tobytes()].hv for x in rgb]
        return torch.tensor([h + 1 if h == self.wrong_hv else h for h in hv])

    def predict_waypoints(self, rgb, instruction, hv, h_star):
        self.wp_calls += 1
        out = []
        for x, h in zip(rgb, hv.tolist()):
            f = self.table[x.numpy().tobytes()]
            w = torch.from_numpy(f.waypoints).float() if h == f.hv else torch.zeros(0, 2)  # wrong h^v: no prompt
            out.append(w + torch.tensor([self.shift, 0.0]) if len(w) else w)
        return out


@pytest.fixture(scope="module")
def synthetic_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("vlm_eval")
    return [write_dataset(root / "d", episodes=3, T=8, image_size=(40, 50), seed=3)]


def test_perfect_scripted_vlm_scores_one_and_zero_pixels(synthetic_dirs, tmp_path):
    frames = list(iter_frames(synthetic_dirs))
    valid = [f for f in frames if f.hv_valid]
    labelled = [f for f in frames if len(f.waypoints)]
    assert labelled and len(valid) < len(frames)  # the fixture has prompts and invalid labels
    from topovla_ms.prompts import prompt_kind_for

    # the deployed prompt kind: none without waypoints, else the rule on (h^v, h*)
    kind = [int(prompt_kind_for(f.hv, f.h_star)) if len(f.waypoints) else 0 for f in frames]
    kind_acc = np.mean([k == f.prompt_kind for k, f in zip(kind, frames)])
    vlm = LookupVLM(synthetic_dirs, shift=2 / 50)  # 2 px at W = 50
    res = evaluate_vlm(vlm, synthetic_dirs, out=tmp_path / "out", batch_size=5)
    assert res["frames"] == len(frames) and res["hv_invalid_frames"] == len(frames) - len(valid)
    assert res["hv"]["accuracy"] == 1.0 and res["hv"]["n"] == len(valid)
    assert vlm.hv_calls == -(-len(frames) // 5)  # batched: ceil(frames / batch) calls
    for mode in ("gt_hv", "chained"):
        w = res["waypoints"][mode]
        assert w["measured"] == len(labelled) == w["frames_with_waypoints"] and w["empty_mismatch"] == 0
        assert w["error_px_mean"] == pytest.approx(2.0, abs=1e-3) and w["error_px_median"] == pytest.approx(
            2.0, abs=1e-3
        )
        assert w["prompt_kind"]["accuracy"] == pytest.approx(kind_acc) and w["prompt_kind"]["n"] == len(frames)
    saved = json.loads((tmp_path / "out" / "vlm_eval.json").read_text())
    assert saved["hv"]["n"] == len(valid)
    md = (tmp_path / "out" / "vlm_eval.md").read_text()
    assert "Table II" in md and "Box Pickup" in md and "100 [" in md
    assert (tmp_path / "out" / "confusion.png").stat().st_size > 1000


def test_wrong_hv_counts_in_accuracy_confusion_and_the_chained_call(synthetic_dirs):
    frames = [f for f in iter_frames(synthetic_dirs) if f.hv_valid]
    vlm = LookupVLM(synthetic_dirs, wrong_hv=-1)  # every true -1 is predicted as 0
    res = evaluate_vlm(vlm, synthetic_dirs, batch_size=64)
    n_wrong = sum(f.hv == -1 for f in frames)
    assert n_wrong > 0
    assert res["hv"]["correct"] == len(frames) - n_wrong
    assert res["hv"]["per_class"]["-1"]["accuracy"] == 0.0
    labels, cm = res["hv"]["confusion"]["labels"], res["hv"]["confusion"]["matrix"]
    assert cm[labels.index(-1)][labels.index(0)] == n_wrong
    # with the true h^v the waypoint call is perfect; chained, frames predicted wrong lose their prompt
    assert res["waypoints"]["gt_hv"]["empty_mismatch"] == 0
    all_frames = list(iter_frames(synthetic_dirs))
    lost = sum(1 for f in all_frames if f.hv == -1 and len(f.waypoints))
    assert res["waypoints"]["chained"]["empty_mismatch"] == lost
    assert res["waypoints"]["chained"]["measured"] == res["waypoints"]["gt_hv"]["measured"] - lost


def test_tiny_native_vlm_checkpoint_matches_direct_calls(synthetic_dirs, tmp_path):
    from topovla_ms.learners.factory import load_policy

    res = _tiny_vlm_checkpoint(tmp_path / "run", sorted({f.instruction for f in iter_frames(synthetic_dirs)}))
    ckpt = tmp_path / "run"
    out = evaluate_vlm(ckpt, synthetic_dirs, batch_size=4)
    again = evaluate_vlm(res.checkpoint, synthetic_dirs, batch_size=64)
    assert out["hv"] == again["hv"] and out["waypoints"] == again["waypoints"]  # batching changes nothing
    policy = load_policy(ckpt, kind="vlm")
    frames = [f for f in iter_frames(synthetic_dirs) if f.hv_valid]
    pred = policy.predict_hv(torch.from_numpy(np.stack([f.image for f in frames])), [f.instruction for f in frames])
    assert out["hv"]["correct"] == int((pred == torch.tensor([f.hv for f in frames])).sum())


def test_cli_and_bad_inputs(synthetic_dirs, tmp_path):
    from topovla_ms.cli import main
    from topovla_ms.data.format import DatasetWriter

    with pytest.raises(FileNotFoundError, match="checkpoint"):
        evaluate_vlm(tmp_path / "nope", synthetic_dirs)
    with pytest.raises(ValueError, match="no data"):
        evaluate_vlm(LookupVLM(synthetic_dirs), [])
    with pytest.raises(FileNotFoundError, match="manifest"):
        evaluate_vlm(LookupVLM(synthetic_dirs), [tmp_path])
    DatasetWriter(tmp_path / "empty", {"x": 1})
    with pytest.raises(ValueError, match="no stored episodes"):
        evaluate_vlm(LookupVLM(synthetic_dirs), [tmp_path / "empty"])
    assert (
        main(
            [
                "eval-vlm",
                "--vlm",
                str(tmp_path / "nope"),
                "--data",
                str(synthetic_dirs[0]),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert main(["eval-vlm", "--vlm", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    _tiny_vlm_checkpoint(tmp_path / "vlm", sorted({f.instruction for f in iter_frames(synthetic_dirs)}))
    assert (
        main(
            [
                "eval-vlm",
                "--vlm",
                str(tmp_path / "vlm"),
                "--data",
                str(synthetic_dirs[0]),
                "--out",
                str(tmp_path / "o"),
                "--batch-size",
                "7",
            ]
        )
        == 0
    )
    saved = json.loads((tmp_path / "o" / "vlm_eval.json").read_text())
    assert saved["frames"] == len(list(iter_frames(synthetic_dirs))) and saved["waypoints"]["chained"]["frames"] > 0
    assert (tmp_path / "o" / "vlm_eval.md").is_file() and (tmp_path / "o" / "confusion.png").is_file()
    assert "split" not in saved  # only --task configurations come from a split's block
    # a mislabelled split fails before any env is built (exit code 2, the CLI's error path)
    for bad in (["--split", "test", "--seed", "500000"], ["--seed", "2500000"]):
        assert (
            main(
                [
                    "eval-vlm",
                    "--vlm",
                    str(tmp_path / "vlm"),
                    "--task",
                    "box_pickup",
                    "--configurations",
                    "3",
                    "--out",
                    str(tmp_path / "bad"),
                    *bad,
                ]
            )
            == 2
        )
    assert not (tmp_path / "bad" / "configs").exists()


@pytest.mark.parametrize(
    "preset",
    [
        "configs/quickstart.yaml",
        "configs/pipeline/cable_threading.yaml",
        "configs/pipeline/paper_box_pickup.yaml",
        "configs/pipeline/box_pickup.yaml",
        "configs/pipeline/rope_pulling.yaml",
    ],
)
def test_shipped_pipeline_presets_give_eval_vlm_a_valid_section(preset):
    from pathlib import Path

    from topovla_ms.pipeline import build_stages, resolve_config
    from topovla_ms.vlm_eval import check_eval_vlm_section

    root = Path(__file__).resolve().parents[1]
    cfg = resolve_config(root / preset)
    stage = next(s for s in build_stages(cfg) if s.name == "eval_vlm")
    assert stage.section["task"] == cfg["task"]
    check_eval_vlm_section(stage.section)  # EvalVLMConfig + every set's SetConfig: fails here, not after training
    # the pi_base rollout set reads pi_base as well
    assert list(stage.deps) == (
        ["train_base", "train_vlm"] if "rollout" in (stage.section.get("sets") or {}) else ["train_vlm"]
    )


class _FakeEnv:
    """No mismatched-start option (like Cable Threading)."""

    unwrapped = property(lambda self: self)

    def close(self):
        self.closed = True


def test_mismatch_prob_on_a_task_without_mismatched_starts_is_an_error(tmp_path):
    env = _FakeEnv()
    with pytest.raises(ValueError, match="no mismatched-start option"):
        sample_configurations(
            "cable_threading",
            2,
            mismatch_prob=0.5,
            out=tmp_path / "c",
            env_factory=lambda cfg: env,
            oracle_factory=lambda e: None,
        )
    assert env.closed
    with pytest.raises(ValueError, match="mismatch_prob"):
        sample_configurations("box_pickup", 2, mismatch_prob=1.5, out=tmp_path / "d")


def _tiny_vlm_checkpoint(run_dir, instructions):
    """A 3-step native VLM run folder (untrained weights are fine: the tests check bookkeeping)."""
    from _learner_synthetic import INSTRUCTIONS, RepeatSampler, synthetic_examples

    from topovla_ms.learners.train import TrainConfig, train
    from topovla_ms.learners.vla.processor import Processor
    from topovla_ms.learners.vlm.configuration_native import NativeVLMConfig
    from topovla_ms.learners.vlm.modeling_native import NativeVLM

    model = NativeVLM(
        NativeVLMConfig(
            image_size=32, encoder_channels=(16, 32), dim=32, heads=2, depth=1, waypoint_depth=1, max_waypoints=4
        )
    )
    return train(
        model,
        RepeatSampler(synthetic_examples(6), 4),
        TrainConfig(output_dir=str(run_dir), steps=3, progress=False, plot=False, warmup_steps=1),
        processor=Processor(32, INSTRUCTIONS + list(instructions)),
    )  # examples index INSTRUCTIONS


@pytest.mark.sim
def test_box_pickup_configurations_through_the_pipeline_stage(tmp_path):
    """The pipeline's eval_vlm stage samples labelled, cached configurations and evaluates the VLM on them."""
    from topovla_ms.data.format import Dataset
    from topovla_ms.pipeline import _stage_eval_vlm
    from topovla_ms.tasks.box_pickup import TopoBoxPickupEnv

    _tiny_vlm_checkpoint(tmp_path / "vlm", [TopoBoxPickupEnv.instruction])
    seed = 500_000  # the val split's first; draws 0.60, 0.31, 0.59, 0.69 -> nominal, mismatched, nominal, nominal
    expect = [bool(np.random.default_rng(seed + i).random() < 0.5) for i in range(4)]
    assert True in expect and False in expect
    # mismatch_prob: the task's default, 0.5; a few small drive steps keep the start's signature
    section = {
        "task": "box_pickup",
        "configurations": 4,
        "image_size": 48,
        "oracle_steps": 2,
        "random_steps": 2,
        "random_scale": 0.1,
    }
    summary = _stage_eval_vlm(section, {"train_vlm": tmp_path / "vlm"}, tmp_path / "stage")
    assert summary["frames"] == 4 and 0.0 <= summary["hv_accuracy"] <= 1.0
    assert (tmp_path / "stage" / "vlm_eval.md").is_file() and (tmp_path / "stage" / "confusion.png").is_file()
    out = tmp_path / "stage" / "configs"
    ds = Dataset(out)
    recs = ds.stored(success_only=False)
    assert len(recs) == 4
    for i, r in enumerate(recs):
        ep = ds.read(r)
        assert ep.rgb.shape == (2, 48, 48, 3) and ep.seed == seed + i and ep.info["mismatch"] == expect[i]
        # Box Pickup: a mismatched start threads the right arm through the gate, h^v = 1; h* = 0
        assert bool(ep.hv_valid[0]) and int(ep.hv[0]) == int(expect[i]) and ep.h_star == 0
        assert ep.info["hv_at_reset"] == int(expect[i])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["kind"] == DATASET_KIND and manifest["config"]["mismatch_prob"] == 0.5
    # cached: the same call is a no-op (no env is built), a different setting is an error
    sample_configurations(
        "box_pickup",
        4,
        seed,
        (48, 48),
        0.5,
        out=out,
        oracle_steps=2,
        random_steps=2,
        random_scale=0.1,
        env_factory=lambda cfg: pytest.fail("rebuilt a cached folder"),
    )
    with pytest.raises(ValueError, match="different config"):
        sample_configurations(
            "box_pickup", 4, seed, (48, 48), 1.0, out=out, oracle_steps=2, random_steps=2, random_scale=0.1
        )
    res = evaluate_vlm(LookupVLM([out]), [out])
    assert list(res["tasks"]) == ["box_pickup"]
    assert res["frames"] == 4 and res["hv"]["accuracy"] == 1.0 and res["waypoints"] is None
    assert set(res["hv"]["per_class"]) == {"0", "1"}
    with pytest.raises(ValueError, match=r"unknown key\(s\) \[.episodes.\]"):
        _stage_eval_vlm({**section, "episodes": 3}, {"train_vlm": tmp_path / "vlm"}, tmp_path / "stage")
