"""The shared training loop: schedule, resume equals an uninterrupted run, fine-tuning, hooks, errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from _learner_synthetic import RepeatSampler, synthetic_examples
from torch import nn

from topovla_ms.config import build
from topovla_ms.learners.checkpoint import save_weights, write_config
from topovla_ms.learners.train import TrainConfig, plot_loss_curve, train, warmup_cosine

pytestmark = pytest.mark.usefixtures("one_thread")


class NoisyRegressor(nn.Module):
    """The loop's whole model protocol: forward(batch) -> dict(loss) and save_pretrained. It draws random
    noise every step, so a resumed run only matches an uninterrupted one if RNG state is restored."""

    def __init__(self, width: int = 8) -> None:
        super().__init__()
        self.width = width
        self.net = nn.Sequential(nn.Linear(32, width), nn.Tanh(), nn.Linear(width, 14))

    def forward(self, batch):
        x = batch["state"] + 0.1 * torch.randn_like(batch["state"])
        pred = self.net(x)
        return {"loss": (pred - batch["action_chunk"][:, 0]).pow(2).mean(), "extra_metric": pred.detach().abs().mean()}

    def save_pretrained(self, path):
        write_config(path, {"type": "noisy_regressor", "width": self.width})
        save_weights(self, path)


def cfg(tmp_path: Path, name: str = "run", **kw) -> TrainConfig:
    base = dict(
        output_dir=str(tmp_path / name), steps=12, lr=1e-2, warmup_steps=3, log_every=2, progress=False, plot=False
    )
    base.update(kw)
    return TrainConfig(**base)


def test_warmup_cosine_schedule():
    assert warmup_cosine(0, 10, 100, 0.1) == pytest.approx(0.1)
    assert warmup_cosine(9, 10, 100, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(10, 10, 100, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(55, 10, 100, 0.1) == pytest.approx(0.55)
    assert warmup_cosine(100, 10, 100, 0.1) == pytest.approx(0.1)
    assert warmup_cosine(5, 0, 10, 0.0) == pytest.approx(0.5)


def test_config_errors():
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp8")
    with pytest.raises(ValueError, match="unknown"):
        build(TrainConfig, {"stepz": 3}, "train")
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=float("nan"))


def test_resume_continues_from_the_step_it_stopped_at_and_matches_an_uninterrupted_run(tmp_path):
    data = synthetic_examples(8)
    torch.manual_seed(1)
    ref = NoisyRegressor()
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    full = train(ref, RepeatSampler(data, 4), cfg(tmp_path, "full"))
    assert full.step == 12

    part = NoisyRegressor()
    part.load_state_dict(init)
    sampler = RepeatSampler(data, 4)
    with pytest.raises(_Crash):  # the run dies at step 7, after its step-6 checkpoint
        train(part, _CrashAfter(sampler, 6), cfg(tmp_path, "split", save_every=6))
    assert (tmp_path / "split" / "checkpoints" / "latest").read_text() == "step_0000006"
    resumed = NoisyRegressor()  # fresh weights: everything must come from the checkpoint
    second = train(resumed, sampler, cfg(tmp_path, "split"), resume=True)
    assert second.step == 12 and len(second.losses) == 6
    assert second.losses == pytest.approx(full.losses[6:], rel=1e-5, abs=1e-7)
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v)
    rows = [json.loads(l) for l in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6, 8, 10, 12]
    assert "extra_metric" in rows[0] and "samples_per_s" in rows[0]
    # resuming a finished run trains no further
    again = train(NoisyRegressor(), sampler, cfg(tmp_path, "split"), resume=True)
    assert again.step == 12 and again.losses == []


class _Crash(RuntimeError):
    pass


class _CrashAfter:
    def __init__(self, sampler, n):
        self.sampler, self.n = sampler, n

    def sample(self):
        if self.n == 0:
            raise _Crash("simulated crash")
        self.n -= 1
        return self.sampler.sample()


def test_resume_errors(tmp_path):
    data = synthetic_examples(4)
    with pytest.raises(FileNotFoundError):
        train(NoisyRegressor(), [data], cfg(tmp_path), resume=tmp_path / "missing")
    first = train(NoisyRegressor(), [data], cfg(tmp_path, steps=2))
    (first.checkpoint / "train_state.pt").write_bytes(b"truncated")
    with pytest.raises(ValueError, match="cannot read"):
        train(NoisyRegressor(), [data], cfg(tmp_path, steps=4), resume=True)
    with pytest.raises(ValueError, match="different model config"):
        train(_Configured(16), [data], cfg(tmp_path, "other", steps=2), init_from=_save_configured(tmp_path, 8))
    with pytest.raises(ValueError, match="not both"):
        train(NoisyRegressor(), [data], cfg(tmp_path), resume=True, init_from=tmp_path / "run")


class _Cfg:
    def __init__(self, width):
        self.width = width

    def to_dict(self):
        return {"type": "configured", "width": self.width}


class _Configured(NoisyRegressor):
    def __init__(self, width):
        super().__init__(width)
        self.config = _Cfg(width)


def _save_configured(tmp_path, width):
    m = _Configured(width)
    write_config(tmp_path / f"c{width}", m.config.to_dict())
    save_weights(m, tmp_path / f"c{width}")
    return tmp_path / f"c{width}"


def test_init_from_fine_tunes_with_a_fresh_schedule(tmp_path):
    data = synthetic_examples(8)
    base = train(NoisyRegressor(), [data], cfg(tmp_path, "base", steps=40))
    tuned = train(NoisyRegressor(), [data], cfg(tmp_path, "tuned", steps=4, log_every=1), init_from=tmp_path / "base")
    assert tuned.step == 4  # a new run: steps count from 0
    # it started from the trained weights: its first loss is near the base run's final level
    assert tuned.losses[0] < 0.5 * base.losses[0]
    rows = [json.loads(l) for l in (tmp_path / "tuned" / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["step"] == 1 and rows[0]["lr"] == pytest.approx(1e-2 * 2 / 3)  # fresh warm-up


def test_eval_hook_pruning_and_plot(tmp_path):
    data = synthetic_examples(4)
    calls = []

    def eval_fn(model, step):
        assert not model.training
        calls.append(step)
        return {"score": float(step)}

    res = train(
        NoisyRegressor(),
        [data],
        cfg(tmp_path, steps=9, eval_every=3, save_every=3, keep_last=2, plot=True),
        eval_fn=eval_fn,
    )
    assert calls == [3, 6, 9]
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("step_*"))
    assert ckpts == ["step_0000006", "step_0000009"]
    assert (tmp_path / "run" / "checkpoints" / "latest").read_text() == "step_0000009"
    assert res.checkpoint.name == "step_0000009"
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000
    png = plot_loss_curve(tmp_path / "run" / "metrics.jsonl", tmp_path / "again.png")
    assert png.stat().st_size > 1000


def test_bad_data_and_divergence_are_errors(tmp_path):
    with pytest.raises(ValueError, match="no batches"):
        train(NoisyRegressor(), [], cfg(tmp_path))
    with pytest.raises(TypeError, match="sampler"):
        train(NoisyRegressor(), 42, cfg(tmp_path))
    data = synthetic_examples(4)
    data["state"][0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite loss"):
        train(NoisyRegressor(), [data], cfg(tmp_path))


def _ddp_worker(rank, world, out, port):
    import os

    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = NoisyRegressor()
    train(
        model,
        RepeatSampler(synthetic_examples(8), 2, seed=rank),
        TrainConfig(output_dir=out, steps=4, batch_size=4, warmup_steps=1, progress=False, plot=False, log_every=1),
    )
    torch.save(model.state_dict(), f"{out}/rank{rank}.pt")
    import torch.distributed as dist

    dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_ranks_keep_identical_weights(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_worker, args=(2, str(tmp_path), port), nprocs=2, join=True)
    a, b = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    assert (tmp_path / "checkpoints" / "step_0000004" / "model.safetensors").is_file()
