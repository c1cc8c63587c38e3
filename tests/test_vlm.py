"""Native VLM: h^v + waypoint training, overfitting reproduces labels, nominal -> no prompt, checkpoints."""

from __future__ import annotations

import pytest
import torch
from _learner_synthetic import INSTRUCTIONS, synthetic_examples

from topovla_ms.learners.factory import load_policy
from topovla_ms.learners.train import TrainConfig, train
from topovla_ms.learners.vla.processor import Processor
from topovla_ms.learners.vlm.configuration_native import NativeVLMConfig
from topovla_ms.learners.vlm.modeling_native import NativeVLM, NativeVLMPolicy
from topovla_ms.policies import VLMPolicy

pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(**kw) -> NativeVLMConfig:
    base = dict(image_size=32, encoder_channels=(16, 32), dim=64, heads=4, depth=2, waypoint_depth=1, max_waypoints=4)
    base.update(kw)
    return NativeVLMConfig(**base)


def quiet(tmp_path, **kw) -> TrainConfig:
    base = dict(output_dir=str(tmp_path / "run"), progress=False, log_every=10, warmup_steps=5, lr=3e-3, plot=False)
    base.update(kw)
    return TrainConfig(**base)


def instructions(data) -> list[str]:
    return [INSTRUCTIONS[i] for i in data["task_index"].tolist()]


def test_overfit_reproduces_hv_and_waypoints_and_nominal_is_empty(tmp_path):
    data = synthetic_examples(6)
    torch.manual_seed(0)
    model = NativeVLM(tiny())
    res = train(model, [data], quiet(tmp_path, steps=200), processor=Processor(32, INSTRUCTIONS))
    assert sum(res.losses[-10:]) < 0.2 * sum(res.losses[:10])
    policy = NativeVLMPolicy(model, Processor(32, INSTRUCTIONS))
    assert isinstance(policy, VLMPolicy)
    hv = policy.predict_hv(data["rgb"], instructions(data))
    assert torch.equal(hv, data["hv"])
    wps = policy.predict_waypoints(data["rgb"], instructions(data), data["hv"], data["h_star"])
    for i, w in enumerate(wps):
        n = int(data["waypoints_len"][i])
        assert w.shape == (n, 2), (i, w.shape, n)
        if n:
            assert (w - data["waypoints"][i, :n]).abs().max() < 0.05
    assert wps[0].shape == (0, 2)  # example 0 is nominal: no prompt
    from topovla_ms.train_vlm import vlm_metrics

    m = vlm_metrics(model, Processor(32, INSTRUCTIONS), data, (32, 32))
    assert m["hv_acc"] == 1.0 and m["count_acc"] == 1.0 and m["count_acc_chained"] == 1.0
    assert m["waypoint_px"] < 0.05 * 32


def test_hv_only_examples_train_only_the_hv_call(tmp_path):
    data = synthetic_examples(4)
    data["has_waypoints"] = torch.tensor([True, False, True, False])
    model = NativeVLM(tiny())
    proc = Processor(32, INSTRUCTIONS)
    out = model(proc.preprocess(data))
    assert torch.isfinite(out["loss"]) and out["waypoint_l1"] >= 0
    data["has_waypoints"] = torch.zeros(4, dtype=torch.bool)
    out = model(proc.preprocess(data))
    assert out["waypoint_l1"] == 0 and float(out["loss"].detach()) == pytest.approx(float(out["hv_loss"]))


def test_ill_defined_hv_labels_are_left_out_of_the_hv_loss():
    data = synthetic_examples(4)
    model = NativeVLM(tiny())
    proc = Processor(32, INSTRUCTIONS)
    data["hv_valid"] = torch.tensor([True, True, False, False])
    full = model(proc.preprocess(data))["hv_loss"]
    half = model(proc.preprocess(data[:2]))["hv_loss"]
    torch.testing.assert_close(full, half)
    changed = data.clone()
    changed["hv"][2:] = 2  # labels of invalid frames do not matter
    torch.testing.assert_close(model(proc.preprocess(changed))["hv_loss"], full)


def test_label_errors():
    data = synthetic_examples(4)
    model = NativeVLM(tiny())
    proc = Processor(32, INSTRUCTIONS)
    bad = data.clone()
    bad["hv"][0] = 5
    with pytest.raises(ValueError, match=r"hv values \[5\] are not in"):
        model(proc.preprocess(bad))
    bad = data.clone()
    bad["waypoints_len"][1] = 9
    with pytest.raises(ValueError, match="waypoints_len"):
        model(proc.preprocess(bad))
    with pytest.raises(ValueError, match="max_waypoints"):
        NativeVLM(tiny(max_waypoints=1))(proc.preprocess(data))
    with pytest.raises(ValueError, match="distinct"):
        NativeVLMConfig(hv_values=(0, 0))
    policy = NativeVLMPolicy(model, proc)
    with pytest.raises(ValueError, match="need 1 or 4 hv"):
        policy.predict_waypoints(data["rgb"], instructions(data), torch.tensor([0, 1]), 1)


def test_checkpoint_round_trip_and_wrong_kind(tmp_path):
    data = synthetic_examples(4)
    model = NativeVLM(tiny())
    res = train(model, [data], quiet(tmp_path, steps=2), processor=Processor(32, INSTRUCTIONS))
    original = NativeVLMPolicy(model, Processor(32, INSTRUCTIONS))
    loaded = load_policy(res.checkpoint, kind="vlm")
    rgb, ins = data["rgb"], instructions(data)
    assert torch.equal(original.predict_hv(rgb, ins), loaded.predict_hv(rgb, ins))
    a = original.model.predict_hv(original._inputs(rgb, ins))[1]
    b = loaded.model.predict_hv(loaded._inputs(rgb, ins))[1]
    assert torch.equal(a, b)
    wa = original.predict_waypoints(rgb, ins, data["hv"], 1)  # a scalar h* is shared by the batch
    wb = loaded.predict_waypoints(rgb, ins, data["hv"], 1)
    assert all(torch.equal(x, y) for x, y in zip(wa, wb))
    with pytest.raises(ValueError, match="expected a VLA"):
        load_policy(res.checkpoint, kind="vla")


def _real_label_folder(tmp_path, rows, fmt="csv"):
    import cv2
    import numpy as np

    folder = tmp_path / "real"
    folder.mkdir(exist_ok=True)
    for name, _ in rows:
        cv2.imwrite(str(folder / name), np.full((40, 50, 3), 120, np.uint8))
    if fmt == "csv":
        f = tmp_path / "labels.csv"
        f.write_text("image,hv\n" + "".join(f"{n},{h}\n" for n, h in rows))
    else:
        import json

        f = tmp_path / "labels.jsonl"
        f.write_text("".join(json.dumps({"image": n, "hv": h, "h_star": 0}) + "\n" for n, h in rows))
    return folder, f


def test_real_hv_labels_are_validated(tmp_path):
    from topovla_ms.learners.sources import load_hv_labels

    folder, f = _real_label_folder(tmp_path, [("a.png", 1), ("b.png", 0)])
    ins: list[str] = []
    td = load_hv_labels(
        folder,
        f,
        image_size=32,
        instructions=ins,
        hv_values=(-1, 0, 1, 2),
        default_instruction="pick up the box",
        default_h_star=0,
    )
    assert td["rgb"].shape == (2, 32, 32, 3) and td["hv"].tolist() == [1, 0] and not td["has_waypoints"].any()
    assert ins == ["pick up the box"]
    folder, f = _real_label_folder(tmp_path, [("a.png", 7)], fmt="jsonl")
    with pytest.raises(ValueError, match="row 1: hv 7 is not one of"):
        load_hv_labels(folder, f, image_size=32, instructions=[], hv_values=(0, 1), default_instruction="x")
    f.write_text('{"image": "missing.png", "hv": 0, "h_star": 0}\n')
    with pytest.raises(ValueError, match="cannot read image"):
        load_hv_labels(folder, f, image_size=32, instructions=[], hv_values=(0, 1), default_instruction="x")
    with pytest.raises(FileNotFoundError, match="label file"):
        load_hv_labels(folder, tmp_path / "nope.csv", image_size=32, instructions=[], hv_values=(0,))
    (tmp_path / "bad.csv").write_text("image,hv\na.png,one\n")
    with pytest.raises(ValueError, match="not an integer"):
        load_hv_labels(
            folder, tmp_path / "bad.csv", image_size=32, instructions=[], hv_values=(0,), default_instruction="x"
        )


def test_cli_train_with_validation_and_real_labels(tmp_path):
    import json

    from _learner_synthetic import TINY_VLM, write_dataset

    from topovla_ms.cli import main

    data = write_dataset(tmp_path / "data")
    val = write_dataset(tmp_path / "val", episodes=2, seed=10)
    folder, labels = _real_label_folder(tmp_path, [(f"r{i}.png", i % 2) for i in range(4)])
    out = tmp_path / "vlm"
    sets = sum(
        (
            ["--set", s]
            for s in TINY_VLM
            + [
                "train.eval_every=2",
                "data.real_labels.share=0.25",
                "data.real_labels.instruction=pick up the box",
                "data.real_labels.h_star=0",
            ]
        ),
        [],
    )
    assert (
        main(
            [
                "train-vlm",
                "--data",
                str(data),
                "--val",
                str(val),
                "--real-images",
                str(folder),
                "--real-labels",
                str(labels),
                "--output",
                str(out),
                "--steps",
                "3",
            ]
            + sets
        )
        == 0
    )
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval/hv_acc" in r]
    assert [r["step"] for r in evals] == [2, 3] and 0 <= evals[-1]["eval/hv_acc"] <= 1
    assert 0 <= evals[-1]["eval/count_acc_chained"] <= 1
    saved = json.loads((out / "checkpoints" / "step_0000003" / "train_config.json").read_text())
    assert saved["dataset"]["real_examples"] == 4 and saved["dataset"]["real_share"] == 0.25
    policy = load_policy(out, kind="vlm")
    rgb = torch.randint(0, 255, (2, 48, 64, 3), dtype=torch.uint8)
    hv = policy.predict_hv(rgb, ["pick up the box"] * 2)
    assert hv.dtype == torch.long and set(hv.tolist()) <= {-1, 0, 1, 2}
    wps = policy.predict_waypoints(rgb, ["pick up the box"] * 2, hv, 1)
    assert len(wps) == 2 and all(w.ndim == 2 and w.shape[1] == 2 for w in wps)


def test_simulator_labelled_hv_frames_mix_in_as_hv_only_rows(tmp_path):
    """data.hv_frames: every valid frame of labelled folders becomes an h^v-only row (waypoint loss masked),
    mixed at its share beside D_train and beside real labels; bad settings are refused."""
    from _learner_synthetic import write_dataset

    from topovla_ms.data.loader import iter_frames
    from topovla_ms.learners.sources import load_hv_frames
    from topovla_ms.train_vlm import build_vlm_data

    data = write_dataset(tmp_path / "data")
    labelled = write_dataset(tmp_path / "configs", episodes=2, seed=20)
    cfg = NativeVLMConfig(image_size=32, encoder_channels=(8, 16), dim=16, heads=2, depth=1, waypoint_depth=1)
    rows = load_hv_frames([labelled], image_size=32, instructions=list(INSTRUCTIONS), hv_values=cfg.hv_values)
    frames = [f for f in iter_frames(labelled, success_only=False) if f.hv_valid and f.hv in cfg.hv_values]
    assert rows.batch_size[0] == len(frames) and rows["rgb"].shape[1:] == (32, 32, 3)
    assert rows["hv"].tolist() == [f.hv for f in frames] and not rows["has_waypoints"].any()
    folder, labels = _real_label_folder(tmp_path, [(f"r{i}.png", i % 2) for i in range(4)])
    section = {
        "dirs": [str(data)],
        "hv_frames": {"dirs": [str(labelled)], "share": 0.5},
        "real_labels": {
            "folder": str(folder),
            "labels": str(labels),
            "share": 0.25,
            "instruction": "pick up the box",
            "h_star": 0,
        },
    }
    sampler, _, _, described = build_vlm_data(cfg, section, batch_size=8, seed=0)
    b = sampler.sample()
    assert b.batch_size[0] == 8 and int((~b["has_waypoints"]).sum()) == 2 + 4  # real 25 % + hv frames 50 %
    assert described["hv_frames"] == len(frames) and described["hv_frames_share"] == 0.5
    from topovla_ms.train_vlm import train_vlm

    with pytest.raises(ValueError, match="must stay below 1"):
        train_vlm({"model": {}, "train": {}, "data": {**section, "hv_frames": {"dirs": ["x"], "share": 0.8}}})
    with pytest.raises(ValueError, match="needs dirs"):
        train_vlm({"model": {}, "train": {}, "data": {"dirs": ["x"], "hv_frames": {"share": 0.2}}})


def test_mixed_sampler_shares_pads_waypoints_and_fills_flags():
    from topovla_ms.learners.sources import MixedSampler, TensorDictSampler

    sim = synthetic_examples(6)  # 4 waypoint slots, no flags
    real = synthetic_examples(3, points=1, seed=3)
    real["has_waypoints"] = torch.zeros(3, dtype=torch.bool)
    real["hv_valid"] = torch.ones(3, dtype=torch.bool)
    assert MixedSampler.split(32, [0.95, 0.05]) == [30, 2]
    mixed = MixedSampler([TensorDictSampler(sim, 6), TensorDictSampler(real, 2)], [0.75, 0.25], 8)
    b = mixed.sample()
    assert b.batch_size[0] == 8 and b["waypoints"].shape == (8, 4, 2)
    assert b["has_waypoints"].tolist() == [True] * 6 + [False] * 2 and b["hv_valid"].all()
    with pytest.raises(ValueError, match="sum to 1"):
        MixedSampler([TensorDictSampler(sim, 4)], [0.5], 4)


def test_unknown_or_unsupported_data_settings_are_errors():
    from topovla_ms.train_vlm import train_vlm

    with pytest.raises(ValueError, match=r"data: unknown key\(s\) \['dirz'\]"):
        train_vlm({"model": {}, "train": {}, "data": {"dirz": ["x"]}})
    with pytest.raises(ValueError, match="data.targets: 'paths' is not one of"):
        train_vlm({"model": {}, "train": {}, "data": {"dirs": ["x"], "targets": "paths"}})
    with pytest.raises(ValueError, match="not to PEEK targets"):
        train_vlm({"model": {}, "train": {}, "data": {"dirs": ["x"], "targets": "peek", "val_dirs": ["y"]}})
    with pytest.raises(ValueError, match="data.real_labels: needs labels"):
        train_vlm({"model": {}, "train": {}, "data": {"dirs": ["x"], "real_labels": {"folder": "f"}}})
    with pytest.raises(ValueError, match="data.balance: 'rgb' is not one of"):
        train_vlm({"model": {}, "train": {}, "data": {"dirs": ["x"], "balance": "rgb"}})


def _with_peek_labels(data):
    from topovla_ms.peek import PeekPrompt, pack_peek

    g = torch.Generator().manual_seed(1)
    prompts = []
    for i in range(data.batch_size[0]):
        paths = tuple(torch.rand(3 + j, 2, generator=g) for j in range(i % 3))  # 0, 1 or 2 paths
        prompts.append(PeekPrompt(paths=paths, mask_points=torch.rand(1 + i % 4, 2, generator=g)))
    for k, v in pack_peek(prompts, max_paths=2, max_path_points=8, max_mask_points=8).items():
        data[k] = v
    return data, prompts


def test_peek_vlm_overfits_paths_and_masks_and_round_trips(tmp_path):
    from topovla_ms.learners.vlm.configuration_native import NativePeekVLMConfig
    from topovla_ms.learners.vlm.modeling_native import NativePeekVLM, NativePeekVLMPolicy

    data, prompts = _with_peek_labels(synthetic_examples(6))
    torch.manual_seed(0)
    cfg = NativePeekVLMConfig(
        image_size=32,
        encoder_channels=(16, 32),
        dim=64,
        heads=4,
        depth=2,
        waypoint_depth=1,
        max_paths=2,
        max_path_points=8,
        max_mask_points=8,
    )
    model = NativePeekVLM(cfg)
    res = train(model, [data], quiet(tmp_path, steps=300), processor=Processor(32, INSTRUCTIONS))
    policy = load_policy(res.checkpoint, kind="vlm")
    assert isinstance(policy, NativePeekVLMPolicy)
    paths, masks = policy.predict_peek(data["rgb"], instructions(data))
    for i, pr in enumerate(prompts):
        assert len(paths[i]) == len(pr.paths), i
        for got, want in zip(paths[i], pr.paths):
            assert got.shape == want.shape and (got - want).abs().max() < 0.08
        assert masks[i].shape == pr.mask_points.shape and (masks[i] - pr.mask_points).abs().max() < 0.08
    with pytest.raises(KeyError, match="peek_paths"):
        model(Processor(32, INSTRUCTIONS).preprocess(synthetic_examples(2)))


def test_cli_trains_the_peek_baseline_vlm(tmp_path):
    """`data.targets: peek` (as the pipeline's PEEK stage sets it) trains `native_peek_vlm` on the loader's
    packed PEEK labels; the checkpoint loads as the evaluator's PEEK VLM."""
    from _learner_synthetic import TINY_VLM, write_dataset

    from topovla_ms.cli import main
    from topovla_ms.learners.vlm.modeling_native import NativePeekVLMPolicy

    data = write_dataset(tmp_path / "data", object_points=6)
    sets = sum((["--set", s] for s in TINY_VLM + ["policy=native_peek_vlm"]), [])  # implies data.targets=peek
    assert main(["train-vlm", "--data", str(data), "--output", str(tmp_path / "peek"), "--steps", "2"] + sets) == 0
    policy = load_policy(tmp_path / "peek", kind="vlm")
    assert isinstance(policy, NativePeekVLMPolicy)
    paths, masks = policy.predict_peek(torch.randint(0, 255, (2, 48, 64, 3), dtype=torch.uint8), ["pick up"] * 2)
    assert len(paths) == 2 and len(masks) == 2 and all(m.ndim == 2 and m.shape[1] == 2 for m in masks)
