"""`topovla train-vlm`: train the VLM's two calls (h^v recognition, waypoint prediction) on dataset folders.

Frames come from the same torchrl replay buffer as the VLA, *without* prompts drawn (the VLM sees the raw
observation). Each frame is both an h^v example and a waypoint example (ground-truth h^v as input; empty
waypoints for nominal frames). Real-world adaptation: ``data.real_labels`` (or ``--real-images DIR
--real-labels FILE``) mixes human-labelled h^v images into every batch at ``share`` (paper: ~5%). With
``data.val_dirs`` (held-out configurations) the eval hook logs h^v accuracy and waypoint error in pixels.
``data.hv_frames: {dirs, share}`` mixes in h^v-only rows from simulator-labelled folders (e.g. sampled
configurations, ``topovla_ms.vlm_eval.sample_configurations``). ``data.balance: hv`` samples every h^v
class equally often: in D_train the frames with h^v != h* are the
few before each correction (~20 % at quickstart scale), and a uniformly sampled VLM learns the majority.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from topovla_ms.config import ConfigError, add_set_argument, build, check_exists, to_dict
from topovla_ms.learners.train import (
    TrainResult,
    TrainRunConfig,
    build_run,
    claim_output_dir,
    find_resume_checkpoint,
    load_run_config,
    train,
)

# the repository's preset (an editable install), so the command works from any directory
DEFAULT_CONFIG = str(Path(__file__).resolve().parents[1] / "configs" / "vlm" / "quickstart.yaml")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG, help="YAML preset (default: %(default)s)")
    p.add_argument("--data", nargs="+", help="dataset folders (override data.dirs)")
    p.add_argument("--val", nargs="+", help="held-out dataset folders for the eval hook (override data.val_dirs)")
    p.add_argument("--real-images", help="folder of human-labelled real images")
    p.add_argument("--real-labels", help="CSV/JSONL of labels for --real-images (image,hv[,instruction][,h_star])")
    p.add_argument("--output", help="output folder (override train.output_dir)")
    p.add_argument("--steps", type=int, help="override train.steps")
    p.add_argument("--resume", action="store_true", help="continue from the output folder's latest checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in the output folder")
    p.add_argument("--init-from", help="fine-tune from this checkpoint (fresh optimizer and schedule)")
    add_set_argument(p, "train.steps=2000", what="preset entry (SECTION.KEY)", dest="set")


@dataclass
class HvFramesConfig:
    """``data.hv_frames``: h^v-only rows from simulator-labelled folders (e.g. sampled configurations)."""

    dirs: list[str]
    share: float = 0.25  # of every batch

    def __post_init__(self) -> None:
        if not self.dirs:
            raise ValueError("dirs: give at least one folder")
        if not 0.0 < self.share < 1.0:
            raise ValueError(f"share must lie in (0, 1), got {self.share}")


@dataclass
class RealLabelsConfig:
    """``data.real_labels``: human-labelled h^v images (real-world adaptation), mixed into every batch."""

    folder: str  # the images
    labels: str  # CSV/JSONL: image,hv[,instruction][,h_star]
    share: float = 0.05  # of every batch (paper: ~5 %)
    instruction: str | None = None  # for rows without one
    h_star: int | None = None  # for rows without one

    def __post_init__(self) -> None:
        if not 0.0 < self.share < 1.0:
            raise ValueError(f"share must lie in (0, 1), got {self.share}")


@dataclass
class VLMDataConfig:
    """The ``data`` section of a VLM run (`train_vlm`)."""

    dirs: list[str] = field(default_factory=list)  # dataset folders (--data)
    val_dirs: list[str] = field(default_factory=list)  # held-out folders for the eval hook (--val)
    val_samples: int = 256  # frames of the validation batch
    sources: list[str] | None = None  # episode sources kept; None: all
    success_only: bool = True
    real_labels: RealLabelsConfig | None = None
    scratch_dir: str | None = None
    targets: Literal["waypoints", "peek"] = "waypoints"  # h^v + our waypoints, or PEEK paths + masking points
    balance: Literal["hv"] | None = None  # None: uniform frames; hv: every h^v class equally often
    hv_frames: HvFramesConfig | None = None

    def __post_init__(self) -> None:
        if self.targets == "peek" and (self.real_labels or self.val_dirs):
            raise ValueError("real_labels and val_dirs apply to the h^v/waypoint VLM, not to PEEK targets")
        if self.targets == "peek" and self.hv_frames:
            raise ValueError("hv_frames trains the h^v call; it does not apply to PEEK targets")
        extra = (self.real_labels.share if self.real_labels else 0.0) + (
            self.hv_frames.share if self.hv_frames else 0.0
        )
        if extra >= 1.0:
            raise ValueError(f"real_labels.share + hv_frames.share must stay below 1, got {extra}")


def check_data_section(data: Mapping[str, Any]) -> VLMDataConfig:
    """The typed data section (unknown keys, wrong types and bad modes are one ConfigError naming them)."""
    return build(VLMDataConfig, data, "data")


def _buffer(
    dirs, size: int, batch_size: int, data: VLMDataConfig, seed: int, model_cfg: Any, balance: str | None = None
):
    """Unprompted frames (the VLM sees the raw observation); PEEK targets add the loader's packed PEEK labels.
    ``balance="hv"`` draws every h^v class equally often (validation buffers stay uniform)."""
    from topovla_ms.data.loader import LoaderConfig, build_replay_buffer

    sources = data.sources
    peek = data.targets == "peek"
    extra = (
        dict(
            prompts="peek",
            peek_max_paths=model_cfg.max_paths,
            peek_max_path_points=model_cfg.max_path_points,
            peek_max_mask_points=model_cfg.max_mask_points,
        )
        if peek
        else {}
    )
    return build_replay_buffer(
        dirs,
        LoaderConfig(
            chunk_size=1,
            image_size=(size, size),
            batch_size=batch_size,
            draw_prompts=False,
            sources=tuple(sources) if sources else None,
            success_only=data.success_only,
            seed=seed,
            scratch_dir=data.scratch_dir,
            max_waypoints=model_cfg.max_waypoints,
            balance_key=balance,
            **extra,
        ),
    )


@torch.no_grad()
def vlm_metrics(model, processor, batch, image_hw: tuple[int, int]) -> dict[str, float | None]:
    """h^v accuracy, waypoint-count accuracy and mean waypoint error in pixels (on frames whose
    predicted count matches; a pixel is measured at the dataset's image size ``image_hw``), for the
    waypoint call fed the true h^v and fed the predicted one."""
    device = next(model.parameters()).device
    inputs = processor.preprocess(batch, device)
    hv, _ = model.predict_hv(inputs)
    out = {"hv_acc": float((hv.cpu() == batch["hv"].cpu()).float().mean())}
    n_true = batch["waypoints_len"].cpu()
    scale = torch.tensor([image_hw[1], image_hw[0]], dtype=torch.float32)
    # "": the waypoint call given the ground-truth h^v (as trained); "_chained": given f_hv's prediction,
    # as deployed
    for suffix, hv_in in (("", batch["hv"]), ("_chained", hv)):
        preds = model.predict_waypoints(inputs, hv_in, batch["h_star"])
        count_ok = torch.tensor([p.shape[0] for p in preds]) == n_true
        out[f"count_acc{suffix}"] = float(count_ok.float().mean())
        errs = [
            ((p - batch["waypoints"][i, : p.shape[0]].cpu()) * scale).norm(dim=-1).mean()
            for i, p in enumerate(preds)
            if count_ok[i] and p.shape[0] > 0
        ]
        out[f"waypoint_px{suffix}"] = float(torch.stack(errs).mean()) if errs else None  # none counted right
    return out


def build_vlm_data(
    model_cfg: Any, data: Mapping[str, Any], batch_size: int, seed: int, processor_from: Path | None = None
):
    """-> (sampler, processor, eval_fn or None, dataset description). ``data``: a `VLMDataConfig` (or its
    plain mapping)."""
    from topovla_ms.learners.sources import MixedSampler, TensorDictSampler, load_hv_frames, load_hv_labels
    from topovla_ms.learners.text import HashTokenizer
    from topovla_ms.learners.vla.processor import Processor

    if not isinstance(data, VLMDataConfig):
        data = check_data_section(data)
    size = int(model_cfg.image_size)
    dirs = list(data.dirs)
    if not dirs:
        raise ValueError("no training data: give --data dataset folders")
    real, hv_frames = data.real_labels, data.hv_frames
    share = real.share if real else 0.0
    hv_share = hv_frames.share if hv_frames else 0.0
    shares = [1 - share - hv_share, share, hv_share]
    counts = MixedSampler.split(batch_size, shares)
    buffer, info = _buffer(dirs, size, counts[0], data, seed, model_cfg, balance=data.balance)
    if data.targets == "peek":
        from topovla_ms.learners.sources import PEEK_KEYS

        missing = [k for k in PEEK_KEYS if k not in buffer.sample().keys()]
        if missing:
            raise ValueError(
                f"PEEK targets need the packed PEEK labels {list(PEEK_KEYS)} in the training "
                f"batches; the dataset's batches lack {missing}"
            )
    instructions = list(info.instructions)
    described: dict[str, Any] = {"episodes": info.num_episodes, "frames": info.num_frames}
    if data.balance:
        counts_by_class = buffer.sampler.class_counts(buffer.storage)
        described["balanced_over"] = {data.balance: {str(k): v for k, v in counts_by_class.items()}}
    sampler: Any = buffer
    sources: list[Any] = [buffer, None, None]
    if real:
        extra = load_hv_labels(
            real.folder,
            real.labels,
            image_size=size,
            instructions=instructions,
            hv_values=model_cfg.hv_values,
            default_instruction=real.instruction,
            default_h_star=real.h_star,
        )
        sources[1] = TensorDictSampler(extra, counts[1], seed)
        described.update(real_examples=int(extra.batch_size[0]), real_share=share)
    if hv_frames:
        frames = load_hv_frames(
            hv_frames.dirs, image_size=size, instructions=instructions, hv_values=model_cfg.hv_values
        )
        sources[2] = TensorDictSampler(frames, counts[2], seed + 2)
        hv_counts = torch.unique(frames["hv"], return_counts=True)
        described.update(
            hv_frames=int(frames.batch_size[0]),
            hv_frames_share=hv_share,
            hv_frames_classes={str(int(v)): int(c) for v, c in zip(*hv_counts)},
        )
    if real or hv_frames:
        keep = [i for i, src in enumerate(sources) if src is not None]
        sampler = MixedSampler([sources[i] for i in keep], [shares[i] for i in keep], batch_size)
    eval_fn: Callable | None = None
    if processor_from is not None:
        base = Processor.from_pretrained(processor_from)
        processor = Processor(size, instructions, base.tokenizer)
    else:
        processor = Processor(size, instructions, HashTokenizer(model_cfg.text_vocab_size, model_cfg.text_max_len))
    val_dirs = list(data.val_dirs)
    if val_dirs:
        val_buffer, val_info = _buffer(val_dirs, size, data.val_samples, data, seed + 1, model_cfg)
        val_batch = val_buffer.sample()
        # the validation buffer numbers its instructions itself: map them into the training table
        remap = torch.tensor([_index_of(instructions, t) for t in val_info.instructions])
        val_batch["task_index"] = remap[val_batch["task_index"]]
        processor = Processor(size, instructions, processor.tokenizer)
        recorded_hw = tuple(val_info.image_size)
        eval_fn = lambda model, step: vlm_metrics(model, processor, val_batch, recorded_hw)
        described.update(val_frames=val_info.num_frames)
    described["instructions"] = instructions
    return sampler, processor, eval_fn, described


def _index_of(items: list[str], item: str) -> int:
    if item not in items:
        items.append(item)
    return items.index(item)


def check_run(run: Mapping[str, Any] | TrainRunConfig, where: str = "") -> TrainRunConfig:
    """The typed run config of a VLM run, validated whole without touching data or disk; the PEEK VLM's
    data section is completed (``targets: peek``) and ``native_vlm`` with PEEK targets is the PEEK VLM."""
    if not isinstance(run, TrainRunConfig):
        run = dict(run)
        policy = run.get("policy", "native_vlm")
        data = run.get("data") or {}
        targets = data.get("targets") if isinstance(data, Mapping) else None
        if policy == "native_peek_vlm" and targets is None:  # the PEEK VLM trains on PEEK targets
            run["data"] = {**data, "targets": "peek"}
        elif policy == "native_peek_vlm" and targets != "peek":
            raise ConfigError(
                f"policy native_peek_vlm predicts PEEK paths and masks; data.targets={targets!r} does not fit"
            )
        elif policy == "native_vlm" and targets == "peek":  # the PEEK baseline's VLM on the same architecture
            run["policy"] = "native_peek_vlm"
        run = build_run(run, VLMDataConfig, default_policy="native_vlm", where=where)
    from topovla_ms.learners.factory import spec

    if spec(run.policy).kind != "vlm":
        raise ConfigError(f"policy {run.policy!r} is not a VLM")
    if run.policy not in ("native_vlm", "native_peek_vlm"):
        raise ConfigError(
            f"policy {run.policy!r} is an adapter: build it from its local weights and pass it to "
            "topovla_ms.learners.train.train (docs/REAL_BACKBONES.md); this command trains native_vlm"
        )
    if not run.data.dirs:
        raise ConfigError("no training data: give --data dataset folders")
    return run


def train_vlm(
    run: Mapping[str, Any] | TrainRunConfig,
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train the VLM described by a run config (`TrainRunConfig` or its plain form). An output folder that
    already holds a run is refused unless ``resume`` (continue it) or ``overwrite`` (replace it)."""
    from topovla_ms.learners.checkpoint import read_config, resolve_checkpoint
    from topovla_ms.learners.factory import make_config, make_model

    run = check_run(run)
    policy, train_cfg, data = run.policy, run.train, run.data
    for key, paths in (("data.dirs", data.dirs), ("data.val_dirs", data.val_dirs)):
        check_exists(paths, key, kind="dataset folder")
    if data.hv_frames:
        check_exists(data.hv_frames.dirs, "data.hv_frames.dirs", kind="folder")
    if data.real_labels:
        check_exists(data.real_labels.folder, "data.real_labels.folder", kind="image folder")
        check_exists(data.real_labels.labels, "data.real_labels.labels", kind="labels file")
    claim_output_dir(train_cfg.output_dir, resume=resume, overwrite=overwrite)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if train_cfg.batch_size % world:
        raise ValueError(f"train.batch_size {train_cfg.batch_size} not divisible by {world} ranks")
    proc_from = None
    if init_from is not None:
        proc_from = resolve_checkpoint(init_from)
        model_cfg = make_config(policy, {k: v for k, v in read_config(proc_from).items() if k != "type"})
    else:
        model_cfg = run.model
        if resume:
            proc_from = find_resume_checkpoint(train_cfg.output_dir)
    rank = int(os.environ.get("RANK", "0"))
    sampler, processor, eval_fn, described = build_vlm_data(
        model_cfg, data, train_cfg.batch_size // world, train_cfg.seed + rank, proc_from
    )
    torch.manual_seed(train_cfg.seed)  # the initial weights are the seed's: two runs of one config agree
    model = make_model(policy, model_cfg)
    return train(
        model,
        sampler,
        train_cfg,
        processor=processor,
        eval_fn=eval_fn,
        resume=resume,
        init_from=init_from,
        extra_config={"policy": policy, "data": to_dict(data), "dataset": described},
    )


def run(args: argparse.Namespace) -> int:
    cfg = load_run_config(args.config, args.set)
    if args.data:
        cfg["data"]["dirs"] = list(args.data)
    if args.val:
        cfg["data"]["val_dirs"] = list(args.val)
    if args.real_images or args.real_labels:
        if not (args.real_images and args.real_labels):
            raise ValueError("--real-images and --real-labels go together")
        cfg["data"]["real_labels"] = {
            **(cfg["data"].get("real_labels") or {}),
            "folder": args.real_images,
            "labels": args.real_labels,
        }
    if args.output:
        cfg["train"]["output_dir"] = args.output
    if args.steps is not None:
        cfg["train"]["steps"] = args.steps
    run = check_run(cfg, where=str(args.config))
    res = train_vlm(run, resume=args.resume, init_from=args.init_from, overwrite=args.overwrite)
    if res.checkpoint is not None:
        print(f"trained to step {res.step}, last loss {res.last_loss:.4f}; checkpoint: {res.checkpoint}")
    return 0
