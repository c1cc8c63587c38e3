"""Qwen3-VL adapter on a tiny random-weight model built in code (offline, CPU, well under a minute)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers", reason="Qwen3-VL adapter needs the dev/qwen extra (transformers>=5, peft)")
pytest.importorskip("peft", reason="Qwen3-VL adapter needs the dev/qwen extra (transformers>=5, peft)")

from topovla_ms.config import to_dict
from topovla_ms.learners import hf_compat
from topovla_ms.learners.vlm import qwen
from topovla_ms.learners.vlm.configuration_qwen import QwenVLMConfig
from topovla_ms.learners.vlm.qwen import QwenVLM, build_tiny_qwen3vl
from topovla_ms.policies import VLMPolicy
from topovla_ms.prompts import parse_waypoints

INSTR = ["lift the box with both arms"] * 2


pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory) -> Path:
    return build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny_qwen3vl"), seed=0)


def _batch() -> dict:
    rgb = torch.zeros(2, 32, 48, 3, dtype=torch.uint8)
    rgb[0, :, :24] = 255  # two images the model can tell apart
    rgb[1, 16:] = 128
    return dict(
        rgb=rgb,
        instruction=INSTR,
        hv=torch.tensor([1, -1]),
        h_star=torch.tensor([0, -1]),
        waypoints=torch.tensor([[[0.25, 0.5], [0.7005, 0.1005]], [[0.0, 0.0], [0.0, 0.0]]]),
        waypoints_len=torch.tensor([2, 0]),  # the second frame is nominal: empty target "<wp></wp>"
    )


@pytest.fixture(scope="module")
def trained(tiny_dir) -> tuple[QwenVLM, list[float]]:
    """Overfit two frames (both calls each) with LoRA only."""
    torch.manual_seed(0)
    m = QwenVLM.from_pretrained(tiny_dir, lora_dropout=0.0)
    opt = torch.optim.AdamW(m.trainable_parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        out = m(_batch())
        out["loss"].backward()
        opt.step()
        opt.zero_grad()
        losses.append(out["loss"].item())
    return m, losses


def test_lora_only_on_language_model(tiny_dir):
    m = QwenVLM.from_pretrained(tiny_dir)
    trainable = [n for n, p in m.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n and "language_model" in n for n in trainable)
    assert not any(p.requires_grad for n, p in m.named_parameters() if ".visual." in n)
    cfg = m.base_model.config.text_config
    r = m.config.lora_r
    q_out = cfg.num_attention_heads * cfg.head_dim
    kv_out = cfg.num_key_value_heads * cfg.head_dim
    h, i = cfg.hidden_size, cfg.intermediate_size
    per_layer = r * ((h + q_out) + 2 * (h + kv_out) + (q_out + h) + 2 * (h + i) + (i + h))
    assert sum(p.numel() for p in m.trainable_parameters()) == per_layer * cfg.num_hidden_layers
    lora = m.model.peft_config["default"]
    assert (lora.r, lora.lora_alpha) == (8, 16)
    assert isinstance(m, VLMPolicy)


def test_encode_layout(tiny_dir):
    m = QwenVLM.from_pretrained(tiny_dir)
    images, examples = m.examples_from_batch(_batch())
    assert [e.call for e in examples] == ["hv", "hv", "waypoints", "waypoints"]
    assert examples[0].answer == "<hv>1</hv>" and examples[3].answer == "<wp></wp>"
    assert examples[2].answer == "<wp>(250,500),(700,100)</wp>"
    enc = m.encode(images, examples)
    ids, att, labels = enc["input_ids"], enc["attention_mask"], enc["labels"]
    n_img = hf_compat.image_token_counts(enc["image_grid_thw"], 2)
    # smart_resize rounds 32x48 to multiples of patch*merge = 32 -> 32x64: a 2x4 patch grid, 2 merged tokens
    assert enc["image_grid_thw"].tolist() == [[1, 2, 4]] * 4 and n_img == [2] * 4
    assert (enc["mm_token_type_ids"].sum(1) == torch.tensor(n_img)).all()
    assert ((ids == m.image_token_id) == enc["mm_token_type_ids"].bool()).all()
    # left padding: real tokens are a suffix; the supervised answer + <|im_end|> is the tail
    assert (att.cumsum(1)[:, -1] == att.sum(1)).all() and (att[:, -1] == 1).all()
    for row, e in enumerate(examples):
        sup = labels[row][labels[row] != qwen.IGNORE_INDEX]
        assert m.tokenizer.decode(sup) == e.answer + qwen.IM_END
        assert int(enc["answer_lens"][row]) == len(sup)
        assert (labels[row, -len(sup) :] == ids[row, -len(sup) :]).all()


def test_chat_template_and_chatml_fallback_agree(tiny_dir):
    m = QwenVLM.from_pretrained(tiny_dir)
    q = qwen.hv_question("pick up the box")
    with_template = m.prompt_text(q)
    m.tokenizer.chat_template = None
    assert m.prompt_text(q) == with_template == qwen.chatml(q)


def test_pixel_cap(tiny_dir):
    m = QwenVLM.from_pretrained(tiny_dir, max_pixels=64 * 64)
    big = torch.zeros(1, 512, 768, 3, dtype=torch.uint8)
    out = m.image_processor(images=[big[0].numpy()], return_tensors="pt")
    t, gh, gw = out["image_grid_thw"][0].tolist()
    assert (gh * 16) * (gw * 16) <= 64 * 64
    assert QwenVLM.from_pretrained(tiny_dir).image_processor.size.longest_edge == 262_144


def test_training_lowers_loss_and_overfit_predicts(trained):
    m, losses = trained
    assert sum(losses[-5:]) / 5 < losses[0] - 0.5
    b = _batch()
    assert m.predict_hv(b["rgb"], b["instruction"]).tolist() == [1, -1]
    wps = m.predict_waypoints(b["rgb"], b["instruction"], b["hv"], b["h_star"])
    assert wps[1].shape == (0, 2)  # nominal: no prompt
    expected, _ = parse_waypoints("<wp>(250,500),(700,100)</wp>")
    torch.testing.assert_close(wps[0], expected)
    assert m.parse_failures == {"hv": 0, "waypoints": 0}


@pytest.mark.parametrize("adapter_only", [True, False])
def test_save_load_round_trip(trained, tiny_dir, tmp_path, adapter_only):
    m, _ = trained
    ckpt = m.save_pretrained(tmp_path / "ckpt", adapter_only=adapter_only)
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["type"] == "qwen3_vl"
    if adapter_only:  # small: LoRA weights only, the base model stays where it is
        size = (ckpt / "adapter" / "adapter_model.safetensors").stat().st_size
        assert size < (tiny_dir / "model.safetensors").stat().st_size / 4
    else:
        assert (ckpt / "model" / "model.safetensors").is_file() and (ckpt / "model" / "tokenizer.json").is_file()
    re = QwenVLM.from_pretrained(ckpt)
    m.eval(), re.eval()
    images, examples = m.examples_from_batch(_batch())
    enc = m.encode(images, examples)
    with torch.no_grad():
        a, b = m.loss_on(enc)["loss"], re.loss_on(enc)["loss"]
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    bt = _batch()
    assert re.predict_hv(bt["rgb"], bt["instruction"]).tolist() == [1, -1]
    m.train()


def test_adapter_resume_weights_and_errors(trained, tiny_dir, tmp_path):
    m, _ = trained
    ckpt = m.save_pretrained(tmp_path / "a")
    fresh = QwenVLM.from_pretrained(tiny_dir)
    fresh.load_pretrained_weights(ckpt)
    for (n1, p1), (n2, p2) in zip(m.model.named_parameters(), fresh.model.named_parameters()):
        if "lora_" in n1:
            assert n1 == n2 and torch.equal(p1, p2)
    other = QwenVLM.from_pretrained(tiny_dir, lora_r=4)
    with pytest.raises((ValueError, RuntimeError)):
        other.load_pretrained_weights(ckpt)
    # an adapter whose base model moved: a clear error, fixed by base_model_path
    moved = tmp_path / "moved_base"
    shutil.copytree(tiny_dir, moved)
    meta = json.loads((ckpt / "config.json").read_text())
    meta["model_path"] = str(tmp_path / "gone")
    (ckpt / "config.json").write_text(json.dumps(meta))
    with pytest.raises(FileNotFoundError, match="base model"):
        QwenVLM.from_pretrained(ckpt)
    assert QwenVLM.from_pretrained(ckpt, base_model_path=moved).config.model_path == str(moved)


def test_malformed_generations_become_empty_prompts(trained, monkeypatch):
    m, _ = trained
    b = _batch()
    garbage = ["<wp>(12,", "\x00\xff<hv>x</hv>"]
    monkeypatch.setattr(m, "generate_text", lambda rgb, qs, n: garbage)
    before = dict(m.parse_failures)
    wps = m.predict_waypoints(b["rgb"], b["instruction"], b["hv"], b["h_star"])
    assert [w.shape for w in wps] == [(0, 2), (0, 2)]
    hv = m.predict_hv(b["rgb"], b["instruction"])
    assert hv.dtype == torch.long and hv.tolist() == [m.config.hv_fallback] * 2
    assert m.parse_failures["waypoints"] == before["waypoints"] + 2
    assert m.parse_failures["hv"] == before["hv"] + 2


def test_bad_inputs_are_clear_errors(tiny_dir, tmp_path):
    with pytest.raises(FileNotFoundError):
        QwenVLM.from_pretrained(tmp_path / "nope")
    bad = tmp_path / "llama"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({"model_type": "llama"}))
    with pytest.raises(ValueError, match="qwen3_vl"):
        QwenVLM.from_pretrained(bad)
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        QwenVLM.from_pretrained(corrupt)
    with pytest.raises(ValueError, match=r"QwenVLMConfig: unknown key\(s\) \['lora_rank'\]"):
        QwenVLM.from_pretrained(tiny_dir, lora_rank=8)
    with pytest.raises(ValueError, match="calls"):
        QwenVLMConfig(calls=("caption",))
    m = QwenVLM.from_pretrained(tiny_dir, cutoff_len=64)
    b = _batch()
    with pytest.raises(ValueError, match="cutoff_len"):
        m(b)
    m.config.cutoff_len = 4096
    with pytest.raises(ValueError, match="uint8"):
        m.predict_hv(b["rgb"].float(), INSTR)
    with pytest.raises(ValueError, match="instruction"):
        m.predict_hv(b["rgb"], INSTR[:1])
    with pytest.raises(ValueError, match="NaN"):
        m({**b, "hv": torch.tensor([float("nan"), 1.0])})
    with pytest.raises(KeyError, match="waypoints"):
        m({k: v for k, v in b.items() if k != "waypoints"})
    with pytest.raises(KeyError, match="instruction"):
        m({k: v for k, v in b.items() if k != "instruction"})
    # ill-defined h^v labels are skipped; a batch with none left is a zero loss, not a crash
    _, ex = m.examples_from_batch({**b, "hv_valid": torch.tensor([False, True])})
    assert [e.call for e in ex] == ["hv", "waypoints", "waypoints"] and ex[0].image == 1
    m.config.calls = ("hv",)
    out = m({**b, "hv_valid": torch.tensor([False, False])})
    assert out["loss"].item() == 0.0 and out["loss"].requires_grad
    m.config.calls = ("hv", "waypoints")
    # task_index lookup instead of strings
    m.config.instructions = ("lift the box with both arms",)
    out = m({**{k: v for k, v in b.items() if k != "instruction"}, "task_index": torch.tensor([0, 0])})
    assert torch.isfinite(out["loss"])


def test_image_processor_without_torchvision(tiny_dir, tmp_path):
    """The one snag handled in hf_compat: a checkpoint naming the torchvision-backed fast processor
    still loads (PIL backend), and matches the saved one bit for bit."""
    d = tmp_path / "fastnamed"
    d.mkdir()
    cfg = json.loads((tiny_dir / "preprocessor_config.json").read_text())
    cfg["image_processor_type"] = "Qwen2VLImageProcessorFast"
    (d / "preprocessor_config.json").write_text(json.dumps(cfg))
    a = hf_compat.load_image_processor(d, max_pixels=4096)
    b = hf_compat.load_image_processor(tiny_dir, max_pixels=4096)
    img = (torch.arange(40 * 56 * 3) % 251).to(torch.uint8).reshape(40, 56, 3).numpy()
    pa, pb = a(images=[img], return_tensors="pt"), b(images=[img], return_tensors="pt")
    assert torch.equal(pa["pixel_values"], pb["pixel_values"])
    assert torch.equal(pa["image_grid_thw"], pb["image_grid_thw"])
    with pytest.raises(FileNotFoundError):
        hf_compat.load_image_processor(tmp_path)
    with pytest.raises(ValueError, match="placeholders"):
        hf_compat.expand_image_tokens("a<|image_pad|>b", "<|image_pad|>", [3, 4])
    assert hf_compat.expand_image_tokens("a<|image_pad|>b", "<|image_pad|>", [3]) == "a" + "<|image_pad|>" * 3 + "b"


def test_shared_training_loop(tiny_dir, tmp_path):
    """The adapter plugs into learners/train.py: a run, its adapter checkpoint, and a resume."""
    train_mod = pytest.importorskip("topovla_ms.learners.train")
    m = QwenVLM.from_pretrained(tiny_dir, lora_dropout=0.0)
    cfg = train_mod.TrainConfig(
        output_dir=str(tmp_path / "run"),
        steps=3,
        batch_size=2,
        lr=1e-3,
        warmup_steps=1,
        progress=False,
        plot=False,
        device="cpu",
        log_every=1,
    )
    res = train_mod.train(m, [_batch()], cfg)
    assert res.step == 3 and res.checkpoint is not None and (res.checkpoint / "adapter").is_dir()
    m2 = QwenVLM.from_pretrained(tiny_dir, lora_dropout=0.0)
    res2 = train_mod.train(m2, [_batch()], train_mod.TrainConfig(**{**to_dict(cfg), "steps": 4}), resume=True)
    assert res2.step == 4 and len(res2.losses) == 1
    loaded = QwenVLM.from_pretrained(tmp_path / "run")
    assert loaded.config.model_path == str(tiny_dir)


def test_llamafactory_recipe(tmp_path):
    import yaml

    from topovla_ms.learners.vlm.llamafactory import LlamaFactoryRecipe, write_llamafactory_yaml

    data = tmp_path / "lf"
    data.mkdir()
    (data / "dataset_info.json").write_text(json.dumps({"topovla_hv": {}, "topovla_waypoints": {}}))
    r = LlamaFactoryRecipe(
        model_name_or_path="/models/Qwen3-VL-8B-Instruct",
        dataset_dir=str(data),
        output_dir="saves/x",
        task="cable_threading",
    )
    d = yaml.safe_load(write_llamafactory_yaml(tmp_path / "train.yaml", r).read_text())
    assert (d["lora_rank"], d["lora_alpha"], d["learning_rate"], d["num_train_epochs"]) == (8, 16, 1e-4, 1.0)
    assert d["per_device_train_batch_size"] * 4 * d["gradient_accumulation_steps"] == 32
    assert (d["cutoff_len"], d["image_max_pixels"], d["fp16"], d["lr_scheduler_type"], d["warmup_ratio"]) == (
        4096,
        262144,
        True,
        "cosine",
        0.1,
    )
    assert d["dataset"] == "topovla_hv,topovla_waypoints" and d["freeze_vision_tower"] is True
    assert LlamaFactoryRecipe("m", str(data), "o", task="box_pickup").learning_rate == 5e-5
    with pytest.raises(ValueError, match="lacks datasets"):
        write_llamafactory_yaml(tmp_path / "t2.yaml", LlamaFactoryRecipe("m", str(data), "o", dataset_name="other"))
    with pytest.raises(FileNotFoundError):
        write_llamafactory_yaml(tmp_path / "t3.yaml", LlamaFactoryRecipe("m", str(tmp_path / "none"), "o"))
    with pytest.raises(ValueError, match="multiple"):
        LlamaFactoryRecipe("m", str(data), "o", num_gpus=3)


def test_import_llamafactory_adapter(trained, tiny_dir, tmp_path):
    """A peft LoRA folder as LLaMA-Factory writes it becomes a loadable checkpoint of ours."""
    from topovla_ms.learners.vlm.llamafactory import import_llamafactory_adapter

    m, _ = trained
    lf_out = tmp_path / "lf_saves"
    m.model.save_pretrained(str(lf_out))  # adapter_config.json + adapter_model.safetensors only
    ckpt = import_llamafactory_adapter(lf_out, tmp_path / "imported", tiny_dir, instructions=INSTR[:1])
    re = QwenVLM.from_pretrained(ckpt)
    b = _batch()
    assert re.predict_hv(b["rgb"], b["instruction"]).tolist() == [1, -1]


def test_llamafactory_command(tmp_path, capsys):
    import argparse

    import yaml

    from topovla_ms.learners.vlm import llamafactory

    p = argparse.ArgumentParser()
    llamafactory.add_arguments(p)
    args = p.parse_args(
        [
            "--model",
            "/m",
            "--data",
            str(tmp_path),
            "--out",
            str(tmp_path / "r.yaml"),
            "--task",
            "cable_threading",
            "--gpus",
            "2",
            "--per-device-batch",
            "4",
            "--no-check",
        ]
    )
    assert llamafactory.run(args) == 0
    d = yaml.safe_load((tmp_path / "r.yaml").read_text())
    assert d["gradient_accumulation_steps"] == 4 and d["learning_rate"] == 1e-4
    assert "global batch 32" in capsys.readouterr().out


def test_batched_generation_matches_single(trained):
    """Left padding + M-RoPE positions: a row's greedy answer does not depend on its batch mates."""
    m, _ = trained
    b = _batch()
    qs = [
        qwen.hv_question("lift the box with both arms"),
        qwen.hv_question("lift the box with both arms, slowly and carefully please"),
    ]
    both = m.generate_text(b["rgb"], qs, 12)
    alone = [m.generate_text(b["rgb"][i : i + 1], qs[i : i + 1], 12)[0] for i in range(2)]
    assert both == alone
    images, ex = m.examples_from_batch(b)
    enc = m.encode(images, ex)
    assert enc["attention_mask"].sum(1).unique().numel() > 1  # rows really have different lengths
    with torch.no_grad():
        m.eval()
        batched = m.loss_on(enc, [e.call for e in ex])
        single = [m.loss_on(m.encode(images, [e]))["loss"] for e in ex]
        m.train()
    # token-mean over the batch equals the token-weighted mean of per-example losses
    n_tok = enc["answer_lens"].float()
    torch.testing.assert_close(batched["loss"], (torch.stack(single) * n_tok).sum() / n_tok.sum(), rtol=1e-4, atol=1e-5)
