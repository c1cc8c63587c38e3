"""The CPU VLA recipe's training-time pieces: random-shift augmentation (training only, seeded), EMA weights
(checkpointed, resumable), and the nominal share of D_train batches."""

from __future__ import annotations

import pytest
import torch
from _learner_synthetic import RepeatSampler, synthetic_examples, write_dataset
from test_train import NoisyRegressor, _Crash, _CrashAfter, cfg

from topovla_ms.learners.checkpoint import load_weights
from topovla_ms.learners.layers import random_shift
from topovla_ms.learners.train import TRAIN_STATE_FILE, WeightEMA, train
from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
from topovla_ms.learners.vla.modeling_native import NativeVLA

pytestmark = pytest.mark.usefixtures("one_thread")


def test_random_shift_moves_whole_images_by_at_most_pad_pixels_and_is_seeded():
    img = torch.zeros(16, 1, 12, 12)
    img[:, 0, 6, 5] = 1.0  # one bright pixel per image
    torch.manual_seed(0)
    a = random_shift(img, 2)
    torch.manual_seed(0)
    b = random_shift(img, 2)
    assert torch.equal(a, b)  # reproducible under the training loop's seed
    assert torch.equal(random_shift(img, 0), img)
    moved = set()
    for k in range(16):
        ((y, x),) = torch.nonzero(a[k, 0]).tolist()  # still exactly one bright pixel: a translation, no blur
        assert abs(y - 6) <= 2 and abs(x - 5) <= 2 and a[k].sum() == 1
        moved.add((y - 6, x - 5))
    assert len(moved) > 3  # offsets differ between the images of a batch
    with pytest.raises(ValueError, match="image_shift"):
        NativeVLAConfig(image_size=32, encoder_channels=(16, 32), dim=64, image_shift=16)


def test_image_shift_applies_in_training_only():
    torch.manual_seed(0)
    c = dict(image_size=32, encoder_channels=(16, 32), dim=64, heads=4, context_depth=1, expert_depth=1)
    shifted, plain = NativeVLA(NativeVLAConfig(**c, image_shift=3)), NativeVLA(NativeVLAConfig(**c))
    plain.load_state_dict(shifted.state_dict())
    batch = {"image": torch.rand(4, 3, 32, 32), "state": torch.randn(4, 32), "text_ids": torch.randint(1, 100, (4, 24))}
    shifted.eval(), plain.eval()
    ctx_a, _ = shifted.encode_context(batch)
    ctx_b, _ = plain.encode_context(batch)
    torch.testing.assert_close(ctx_a, ctx_b)  # inference never sees the augmentation
    shifted.train()
    ctx_train, _ = shifted.encode_context(batch)
    assert not torch.allclose(ctx_train, ctx_a)


def test_ema_checkpoints_hold_the_average_and_resume_matches_an_uninterrupted_run(tmp_path):
    data = synthetic_examples(8)
    torch.manual_seed(1)
    ref = NoisyRegressor()
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    full = train(ref, RepeatSampler(data, 4), cfg(tmp_path, "full", ema_decay=0.9))
    state = torch.load(full.checkpoint / TRAIN_STATE_FILE, weights_only=True)
    saved = NoisyRegressor()
    load_weights(saved, full.checkpoint)
    # the checkpoint (and the returned model) hold the EMA weights; the raw ones live in the train state
    for k, v in saved.state_dict().items():
        torch.testing.assert_close(ref.state_dict()[k], v)
        assert not torch.allclose(state["raw_model"][k], v)

    part = NoisyRegressor()
    part.load_state_dict(init)
    sampler = RepeatSampler(data, 4)
    with pytest.raises(_Crash):
        train(part, _CrashAfter(sampler, 6), cfg(tmp_path, "split", save_every=6, ema_decay=0.9))
    resumed = NoisyRegressor()
    second = train(resumed, sampler, cfg(tmp_path, "split", ema_decay=0.9), resume=True)
    assert second.losses == pytest.approx(full.losses[6:], rel=1e-5, abs=1e-7)
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v)
    rows = (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()
    assert all('"elapsed_s"' in r for r in rows)


def test_ema_decay_warms_up_and_is_capped():
    ema = WeightEMA(torch.nn.Linear(2, 2), 0.99)
    d = [ema.decay(s) for s in (0, 1, 10, 100, 10_000)]
    assert d[0] == 0.0 and d == sorted(d) and d[-1] == 0.99


def test_nominal_share_fixes_the_nominal_rows_of_every_batch(tmp_path):
    from topovla_ms.learners.factory import make_config
    from topovla_ms.train_vla import build_vla_data, check_data_section

    root = write_dataset(tmp_path / "d", episodes=6, T=12)  # nominal, correction, continuation, ...
    model_cfg = make_config("native_vla", dict(image_size=32, encoder_channels=[16, 32], dim=32, heads=2))
    data = {"dirs": [str(root)], "nominal_share": 0.75, "draw_prompts": False, "stats_batches": 2}
    check_data_section(data)
    sampler, _, described = build_vla_data(model_cfg, data, batch_size=8, seed=0)
    assert described["nominal_share"] == 0.75 and described["nominal_frames"] == 24
    assert described["augment_frames"] == 48 and described["frames"] == 72
    prompted = torch.zeros(8)
    for _ in range(30):
        b = sampler.sample()
        assert b.batch_size[0] == 8
        prompted += (b["waypoints_len"] > 0).float()
    assert prompted[:6].sum() == 0 and prompted[6:].sum() > 0  # 6 nominal rows first, then Algorithm 1's
    with pytest.raises(ValueError, match="nominal_share"):
        check_data_section({"nominal_share": 1.5})


def test_widened_stats_keep_the_checkpoint_where_the_data_fit(tmp_path):
    from topovla_ms.learners.factory import make_config
    from topovla_ms.learners.vla.processor import NormStats, Processor
    from topovla_ms.train_vla import build_vla_data

    a = NormStats(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.0]))  # std floored to 1e-3
    w = a.widened(NormStats(torch.tensor([5.0, 5.0]), torch.tensor([0.5, 2.0])))
    assert w.mean.tolist() == [0.0, 1.0] and w.std.tolist() == [1.0, 2.0]
    # only_constant: a dimension the checkpoint saw move keeps its spread even where the data's is wider
    c = NormStats(torch.zeros(2), torch.tensor([0.1, 0.0])).widened(NormStats(torch.zeros(2), torch.ones(2)), True)
    assert c.std.tolist() == pytest.approx([0.1, 1.0])
    with pytest.raises(ValueError, match="widen"):
        a.widened(NormStats(torch.zeros(3), torch.ones(3)))

    root = write_dataset(tmp_path / "d", episodes=6, T=12)
    model_cfg = make_config("native_vla", dict(image_size=32, encoder_channels=[16, 32], dim=32, heads=2))
    data = {"dirs": [str(root)], "draw_prompts": False, "stats_batches": 2}
    _, own, _ = build_vla_data(model_cfg, data, batch_size=8, seed=0)
    # a "checkpoint" whose action spread is the data's in the first half of the dims, ~0 in the rest
    d = own.action_stats.dim
    narrow = torch.cat([own.action_stats.std[: d // 2] * 4, torch.zeros(d - d // 2)])
    ckpt = Processor(
        own.image_size, own.instructions, own.tokenizer, own.state_stats, NormStats(own.action_stats.mean + 1, narrow)
    )
    ckpt.save_pretrained(tmp_path / "ckpt")
    _, kept, _ = build_vla_data(model_cfg, data, batch_size=8, seed=0, processor_from=tmp_path / "ckpt")
    _, wide, _ = build_vla_data(
        model_cfg, data, batch_size=8, seed=0, processor_from=tmp_path / "ckpt", widen_stats=True
    )
    torch.testing.assert_close(kept.action_stats.std, ckpt.action_stats.std)
    torch.testing.assert_close(wide.action_stats.mean, ckpt.action_stats.mean)  # the checkpoint's centre
    torch.testing.assert_close(wide.action_stats.std[: d // 2], ckpt.action_stats.std[: d // 2])
    assert (wide.action_stats.std[d // 2 :] > 1e-2).all()  # widened to the data where the checkpoint is narrower
    _, const, _ = build_vla_data(
        model_cfg, data, batch_size=8, seed=0, processor_from=tmp_path / "ckpt", widen_stats="constant"
    )
    torch.testing.assert_close(const.action_stats.std, wide.action_stats.std)  # here every narrow dim is constant
    torch.testing.assert_close(const.state_stats.std, kept.state_stats.std)  # the state's spread fits the data


def test_loss_balance_gives_every_prompt_kind_the_same_pull():
    """With loss_balance='prompt_kind' a kind whose errors are 10^4 times larger (Algorithm 1's corrections
    under pi_base's statistics) pulls no harder than the nominal rows; 'none' is the plain mean."""
    from topovla_ms.learners.vla.modeling_native import balanced_by_kind

    err = torch.tensor([[0.1, 0.1], [0.2, 0.2], [1e3, 2e3], [3e3, 4e3]], requires_grad=True)
    w = torch.tensor([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 0.0]])  # one padded step
    kind = torch.tensor([0, 0, 1, 1])
    loss = balanced_by_kind(err, w, kind)
    assert loss.item() == pytest.approx(1.0)
    (g,) = torch.autograd.grad(loss, err)
    # d/d err of L_k / sg(L_k), halved over two kinds: w / (n_k L_k) / 2 -- the rows' share of their kind's loss
    l0, l1 = 0.15, (1e3 + 2e3 + 3e3) / 3
    torch.testing.assert_close(g[:2], torch.full((2, 2), 1 / (4 * l0) / 2))
    torch.testing.assert_close(g[2:], w[2:] / (3 * l1) / 2)
    # the per-row pull on each kind's own scale is what matters: relative to its kind's loss, equal
    assert (g[:2] * l0).sum().item() == pytest.approx((g[2:] * l1).sum().item())
    # power 0: the kinds' plain means; 0.5: each kind's term is sqrt(L_k)
    assert balanced_by_kind(err, w, kind, 0.0).item() == pytest.approx((l0 + l1) / 2)
    assert balanced_by_kind(err, w, kind, 0.5).item() == pytest.approx((l0**0.5 + l1**0.5) / 2)
    with pytest.raises(ValueError, match="loss_balance_power"):
        NativeVLAConfig(loss_balance_power=1.5)
    with pytest.raises(KeyError, match="prompt_kind"):
        balanced_by_kind(err, w, None)
    with pytest.raises(ValueError, match="loss_balance"):
        NativeVLAConfig(loss_balance="source")
    # the model's training loss uses it; its logged mse stays the plain mean
    torch.manual_seed(0)
    c = dict(image_size=32, encoder_channels=(16, 32), dim=64, heads=4, context_depth=1, expert_depth=1)
    model = NativeVLA(NativeVLAConfig(**c, loss_balance="prompt_kind"))
    batch = {
        "image": torch.rand(4, 3, 32, 32),
        "state": torch.randn(4, 32),
        "text_ids": torch.randint(1, 100, (4, 24)),
        "action": torch.randn(4, 10, 14) * torch.tensor([1.0, 1.0, 100.0, 100.0])[:, None, None],
        "action_is_pad": torch.zeros(4, 10, dtype=torch.bool),
        "prompt_kind": kind,
    }
    out = model(batch)
    assert out["loss"].item() == pytest.approx(1.0) and out["mse"].item() > 100


def test_a_fine_tune_takes_its_training_options_and_the_checkpoints_architecture(tmp_path):
    """`train-vla --init-from` with `--set model.loss_balance=...` trains with it (it used to be dropped
    silently: the whole model section came from the checkpoint); an architecture override is not a
    fine-tune's to make, and a resume may not change even a training option."""
    from topovla_ms.learners.checkpoint import read_config, resolve_checkpoint
    from topovla_ms.train_vla import train_vla

    root = write_dataset(tmp_path / "d", episodes=4, T=12)
    model = dict(image_size=32, encoder_channels=[16, 32], dim=32, heads=2, context_depth=1, expert_depth=1)
    train_cfg = dict(steps=2, batch_size=4, log_every=1, save_every=2, num_threads=1, warmup_steps=0)
    data = dict(dirs=[str(root)], draw_prompts=False, stats_batches=1)

    def run(out, model_over=None, **kw):
        cfg = dict(policy="native_vla", model={**model, **(model_over or {})}, data=data)
        return train_vla({**cfg, "train": {**train_cfg, "output_dir": str(tmp_path / out)}}, **kw)

    import dataclasses

    assert set(NativeVLAConfig.TRAINING_FIELDS) <= {f.name for f in dataclasses.fields(NativeVLAConfig)}
    run("base")
    base = tmp_path / "base"
    run("tuned", {"loss_balance": "prompt_kind", "dim": 64}, init_from=base)
    saved = read_config(resolve_checkpoint(tmp_path / "tuned"))
    assert saved["loss_balance"] == "prompt_kind" and saved["dim"] == 32  # this run's loss, the checkpoint's width
    lines = (tmp_path / "tuned" / "metrics.jsonl").read_text().splitlines()
    assert all('"loss": 1.0' in ln for ln in lines)  # the balanced loss (each kind L_k / sg(L_k))
    with pytest.raises(ValueError, match="loss_balance"):
        run("tuned", {"loss_balance": "none"}, resume=True)
