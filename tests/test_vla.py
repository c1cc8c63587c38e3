"""Native VLA: processor checks, training lowers the loss, overfitting reproduces actions, checkpoints."""

from __future__ import annotations

import json

import pytest
import torch
from _learner_synthetic import INSTRUCTIONS, synthetic_examples

from topovla_ms.learners.factory import load_policy, make_config, make_model
from topovla_ms.learners.train import TrainConfig, load_model_weights, train
from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
from topovla_ms.learners.vla.modeling_native import NativeVLA, NativeVLAPolicy
from topovla_ms.learners.vla.processor import NormStats, Processor
from topovla_ms.policies import PolicyObservation, VLAPolicy

pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_config(**kw) -> NativeVLAConfig:
    base = dict(image_size=32, encoder_channels=(16, 32), dim=64, heads=4, context_depth=1, expert_depth=2)
    base.update(kw)
    return NativeVLAConfig(**base)


def make_processor(data, image_size: int = 32) -> Processor:
    s, a = Processor.compute_stats([data])
    return Processor(image_size, INSTRUCTIONS, state_stats=s, action_stats=a)


def observation(data) -> PolicyObservation:
    return PolicyObservation(data["rgb"], data["state"], [INSTRUCTIONS[i] for i in data["task_index"].tolist()])


def quiet(tmp_path, **kw) -> TrainConfig:
    base = dict(output_dir=str(tmp_path / "run"), progress=False, log_every=5, warmup_steps=5, lr=3e-3)
    base.update(kw)
    return TrainConfig(**base)


def test_norm_stats_ignore_padding_and_round_trip():
    data = synthetic_examples(4)
    s, a = Processor.compute_stats([data])
    valid = data["action_chunk"][~data["action_is_pad"]]
    assert torch.allclose(a.mean, valid.mean(0), atol=1e-5)
    x = torch.randn(3, 10, 14)
    assert torch.allclose(a.unnormalize(a.normalize(x)), x, atol=1e-5)
    const = NormStats.from_data(torch.ones(5, 2))
    assert torch.isfinite(const.normalize(torch.ones(1, 2))).all()  # std floored, no division by zero
    with pytest.raises(ValueError, match="NaN"):
        NormStats.from_data(torch.tensor([[float("nan"), 1.0]]))


def test_processor_rejects_bad_input():
    data = synthetic_examples(4)
    proc = make_processor(data)
    out = proc.preprocess(data)
    assert out["image"].shape == (4, 3, 32, 32) and out["image"].dtype == torch.float32
    assert 0.0 <= out["image"].min() and out["image"].max() <= 1.0
    assert out["text_ids"].shape == (4, proc.tokenizer.max_len)
    bad = data.clone()
    bad["task_index"][0] = 7
    with pytest.raises(ValueError, match="task_index out of range"):
        proc.preprocess(bad)
    bad = data.clone()
    bad["state"][1, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        proc.preprocess(bad)
    with pytest.raises(ValueError, match="uint8"):
        proc.preprocess_observation(data["rgb"].float(), data["state"], ["a"] * 4, "cpu")
    with pytest.raises(ValueError, match="last dim"):
        proc.preprocess_observation(data["rgb"], data["state"][:, :5], ["a"] * 4, "cpu")


def test_processor_resizes_and_instructions_hash_stably():
    proc = Processor(32, INSTRUCTIONS)
    big = torch.randint(0, 255, (2, 64, 80, 3), dtype=torch.uint8)
    assert proc.preprocess_observation(big, None, ["x", "y"], "cpu")["image"].shape == (2, 3, 32, 32)
    ids = proc.instruction_ids(INSTRUCTIONS)
    assert (ids[0] != ids[1]).any() and torch.equal(ids, proc.instruction_ids(INSTRUCTIONS))
    assert proc.tokenizer.tokenize("Pick up the BOX!") == proc.tokenizer.tokenize("pick up the box")


def test_config_validation():
    with pytest.raises(ValueError, match="objective"):
        NativeVLAConfig(objective="diffusion")
    with pytest.raises(ValueError, match="divisible"):
        NativeVLAConfig(image_size=100)
    with pytest.raises(ValueError, match="unknown"):
        make_config("native_vla", {"dimm": 3})


def test_short_training_run_lowers_flow_loss(tmp_path):
    data = synthetic_examples(8)
    torch.manual_seed(0)
    model = NativeVLA(tiny_config())
    res = train(model, [data], quiet(tmp_path, steps=60, log_every=10), processor=make_processor(data))
    first, last = sum(res.losses[:10]) / 10, sum(res.losses[-10:]) / 10
    assert last < 0.8 * first, (first, last)
    rows = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10, 20, 30, 40, 50, 60]
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000


def test_regression_overfit_reproduces_actions(tmp_path):
    data = synthetic_examples(4)
    torch.manual_seed(0)
    model = NativeVLA(tiny_config(objective="regression"))
    proc = make_processor(data)
    train(model, [data], quiet(tmp_path, steps=150), processor=proc)
    chunk = NativeVLAPolicy(model, proc).act(observation(data))
    err = (chunk - data["action_chunk"]).abs()[~data["action_is_pad"]]
    assert err.max() < 0.05, err.max()


def test_flow_overfit_reproduces_actions(tmp_path):
    data = synthetic_examples(4)
    torch.manual_seed(0)
    model = NativeVLA(tiny_config())
    proc = make_processor(data)
    train(model, [data.expand(3, 4).reshape(-1)], quiet(tmp_path, steps=300), processor=proc)
    policy = NativeVLAPolicy(model, proc)
    chunk = policy.act(observation(data))
    valid = ~data["action_is_pad"]
    err = (chunk - data["action_chunk"]).abs()[valid].mean()
    baseline = (data["action_chunk"] - data["action_chunk"][valid].mean(0)).abs()[valid].mean()
    assert err < 0.1 and err < 0.25 * baseline, (err, baseline)


def test_checkpoint_round_trip_gives_identical_chunks(tmp_path):
    data = synthetic_examples(4)
    model = NativeVLA(tiny_config())
    proc = make_processor(data)
    res = train(model, [data], quiet(tmp_path, steps=3), processor=proc)
    assert res.checkpoint is not None and (res.checkpoint / "model.safetensors").is_file()
    original = NativeVLAPolicy(model, proc)
    loaded = load_policy(tmp_path / "run", kind="vla")  # the run folder resolves to its latest checkpoint
    assert isinstance(loaded, VLAPolicy) and loaded.chunk_size == 10
    obs = observation(data)
    original.reset()
    loaded.reset()
    a, b = original.act(obs), loaded.act(obs)
    assert a.shape == (4, 10, 14) and torch.equal(a, b)
    loaded.reset()
    assert torch.equal(loaded.act(obs), a)  # reset() makes rollouts reproducible
    saved = json.loads((res.checkpoint / "train_config.json").read_text())
    assert saved["train"]["steps"] == 3


def test_checkpoints_from_before_a_config_field_still_initialise(tmp_path):
    """A checkpoint saved before `gripper_dims` existed initialises a model left at the field's default."""
    data = synthetic_examples(4)
    model = NativeVLA(tiny_config())
    model.save_pretrained(tmp_path / "ck")
    make_processor(data).save_pretrained(tmp_path / "ck")
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    for key in ("gripper_dims", "gripper_loss_weight"):
        del cfg[key]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(cfg))
    fresh = NativeVLA(tiny_config())
    load_model_weights(fresh, tmp_path / "ck")
    assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), model.state_dict().values()))
    with pytest.raises(ValueError, match="gripper_dims: checkpoint"):
        load_model_weights(NativeVLA(tiny_config(gripper_dims=(1,))), tmp_path / "ck")


def test_bad_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="not a checkpoint"):
        load_policy(tmp_path / "empty")
    data = synthetic_examples(4)
    model = NativeVLA(tiny_config())
    model.save_pretrained(tmp_path / "ck")
    make_processor(data).save_pretrained(tmp_path / "ck")
    with pytest.raises(ValueError, match="different model config"):
        load_model_weights(NativeVLA(tiny_config(dim=32)), tmp_path / "ck")
    with pytest.raises(ValueError, match="expected a VLM"):
        load_policy(tmp_path / "ck", kind="vlm")
    # a config.json edited by hand so that it no longer matches the weights
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    cfg["dim"] = 32
    (tmp_path / "ck" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not match the model config"):
        NativeVLA.from_pretrained(tmp_path / "ck")
    (tmp_path / "ck" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        load_weights_into = NativeVLA(tiny_config(dim=32))
        from topovla_ms.learners.checkpoint import load_weights

        load_weights(load_weights_into, tmp_path / "ck")


def test_bf16_step_and_interface_shapes(tmp_path):
    data = synthetic_examples(4)
    model = make_model("native_vla", tiny_config())
    res = train(model, [data], quiet(tmp_path, steps=2, precision="bf16"), processor=make_processor(data))
    assert all(torch.isfinite(torch.tensor(res.losses)))
    obs = observation(data)
    with pytest.raises(ValueError, match="state must have"):
        NativeVLAPolicy(model, make_processor(data)).act(PolicyObservation(obs.rgb, obs.state[:, :8], obs.instruction))


def test_cli_train_resume_and_fine_tune_on_lerobot(tmp_path):
    """`topovla train-vla` on dataset folders, then resume, then fine-tune from the checkpoint on a
    LeRobot v3 export (the real-world adaptation path)."""
    from _learner_synthetic import TINY_VLA, write_dataset

    from topovla_ms.cli import main
    from topovla_ms.data.export_lerobot import LeRobotExportConfig, export_lerobot

    data = write_dataset(tmp_path / "data")
    out = tmp_path / "vla"
    args = ["train-vla", "--config", "configs/vla/quickstart.yaml", "--data", str(data), "--output", str(out)]
    sets = sum((["--set", s] for s in TINY_VLA + ["train.save_every=2"]), [])
    assert main(args + ["--steps", "2"] + sets) == 0
    assert (out / "checkpoints" / "latest").read_text() == "step_0000002"
    assert main(args + ["--steps", "4", "--resume"] + sets) == 0
    assert (out / "checkpoints" / "latest").read_text() == "step_0000004"
    rows = (out / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 4
    policy = load_policy(out)
    rgb = torch.randint(0, 255, (2, 48, 64, 3), dtype=torch.uint8)
    chunk = policy.act(PolicyObservation(rgb, torch.zeros(2, 32), ["pick up the box by its handles"] * 2))
    assert chunk.shape == (2, 10, 14) and torch.isfinite(chunk).all()

    real = tmp_path / "real_lerobot"
    export_lerobot(data, real, LeRobotExportConfig(image_size=(32, 32)))
    tuned = tmp_path / "tuned"
    assert (
        main(
            ["train-vla", "--lerobot", str(real), "--init-from", str(out), "--output", str(tuned), "--steps", "2"]
            + sets
        )
        == 0
    )
    a = json.loads((out / "checkpoints" / "step_0000004" / "processor.json").read_text())
    b = json.loads((tuned / "checkpoints" / "step_0000002" / "processor.json").read_text())
    assert a["action_stats"] == b["action_stats"]  # fine-tuning keeps the checkpoint's normalisation
    assert main(["train-vla", "--data", str(tmp_path / "missing"), "--output", str(tmp_path / "x")] + sets) == 2


def test_unknown_or_unsupported_data_settings_are_errors(tmp_path):

    from topovla_ms.train_vla import train_vla

    with pytest.raises(ValueError, match=r"data: unknown key\(s\) \['dirz'\]"):
        train_vla({"model": {}, "train": {}, "data": {"dirz": ["x"]}})
    with pytest.raises(ValueError, match="data.prompts: 'pek' is not one of"):
        train_vla({"model": {}, "train": {}, "data": {"dirs": ["x"], "prompts": "pek"}})
    with pytest.raises(ValueError, match="no training data"):
        train_vla({"model": {}, "train": {}, "data": {}})
    with pytest.raises(ValueError, match="LeRobot recordings"):
        train_vla({"model": {}, "train": {}, "data": {"lerobot": ["x"], "prompts": "peek"}})


def test_cli_trains_the_peek_baseline_vla(tmp_path):
    """`data.prompts: peek`: the loader packs PEEK labels and draws PEEK's images; the VLA trains on them."""
    from _learner_synthetic import TINY_VLA, write_dataset

    from topovla_ms.cli import main

    data = write_dataset(tmp_path / "data", object_points=6)
    sets = sum((["--set", s] for s in TINY_VLA + ["data.prompts=peek"]), [])
    assert main(["train-vla", "--data", str(data), "--output", str(tmp_path / "peek"), "--steps", "2"] + sets) == 0
    saved = json.loads((tmp_path / "peek" / "checkpoints" / "step_0000002" / "train_config.json").read_text())
    assert saved["data"]["prompts"] == "peek"


def test_gripper_head_learns_a_command_the_statistics_saw_constant(tmp_path):
    """The case behind `gripper_dims`: statistics in which a gripper never moves (std at the floor) and a
    fine-tune whose data open it on some examples. As a class the command is learned, the loss stays
    bounded (a flow target would be ~2,000), and the policy emits exact +-1 commands."""
    data = synthetic_examples(4)
    chunk = data["action_chunk"].clone()
    chunk[..., 6] = -1.0  # the left gripper: closed ...
    chunk[1:3, 4:, 6] = 1.0  # ... except that two examples open it mid-chunk
    chunk[..., 13] = 1.0  # the right one always open
    data["action_chunk"] = chunk
    closed = data.clone()
    closed["action_chunk"][..., 6] = -1.0
    s, a = Processor.compute_stats([closed])  # the checkpoint's statistics: both grippers constant
    assert a.std[6] <= a.min_std * (1 + 1e-6) and a.std[13] <= a.min_std * (1 + 1e-6)
    proc = Processor(32, INSTRUCTIONS, state_stats=s, action_stats=a)
    torch.manual_seed(0)
    model = NativeVLA(tiny_config(gripper_dims=(6, 13)))
    res = train(model, [data.expand(3, 4).reshape(-1)], quiet(tmp_path, steps=200), processor=proc)
    assert max(res.losses) < 50, max(res.losses)
    out = NativeVLAPolicy(model, proc).act(observation(data))
    assert set(out[..., [6, 13]].unique().tolist()) <= {-1.0, 1.0}
    valid = ~data["action_is_pad"]
    assert torch.equal(out[..., 6][valid], chunk[..., 6][valid]), (out[..., 6], chunk[..., 6])
    assert (out[..., 13] == 1.0).all()
    # the other dims still come from the flow
    err = (out - chunk).abs()[..., :6][valid].mean()
    assert err < 0.2, err


def test_gripper_dims_are_checked():
    with pytest.raises(ValueError, match="gripper_dims"):
        NativeVLAConfig(gripper_dims=(6, 6))
    with pytest.raises(ValueError, match="gripper_dims"):
        NativeVLAConfig(gripper_dims=(14,))
    model = NativeVLA(tiny_config(gripper_dims=(6,)))
    data = synthetic_examples(2)
    batch = make_processor(data).preprocess(data)
    batch.pop("action_raw")
    with pytest.raises(KeyError, match="action_raw"):
        model(batch)
