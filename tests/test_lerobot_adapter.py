"""pi0 / pi0.5 through LeRobot with a tiny random-weight configuration built offline.

The LeRobot tests need the optional environment (`make setup-lerobot`, then
`.venv-lerobot/bin/python -m pytest -q tests/test_lerobot_adapter.py`); elsewhere they are skipped with
the reason printed, and only the environment-free parts (config validation, statistics, the error that
says how to get LeRobot) run.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from topovla_ms.config import build, to_dict
from topovla_ms.learners.vla import lerobot_pi0 as lp
from topovla_ms.learners.vla.lerobot_pi0 import LeRobotPiConfig, compute_stats
from topovla_ms.policies import PolicyObservation, VLAPolicy

needs_lerobot = pytest.mark.skipif(
    not lp.lerobot_available(),
    reason="LeRobot 0.6 is not installed in this interpreter: run `make setup-lerobot` and "
    "`.venv-lerobot/bin/python -m pytest -q tests/test_lerobot_adapter.py`",
)
S, A, H = 32, 14, 10
INSTR = "lift the box with both arms"


pytestmark = pytest.mark.usefixtures("one_thread_module")


def _stats():
    g = torch.Generator().manual_seed(0)
    return compute_stats(torch.randn(64, S, generator=g), torch.randn(64, A, generator=g))


def _batch(n: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(n, H, dtype=torch.bool)
    pad[-1, 6:] = True  # the last sample's chunk runs past its episode's end
    return dict(
        rgb=torch.randint(0, 256, (n, 48, 64, 3), dtype=torch.uint8, generator=g),
        state=torch.randn(n, S, generator=g),
        action_chunk=torch.randn(n, H, A, generator=g).clamp(-1, 1),
        action_is_pad=pad,
        task_index=torch.zeros(n, dtype=torch.long),
    )


def _obs(b: dict) -> PolicyObservation:
    return PolicyObservation(rgb=b["rgb"], state=b["state"], instruction=[INSTR] * b["rgb"].shape[0])


# ------------------------------------------------------------------------------- no LeRobot needed
def test_config_and_stats_validation():
    assert LeRobotPiConfig().lora_rank_backbone == 16 and LeRobotPiConfig().lora_rank_expert == 32
    assert LeRobotPiConfig().chunk_size == 10 and LeRobotPiConfig().image_size == 224
    with pytest.raises(ValueError, match="variant"):
        LeRobotPiConfig(variant="pi1")
    with pytest.raises(ValueError, match="32"):
        LeRobotPiConfig(action_dim=40)
    with pytest.raises(ValueError, match="unknown"):
        build(LeRobotPiConfig, {"lora_rank": 4})
    st = _stats()
    assert set(st) == {"observation.state", "action"}
    assert len(st["action"]["q99"]) == A and all(hi > lo for hi, lo in zip(st["action"]["q99"], st["action"]["q01"]))
    with pytest.raises(ValueError, match="NaN"):
        compute_stats(torch.full((4, S), float("nan")), torch.zeros(4, A))


@pytest.mark.skipif(lp.lerobot_available(), reason="LeRobot is installed here")
def test_without_lerobot_the_error_says_how_to_get_it():
    with pytest.raises(ImportError, match="setup-lerobot"):
        lp.LeRobotPiPolicy(LeRobotPiConfig(tiny=True), _stats())


# ------------------------------------------------------------------------------- LeRobot
@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    if not lp.lerobot_available():
        pytest.skip("LeRobot not installed")
    return lp.build_tiny_pretrained(tmp_path_factory.mktemp("pi0_base"), "pi0", image_size=64)


def _cfg(base: Path, **kw) -> LeRobotPiConfig:
    d = dict(
        tiny=True,
        image_size=64,
        pretrained_path=str(base),
        tokenizer_path=str(base / "tokenizer"),
        instructions=(INSTR,),
    )
    return LeRobotPiConfig(**{**d, **kw})


@needs_lerobot
def test_lora_layout(base):
    p = lp.LeRobotPiPolicy(_cfg(base), _stats())
    assert isinstance(p, VLAPolicy) and p.chunk_size == H
    ranks = {}
    for n, w in p.named_parameters():
        if w.requires_grad and "lora_A" in n:
            ranks.setdefault("expert" if "gemma_expert" in n else "backbone", set()).add(w.shape[0])
        if "vision_tower" in n:
            assert not w.requires_grad
    assert ranks == {"backbone": {16}, "expert": {32}}
    trained_full = {n.split(".")[-4] for n, w in p.named_parameters() if w.requires_grad and "modules_to_save" in n}
    assert {"state_proj", "action_in_proj", "action_out_proj"} <= trained_full
    frozen_base = [n for n, w in p.named_parameters() if "language_model" in n and "base_layer" in n]
    assert frozen_base and not any(dict(p.named_parameters())[n].requires_grad for n in frozen_base)


@needs_lerobot
def test_training_lowers_loss_and_masks_padding(base):
    torch.manual_seed(0)
    p = lp.LeRobotPiPolicy(_cfg(base), _stats())
    b = _batch()

    def held_loss() -> float:  # the same flow times and noise draws before and after training
        with torch.no_grad():
            vals = []
            for seed in range(4):
                torch.manual_seed(100 + seed)
                vals.append(p(b)["loss"].item())
        return sum(vals) / len(vals)

    before = held_loss()
    opt = torch.optim.AdamW(p.trainable_parameters(), lr=3e-3)
    for _ in range(40):
        out = p(b)
        out["loss"].backward()
        opt.step()
        opt.zero_grad()
    assert held_loss() < 0.8 * before
    assert abs(float(out["pad_fraction"]) - 4 / 20) < 1e-6

    # the loss averages over real chunk steps only: per-step losses of 1 there and 100 on padding give 1
    def fake_forward(*args):
        actions = args[-3]
        out = torch.ones(actions.shape[0], H, actions.shape[-1])
        out[-1, 6:] = 100.0
        return out

    p.policy.model.forward = fake_forward
    assert p(b)["loss"].item() == pytest.approx(1.0)


@needs_lerobot
@pytest.mark.parametrize("adapter_only", [True, False])
def test_checkpoint_round_trip_identical_actions(base, tmp_path, adapter_only):
    p = lp.LeRobotPiPolicy(_cfg(base), _stats())
    b = _batch()
    opt = torch.optim.AdamW(p.trainable_parameters(), lr=1e-2)
    for _ in range(2):  # move the LoRA weights away from their zero init
        p(b)["loss"].backward()
        opt.step()
        opt.zero_grad()
    a = p.act(_obs(b), generator=torch.Generator().manual_seed(3))
    assert a.shape == (2, H, A) and torch.isfinite(a).all()
    ckpt = p.save_pretrained(tmp_path / "ckpt", adapter_only=adapter_only)
    assert json.loads((ckpt / "config.json").read_text())["type"] == "lerobot_pi"
    q = lp.LeRobotPiPolicy.from_pretrained(ckpt)
    torch.testing.assert_close(q.act(_obs(b), generator=torch.Generator().manual_seed(3)), a, rtol=1e-4, atol=1e-4)
    if adapter_only:
        fresh = lp.LeRobotPiPolicy(_cfg(base), _stats())
        fresh.load_pretrained_weights(ckpt)
        torch.testing.assert_close(
            fresh.act(_obs(b), generator=torch.Generator().manual_seed(3)), a, rtol=1e-4, atol=1e-4
        )


@needs_lerobot
def test_pi05_variant(tmp_path):
    base05 = lp.build_tiny_pretrained(tmp_path / "pi05", "pi05", image_size=64)
    p = lp.LeRobotPiPolicy(_cfg(base05, variant="pi05"), _stats())
    out = p(_batch())
    out["loss"].backward()
    assert torch.isfinite(out["loss"])
    assert p.act(_obs(_batch())).shape == (2, H, A)


@needs_lerobot
def test_clear_errors(base, tmp_path):
    with pytest.raises(ValueError, match="stats"):
        lp.LeRobotPiPolicy(_cfg(base), None)
    bad = _stats()
    bad["action"]["mean"] = bad["action"]["mean"][:3]
    with pytest.raises(ValueError, match="14 values"):
        lp.LeRobotPiPolicy(_cfg(base), bad)
    with pytest.raises(FileNotFoundError, match="LeRobot policy folder"):
        lp.LeRobotPiPolicy(_cfg(base, pretrained_path=str(tmp_path / "missing")), _stats())
    with pytest.raises(FileNotFoundError):
        lp.LeRobotPiPolicy.from_pretrained(tmp_path / "nope")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text(json.dumps({"type": "native_vla"}))
    with pytest.raises(ValueError, match="lerobot_pi"):
        lp.LeRobotPiPolicy.from_pretrained(tmp_path / "other")
    p = lp.LeRobotPiPolicy(_cfg(base), _stats())
    b = _batch()
    with pytest.raises(ValueError, match="NaN"):
        p({**b, "state": torch.full((2, S), float("nan"))})
    with pytest.raises(ValueError, match="action chunk"):
        p({**b, "action_chunk": b["action_chunk"][:, :5]})
    with pytest.raises(KeyError, match="instruction"):
        p({k: v for k, v in b.items() if k != "task_index"})
    random_base = lp.LeRobotPiPolicy(_cfg(base, pretrained_path=""), _stats())
    with pytest.raises(ValueError, match="random"):
        random_base.save_pretrained(tmp_path / "x", adapter_only=True)


def _make_lerobot_dataset(root: Path, episodes: int = 2, length: int = 12) -> Path:
    """A LeRobot v3 dataset written offline with LeRobot's own writer (our export's keys)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {
        "observation.images.scene": {"dtype": "image", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (S,), "names": None},
        "action": {"dtype": "float32", "shape": (A,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/tiny", fps=20, features=feats, root=root, use_videos=False)
    g = torch.Generator().manual_seed(0)
    for _ in range(episodes):
        for t in range(length):
            ds.add_frame(
                {
                    "observation.images.scene": torch.randint(
                        0, 256, (48, 64, 3), dtype=torch.uint8, generator=g
                    ).numpy(),
                    "observation.state": torch.randn(S, generator=g).numpy(),
                    "action": (torch.ones(A) * t / length).numpy(),
                    "task": INSTR,
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@needs_lerobot
def test_fine_tune_from_checkpoint_on_lerobot_dataset(base, tmp_path):
    """Real-world adaptation path: continue from a checkpoint on a small LeRobot-format dataset, through
    the shared training loop, then resume."""
    train = pytest.importorskip("topovla_ms.learners.train")
    root = _make_lerobot_dataset(tmp_path / "real")
    ds = lp.lerobot_dataset(root, chunk_size=H)
    item = ds[len(ds) - 1]
    assert item["action"].shape == (H, A) and item["action_is_pad"][1:].all()  # last frame: chunk padded
    stats = lp.dataset_stats(ds)
    first = lp.LeRobotPiPolicy(_cfg(base), stats)
    ckpt0 = first.save_pretrained(tmp_path / "sim_ckpt")
    model = lp.LeRobotPiPolicy(_cfg(base), stats)
    cfg = train.TrainConfig(
        output_dir=str(tmp_path / "run"),
        steps=3,
        batch_size=4,
        lr=1e-3,
        warmup_steps=1,
        progress=False,
        plot=False,
        device="cpu",
        log_every=1,
    )
    res = train.train(model, lp.lerobot_batches(ds, 4), cfg, init_from=ckpt0)
    assert res.step == 3 and all(torch.isfinite(torch.tensor(res.losses)))
    assert (res.checkpoint / "adapter").is_dir() and (res.checkpoint / "stats.json").is_file()
    again = lp.LeRobotPiPolicy(_cfg(base), stats)
    res2 = train.train(again, lp.lerobot_batches(ds, 4), train.TrainConfig(**{**to_dict(cfg), "steps": 4}), resume=True)
    assert res2.step == 4 and len(res2.losses) == 1
    loaded = lp.LeRobotPiPolicy.from_pretrained(tmp_path / "run")
    assert loaded.act(_obs(_batch())).shape == (2, H, A)


@needs_lerobot
def test_trains_on_our_lerobot_export(base, tmp_path):
    """`topovla export --format lerobot` output (v3.0, mp4 frames) read by LeRobot and trained on."""
    pytest.importorskip(
        "h5py", reason="reading episode folders needs h5py (in .venv-lerobot since setup-lerobot adds it)"
    )
    from topovla_ms.data.export_lerobot import LeRobotExportConfig, export_lerobot
    from topovla_ms.data.format import DatasetWriter
    from topovla_ms.data.synthetic import synthetic_episode

    w = DatasetWriter(tmp_path / "src", {})
    for i, source in enumerate(("nominal", "correction")):
        w.add(synthetic_episode(12, seed=i, source=source, image_size=(48, 64)), index=i)
    export_lerobot(tmp_path / "src", tmp_path / "lerobot", LeRobotExportConfig(image_size=(64, 64)))
    ds = lp.lerobot_dataset(tmp_path / "lerobot", chunk_size=H)
    assert len(ds) == 24 and ds[0]["observation.images.scene"].shape == (3, 64, 64)
    p = lp.LeRobotPiPolicy(_cfg(base), lp.dataset_stats(ds))
    out = p(next(lp.lerobot_batches(ds, 4)))
    out["loss"].backward()
    assert torch.isfinite(out["loss"]) and any(w.grad is not None for w in p.trainable_parameters())
