"""The one training loop every learner shares, readable top to bottom.

    config in -> data -> model -> loop (AdamW, warm-up + cosine, bf16/fp32 autocast, grad clipping)
              -> checkpoints with their config -> resume -> eval hooks -> loss curve

Any model works that exposes ``forward(batch) -> dict(loss=..., <other scalars>)`` and
``save_pretrained(folder)``; a model may also define ``load_pretrained_weights(folder)`` (adapters with
their own weight format), otherwise ``model.safetensors`` is loaded strictly. ``preprocess(raw_batch,
device)`` (a processor) turns loader batches into model inputs, so normalisation stays out of models.

Multi-GPU: launch the same command with ``torchrun --nproc_per_node N``; the loop reads the
``torch.distributed`` environment, wraps the model in DDP, splits the global batch across ranks and
lets rank 0 log, plot and write checkpoints. Nothing home-made about the parallelism.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from topovla_ms.config import ConfigError, apply_overrides, build, read_yaml, to_dict
from topovla_ms.learners.checkpoint import LATEST_FILE, load_weights, read_config, resolve_checkpoint

TRAIN_CONFIG_FILE = "train_config.json"
TRAIN_STATE_FILE = "train_state.pt"
METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping settings (the model's own config lives with the model)."""

    output_dir: str = "runs/train"  # checkpoints/, metrics.jsonl, loss.png go here
    steps: int = 1000  # optimizer steps in total (a resumed run continues up to this)
    batch_size: int = 32  # global batch; each of N DDP ranks draws batch_size // N
    lr: float = 3e-4  # peak learning rate after warm-up
    min_lr_ratio: float = 0.1  # cosine decays to lr * min_lr_ratio at the last step
    warmup_steps: int = 100  # linear warm-up from 0
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    grad_clip: float = 1.0  # max global grad norm; <= 0 disables clipping
    ema_decay: float = 0.0  # > 0: keep an exponential moving average of the weights (decay warms up to this);
    #                         checkpoints then hold the EMA weights, the ones inference uses (diffusion_policy)
    precision: str = "fp32"  # "fp32" or "bf16" (autocast; weights and optimizer stay fp32)
    seed: int = 0
    device: str = "auto"  # "auto" = this rank's GPU if CUDA is available, else CPU
    num_threads: int = 0  # torch intra-op CPU threads; 0 keeps torch's default (1 is fastest on a busy CPU)
    log_every: int = 10  # steps between metrics.jsonl lines
    save_every: int = 500  # steps between checkpoints (one is always written at the end); 0 = end only
    eval_every: int = 0  # steps between eval-hook calls (also called at the end); 0 = end only
    keep_last: int = 2  # checkpoints kept on disk (oldest pruned); 0 keeps all
    progress: bool = True  # tqdm progress bar on rank 0
    plot: bool = True  # write loss.png at every checkpoint
    ddp_find_unused_parameters: bool = True  # multitask heads may skip parameters in a step

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if self.warmup_steps < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("warmup_steps must be >= 0 and min_lr_ratio in [0, 1]")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")


@dataclass
class TrainResult:
    step: int  # the step training stopped at
    last_loss: float
    checkpoint: Path | None  # newest checkpoint folder (None on non-zero ranks)
    output_dir: Path
    losses: list[float] = field(default_factory=list)  # per-step losses of this invocation


# ------------------------------------------------------------------------------------ distributed
@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the process group when launched by torchrun (``WORLD_SIZE > 1``); a no-op otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _barrier(info: DistInfo) -> None:
    if info.world_size > 1:
        import torch.distributed as dist

        dist.barrier()


def resolve_device(name: str, info: DistInfo) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{info.local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device(f"cuda:{info.local_rank}")
    return dev


# ------------------------------------------------------------------------------------ schedule
def warmup_cosine(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """LR multiplier: linear 0 -> 1 over ``warmup`` steps, then cosine 1 -> ``min_ratio`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """No decay on biases, norms, embeddings and position tables (1-D or named so)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim <= 1 or "embed" in name or name.endswith("pos") or "queries" in name or "query" in name:
            no_decay.append(p)
        else:
            decay.append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


# ------------------------------------------------------------------------------------ data
def _batch_stream(data: Any, per_rank_batch: int, info: DistInfo, seed: int) -> Iterator[Any]:
    """Accepts a sampler (``.sample()``, e.g. a torchrl ReplayBuffer), an iterable (re-iterated when
    exhausted) or a factory ``f(batch_size, rank, world_size, seed)`` returning either."""
    if callable(data) and not hasattr(data, "sample") and not hasattr(data, "__iter__"):
        data = data(per_rank_batch, info.rank, info.world_size, seed)
    if hasattr(data, "sample"):
        while True:
            yield data.sample()
    elif isinstance(data, Iterable):
        while True:
            empty = True
            for b in data:
                empty = False
                yield b
            if empty:
                raise ValueError("the training data yielded no batches")
    else:
        raise TypeError(f"data must be a sampler, an iterable or a factory, got {type(data).__name__}")


# ------------------------------------------------------------------------------------ checkpoints
def _rng_state() -> dict[str, Any]:
    """RNG states as tensors and plain Python values, so ``train_state.pt`` loads with ``weights_only=True``."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "python": {"version": version, "internal": list(internal), "gauss": gauss},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def data_generators(data: Any) -> list[torch.Generator]:
    """The torch generators a data source draws batches with (a torchrl buffer's ``_rng``, a sampler's
    ``generator``, those of a ``MixedSampler``'s ``sources``), in a fixed order: a checkpoint saves their
    states so a resumed run draws the batches an uninterrupted one would."""
    found: list[torch.Generator] = []

    def visit(obj: Any, depth: int) -> None:
        if obj is None or depth > 3:
            return
        for name in ("_rng", "generator"):
            g = getattr(obj, name, None) if name in getattr(obj, "__dict__", {}) else None
            if isinstance(g, torch.Generator) and all(g is not f for f in found):
                found.append(g)
        for name in ("_storage", "sources"):
            child = getattr(obj, "__dict__", {}).get(name)
            for c in child if isinstance(child, (list, tuple)) else [child]:
                visit(c, depth + 1)

    visit(data, 0)
    return found


def _model_config(model: nn.Module) -> dict[str, Any] | None:
    import dataclasses

    cfg = getattr(model, "config", None)
    if cfg is not None and dataclasses.is_dataclass(cfg):
        return to_dict(cfg)
    return cfg.to_dict() if cfg is not None and hasattr(cfg, "to_dict") else None


def _config_defaults(model: nn.Module) -> dict[str, Any]:
    """The model config class's defaults (empty if it has none or cannot be built without arguments)."""
    import dataclasses

    cfg = getattr(model, "config", None)
    if cfg is None or not dataclasses.is_dataclass(cfg):
        return {}
    try:
        return to_dict(type(cfg)())
    except TypeError:
        return {}


def _check_same_config(model: nn.Module, ckpt: Path, fine_tune: bool = False) -> None:
    """A checkpoint whose saved model config differs from the model being trained is a clear error.

    A field the checkpoint's config lacks counts as that field's default: checkpoints saved before a
    field was added (with a default that keeps the old behaviour) still initialise a model that keeps it.
    A fine-tune may change the config class's ``TRAINING_FIELDS`` (augmentation, loss); a resume may not.
    """
    own = _model_config(model)
    if own is None:
        return
    saved = {**_config_defaults(model), **read_config(ckpt)}
    free = {"extra", *(getattr(type(model.config), "TRAINING_FIELDS", ()) if fine_tune else ())}
    diff = sorted(k for k in set(own) | set(saved) if k not in free and own.get(k) != saved.get(k))
    if diff:
        details = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs config {own.get(k)!r}" for k in diff[:6])
        raise ValueError(f"checkpoint {ckpt} was trained with a different model config ({details})")


def load_model_weights(model: nn.Module, ckpt: str | Path, fine_tune: bool = False) -> Path:
    """Load a checkpoint's weights into ``model`` after checking its config matches (``fine_tune``: but for
    its training-time fields)."""
    path = resolve_checkpoint(ckpt)
    _check_same_config(model, path, fine_tune)
    if hasattr(model, "load_pretrained_weights"):
        model.load_pretrained_weights(path)
    else:
        load_weights(model, path)
    return path


def save_checkpoint(
    path: Path,
    model: nn.Module,
    processor: Any,
    cfg: TrainConfig,
    state: Mapping[str, Any],
    extra_config: Mapping[str, Any] | None,
) -> Path:
    """Write a complete checkpoint folder atomically (temp folder, then rename)."""
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save_pretrained(tmp)
    if processor is not None:
        processor.save_pretrained(tmp)
    (tmp / TRAIN_CONFIG_FILE).write_text(
        json.dumps({"train": to_dict(cfg), **dict(extra_config or {})}, indent=1, default=str)
    )
    torch.save(dict(state), tmp / TRAIN_STATE_FILE)
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)
    (path.parent / LATEST_FILE).write_text(path.name)
    return path


def _prune(ckpt_dir: Path, keep: int) -> None:
    if keep <= 0:
        return
    steps = sorted(p for p in ckpt_dir.glob("step_*") if p.is_dir() and not p.name.endswith(".tmp"))
    for old in steps[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def holds_run(output_dir: str | Path) -> bool:
    """Whether ``output_dir`` already holds (part of) a training run: checkpoints or logged metrics."""
    out = Path(output_dir)
    ckpts = out / "checkpoints"
    return (out / METRICS_FILE).is_file() or (ckpts.is_dir() and any(ckpts.iterdir()))


def claim_output_dir(output_dir: str | Path, *, resume: bool, overwrite: bool) -> None:
    """A fresh run never silently replaces an existing one: ``resume`` continues it, ``overwrite`` deletes
    its checkpoints and metrics first; otherwise a ValueError names the folder and the two flags."""
    out = Path(output_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"training output {out} exists and is not a folder")
    for parent in out.parents:  # checked before any data is loaded
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"training output {out}: {parent} is a file, not a folder")
            break
    if resume and overwrite:
        raise ValueError("pass either --resume (continue the run) or --overwrite (replace it), not both")
    if resume or not holds_run(out):
        return
    if not overwrite:
        raise ValueError(
            f"{out} already holds a training run; pass --resume to continue it or --overwrite to replace it"
        )
    shutil.rmtree(out / "checkpoints", ignore_errors=True)
    for name in (METRICS_FILE, PLOT_FILE):
        (out / name).unlink(missing_ok=True)


def read_metrics(metrics_file: str | Path) -> list[dict]:
    """The rows of ``metrics.jsonl``; a torn line (a kill in mid-write, only ever the last one) is skipped."""
    rows = []
    for line in Path(metrics_file).read_text(errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int):
            rows.append(row)
    return rows


def find_resume_checkpoint(output_dir: str | Path) -> Path | None:
    latest = Path(output_dir) / "checkpoints" / LATEST_FILE
    return resolve_checkpoint(latest.parent) if latest.is_file() else None


# ------------------------------------------------------------------------------------ plotting
def plot_loss_curve(metrics_file: str | Path, png: str | Path) -> Path:
    """Training loss (log scale) and learning rate against step, plus eval metrics when logged."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_file)
    train_rows = [r for r in rows if "loss" in r]
    eval_rows = [r for r in rows if any(k.startswith("eval/") for k in r)]
    n_plots = 2 if eval_rows else 1
    fig, axes = plt.subplots(1, n_plots, figsize=(6 * n_plots, 4), squeeze=False)
    ax = axes[0, 0]
    if train_rows:
        steps = [r["step"] for r in train_rows]
        ax.plot(steps, [r["loss"] for r in train_rows], label="train loss (mean per log window)")
        if all(r["loss"] > 0 for r in train_rows):
            ax.set_yscale("log")
        ax2 = ax.twinx()
        ax2.plot(steps, [r["lr"] for r in train_rows], color="tab:orange", alpha=0.5, label="lr")
        ax2.set_ylabel("learning rate")
        ax.legend(handles=ax.get_lines() + ax2.get_lines(), loc="upper right")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("training")
    if eval_rows:
        ax = axes[0, 1]
        keys = sorted({k for r in eval_rows for k in r if k.startswith("eval/")})
        for k in keys:
            pts = [(r["step"], r[k]) for r in eval_rows if k in r]
            ax.plot(*zip(*pts), marker="o", label=k[5:])
        ax.set_xlabel("step")
        ax.set_title("evaluation")
        ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return Path(png)


# ------------------------------------------------------------------------------------ EMA
class WeightEMA:
    """Exponential moving average of a model's floating-point state (parameters and buffers).

    The decay warms up as ``1 - (1 + step)^-0.75`` (diffusion_policy's ``EMAModel`` with inv_gamma 1,
    power 3/4) and is capped at ``max_decay``, so early averages do not drag in the random initialisation.
    ``swapped(model)`` temporarily loads the averaged weights, for saving or evaluating.
    """

    def __init__(self, model: nn.Module, max_decay: float) -> None:
        self.max_decay = float(max_decay)
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items() if v.is_floating_point()}

    def decay(self, step: int) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -0.75))

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        d = self.decay(step)
        for k, v in model.state_dict().items():
            if k in self.shadow:
                self.shadow[k].lerp_(v.detach(), 1.0 - d)

    class _Swap:
        def __init__(self, ema: WeightEMA, model: nn.Module) -> None:
            self.ema, self.model, self.saved = ema, model, None

        def __enter__(self) -> nn.Module:
            sd = self.model.state_dict()
            self.saved = {k: sd[k].detach().clone() for k in self.ema.shadow}
            self.model.load_state_dict(self.ema.shadow, strict=False)
            return self.model

        def __exit__(self, *exc: Any) -> None:
            self.model.load_state_dict(self.saved, strict=False)

    def swapped(self, model: nn.Module) -> WeightEMA._Swap:
        return WeightEMA._Swap(self, model)


class _NoSwap:
    def __init__(self, model: nn.Module) -> None:
        self.model = model

    def __enter__(self) -> nn.Module:
        return self.model

    def __exit__(self, *exc: Any) -> None:
        return None


# ------------------------------------------------------------------------------------ the loop
def train(
    model: nn.Module,
    data: Any,
    cfg: TrainConfig,
    *,
    preprocess: Callable[[Any, torch.device], Any] | None = None,
    processor: Any = None,
    eval_fn: Callable[[nn.Module, int], Mapping[str, float]] | None = None,
    resume: bool | str | Path = False,
    init_from: str | Path | None = None,
    extra_config: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` optimizer steps.

    ``resume``: True continues from ``<output_dir>/checkpoints/latest`` when one exists (a fresh start
    otherwise); a path continues from that checkpoint (which must exist). ``init_from``: start from a
    checkpoint's weights with a fresh optimizer and schedule (fine-tuning on an extra dataset).
    With ``cfg.ema_decay > 0`` the checkpoints, and ``model`` when this returns, hold the EMA weights.
    ``processor`` (with ``save_pretrained``) is written into every checkpoint; ``preprocess`` defaults
    to ``processor.preprocess`` when the processor has one. ``extra_config`` (e.g. the data settings)
    is saved in ``train_config.json``.
    """
    info = init_distributed()
    device = resolve_device(cfg.device, info)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    out = Path(cfg.output_dir)
    ckpt_dir = out / "checkpoints"
    metrics_file = out / METRICS_FILE
    if info.is_main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    if preprocess is None and processor is not None and hasattr(processor, "preprocess"):
        preprocess = processor.preprocess
    if cfg.batch_size % info.world_size:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {info.world_size} ranks")
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed + info.rank)
    np.random.seed((cfg.seed + info.rank) % 2**32)
    random.seed(cfg.seed + info.rank)

    # --- model, optimizer, schedule
    if init_from is not None and resume:
        raise ValueError("pass either init_from (fine-tune from weights) or resume (continue a run), not both")
    if init_from is not None:
        load_model_weights(model, init_from, fine_tune=True)
    model.to(device)
    optimizer = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    )

    # --- resume
    data_gens = data_generators(data)
    step = 0
    elapsed0 = 0.0  # training seconds of earlier invocations (a resumed run's wall clock continues)
    ema: WeightEMA | None = None
    resume_from: Path | None = None
    if resume is True:
        resume_from = find_resume_checkpoint(out)
    elif resume:
        resume_from = resolve_checkpoint(resume)
    if resume_from is not None:
        load_model_weights(model, resume_from)
        state_file = resume_from / TRAIN_STATE_FILE
        if not state_file.is_file():
            raise FileNotFoundError(f"{resume_from} has no {TRAIN_STATE_FILE}; it cannot be resumed (use init_from)")
        try:
            state = torch.load(state_file, map_location="cpu", weights_only=True)
        except Exception as e:  # a truncated or foreign file
            raise ValueError(f"cannot read {state_file}: {e}") from e
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step = int(state["step"])
        elapsed0 = float(state.get("elapsed_s", 0.0))
        if cfg.ema_decay > 0:  # the checkpoint's weights are the average; the raw ones live in the state file
            ema = WeightEMA(model, cfg.ema_decay)
            if "raw_model" not in state:
                raise ValueError(f"{resume_from} was trained without EMA; resume it with train.ema_decay=0")
            model.load_state_dict({k: v.to(device) for k, v in state["raw_model"].items()})
        saved_data_rng = state.get("data_rng") or []
        if len(saved_data_rng) == len(data_gens):
            for g, st in zip(data_gens, saved_data_rng):
                g.set_state(st)
        if info.world_size == 1:
            _set_rng_state(state["rng"])
        else:
            torch.manual_seed(cfg.seed + info.rank + 1000003 * step)
        if info.is_main and metrics_file.is_file():  # drop lines logged after that checkpoint
            kept = [json.dumps(r) for r in read_metrics(metrics_file) if r["step"] <= step]
            metrics_file.write_text("".join(k + "\n" for k in kept))
    elif info.is_main and metrics_file.is_file():
        metrics_file.unlink()
    if cfg.ema_decay > 0 and ema is None:
        ema = WeightEMA(model, cfg.ema_decay)

    net: nn.Module = model
    if info.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.ddp_find_unused_parameters,
        )

    def averaged():  # the weights inference uses: the EMA when there is one
        return ema.swapped(model) if ema is not None else _NoSwap(model)

    def checkpoint(at: int) -> Path | None:
        path = None
        if info.is_main:
            state = {
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "step": at,
                "rng": _rng_state(),
                "world_size": info.world_size,
                "elapsed_s": elapsed0 + time.perf_counter() - t_train,
                "data_rng": [g.get_state() for g in data_gens],
            }
            if ema is not None:
                state["raw_model"] = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            with averaged() as m:
                path = save_checkpoint(ckpt_dir / f"step_{at:07d}", m, processor, cfg, state, extra_config)
            _prune(ckpt_dir, cfg.keep_last)
            if cfg.plot and metrics_file.is_file():
                plot_loss_curve(metrics_file, out / PLOT_FILE)
        _barrier(info)
        return path

    def evaluate(at: int) -> None:
        if eval_fn is None or not info.is_main:
            return
        model.eval()
        with torch.no_grad(), averaged() as m:
            # None (a metric with nothing to measure yet) is left out rather than written as NaN
            metrics = {f"eval/{k}": float(v) for k, v in eval_fn(m, at).items() if v is not None and math.isfinite(v)}
        model.train()
        with metrics_file.open("a") as f:
            f.write(json.dumps({"step": at, **metrics}) + "\n")

    # --- the loop
    per_rank = cfg.batch_size // info.world_size
    batches = _batch_stream(data, per_rank, info, cfg.seed)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16")
    bar = None
    if cfg.progress and info.is_main:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=f"train {type(model).__name__}", dynamic_ncols=True)
    losses: list[float] = []
    last_ckpt = resume_from if info.is_main else None
    last_loss = float("nan")
    t_log, n_log = time.perf_counter(), 0
    window: dict[str, float] = {}
    t_train = time.perf_counter()
    model.train()
    while step < cfg.steps:
        raw = next(batches)
        batch = preprocess(raw, device) if preprocess is not None else raw
        with autocast:
            outputs = net(batch)
        loss = outputs["loss"]
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = (
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            if cfg.grad_clip > 0
            else torch.tensor(float("nan"))
        )
        optimizer.step()
        scheduler.step()
        step += 1
        if ema is not None:
            ema.update(model, step)
        last_loss = float(loss.detach())
        losses.append(last_loss)
        n_log += per_rank * info.world_size
        for k, v in outputs.items():  # window sums: the logged values are means since the last line
            if torch.as_tensor(v).numel() == 1:
                window[k] = window.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{last_loss:.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
        if info.is_main and (step % cfg.log_every == 0 or step == cfg.steps):
            dt = time.perf_counter() - t_log
            n_steps = n_log // (per_rank * info.world_size)
            row = {
                "step": step,
                **{k: v / n_steps for k, v in window.items()},
                "lr": scheduler.get_last_lr()[0],
                "grad_norm": float(grad_norm),
                "samples_per_s": n_log / max(dt, 1e-9),
                "elapsed_s": round(elapsed0 + time.perf_counter() - t_train, 2),
            }
            with metrics_file.open("a") as f:
                f.write(json.dumps(row) + "\n")
            t_log, n_log, window = time.perf_counter(), 0, {}
        if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
            evaluate(step)
        if cfg.save_every and step % cfg.save_every == 0 and step < cfg.steps:
            last_ckpt = checkpoint(step)
    if bar is not None:
        bar.close()
    if losses or resume_from is None:
        evaluate(step)
        last_ckpt = checkpoint(step)
    if ema is not None:  # the trained model is what was saved: the average
        model.load_state_dict(ema.shadow, strict=False)
    return TrainResult(step=step, last_loss=last_loss, checkpoint=last_ckpt, output_dir=out, losses=losses)


# ------------------------------------------------------------------------------------ run configs
@dataclass
class TrainRunConfig:
    """One training run, as `topovla train-vla` / `train-vlm` and the pipeline's training stages read it
    (LeRobot's ``TrainPipelineConfig`` with registered policy configs): ``policy`` names a registered policy
    (`learners.factory.POLICIES`), whose config dataclass types the ``model`` section (`NativeVLAConfig`,
    `NativeVLMConfig`, ...); ``train`` is `TrainConfig`; ``data`` is the command's data dataclass
    (`train_vla.VLADataConfig`, `train_vlm.VLMDataConfig`). Built whole by `build_run`."""

    policy: str
    model: Any
    train: TrainConfig
    data: Any


def load_run_config(path: str | Path | None, sets: Iterable[str] = ()) -> dict[str, Any]:
    """A run preset (``policy``, ``model``, ``train``, ``data`` sections) as plain data, with ``--set
    section.key=value`` overrides applied (values parsed as YAML: ``train.lr=1e-4`` is a float) and every
    section present; `build_run` types and checks it whole."""
    cfg = read_yaml(path) if path is not None else {}
    for section in ("model", "train", "data"):  # before the flags write into them
        if cfg.get(section) is not None and not isinstance(cfg[section], Mapping):
            raise ConfigError(f"{path}: {section}: expected a mapping, got {cfg[section]!r}")
    cfg = apply_overrides(cfg, list(sets))
    for section in ("model", "train", "data"):
        if cfg.get(section) is None:
            cfg[section] = {}
    return cfg


def build_run(run: Mapping[str, Any], data_cls: type, *, default_policy: str, where: str = "") -> TrainRunConfig:
    """The typed `TrainRunConfig` of a plain run config: unknown sections or keys, wrong types and failed
    checks are one `ConfigError` naming the key path (prefixed with ``where``, e.g. the preset file)."""
    from topovla_ms.learners.factory import make_config

    def fail(msg: str) -> ConfigError:
        return ConfigError(f"{where}: {msg}" if where else msg)

    if not isinstance(run, Mapping):
        raise fail(f"a run config must be a mapping, got {type(run).__name__}")
    names = [f.name for f in fields(TrainRunConfig)]
    unknown = sorted(set(run) - set(names))
    if unknown:  # a misspelt section (``trian:``) is an error, not a silent default run
        raise fail(f"unknown top-level section(s) {unknown}; valid: {names}")
    policy = run.get("policy", default_policy)
    if not isinstance(policy, str):
        raise fail(f"policy: expected a string (a policy name), got {policy!r}")
    try:
        train_cfg = build(TrainConfig, _section(run, "train"), "train")
        data = build(data_cls, _section(run, "data"), "data")
        model = make_config(policy, _section(run, "model"))
    except (ConfigError, KeyError) as e:
        raise fail(e.args[0] if isinstance(e, KeyError) else str(e)) from None
    return TrainRunConfig(policy=policy, model=model, train=train_cfg, data=data)


def _section(run: Mapping[str, Any], name: str) -> Any:
    value = run.get(name)
    return {} if value is None else value
