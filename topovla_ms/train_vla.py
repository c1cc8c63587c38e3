"""`topovla train-vla`: train (or resume, or fine-tune) a VLA on dataset folders.

Reads a preset (configs/vla/*.yaml: ``policy``, ``model``, ``train``, ``data``), builds the torchrl replay
buffer from the dataset folders (prompts drawn on the sampled images), computes normalisation statistics,
and runs the shared loop of `topovla_ms.learners.train`. Real-world adaptation: ``--init-from CKPT`` with
``--lerobot DIR`` continues from a checkpoint on recordings in the LeRobot v3 format, keeping the
checkpoint's normalisation statistics. ``torchrun --nproc_per_node N -m topovla_ms.cli train-vla ...``
trains with DDP.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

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
DEFAULT_CONFIG = str(Path(__file__).resolve().parents[1] / "configs" / "vla" / "quickstart.yaml")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG, help="YAML preset (default: %(default)s)")
    p.add_argument("--data", nargs="+", help="dataset folders (override data.dirs)")
    p.add_argument("--lerobot", nargs="+", help="LeRobot v3 dataset folders to train on (e.g. real recordings)")
    p.add_argument("--output", help="output folder (override train.output_dir)")
    p.add_argument("--steps", type=int, help="override train.steps")
    p.add_argument("--resume", action="store_true", help="continue from the output folder's latest checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in the output folder")
    p.add_argument("--init-from", help="fine-tune from this checkpoint (fresh optimizer and schedule)")
    add_set_argument(p, "train.steps=2000", what="preset entry (SECTION.KEY)", dest="set")


@dataclass
class VLADataConfig:
    """The ``data`` section of a VLA run (`train_vla`): which frames a batch holds and how they are drawn."""

    dirs: list[str] = field(default_factory=list)  # dataset folders (--data)
    lerobot: list[str] = field(default_factory=list)  # LeRobot v3 folders (--lerobot), e.g. real recordings
    lerobot_share: float | None = None  # LeRobot rows per batch when both kinds are given; None: by their sizes
    sources: list[str] | None = None  # episode sources kept (nominal, correction, continuation); None: all
    success_only: bool = True  # only successful episodes (segments) are read
    draw_prompts: bool = True  # draw the stored prompts (ours or PEEK's) into the sampled images
    stats_batches: int = 16  # batches the normalisation statistics are computed on (fresh runs)
    scratch_dir: str | None = None  # where the loader spills decoded frames; None: memory
    max_waypoints: int = 16  # waypoint slots per frame (zero-padded)
    prompts: Literal["ours", "peek", "none"] = "ours"  # ours: waypoint arrows; peek: PEEK masks + paths
    nominal_share: float | None = None  # fixed share of nominal rows per batch on D_train (`_nominal_mix`)
    # a fine-tuned model's normalisation statistics: its checkpoint's; recomputed on this data; the
    # checkpoint's widened to this data's spread where that is larger (`NormStats.widened`); or widened
    # only where the checkpoint saw a dimension constant (widened_constant: a gripper pi_base never opened)
    stats: Literal["checkpoint", "data", "widened", "widened_constant"] = "checkpoint"

    def __post_init__(self) -> None:
        if self.prompts != "ours" and self.lerobot:
            raise ValueError(
                "lerobot: LeRobot recordings carry the images they were exported with; use them with prompts='ours'"
            )
        if self.nominal_share is not None and not 0.0 < self.nominal_share < 1.0:
            raise ValueError(f"nominal_share must be a number in (0, 1) or null, got {self.nominal_share!r}")


def check_data_section(data: Mapping[str, Any]) -> VLADataConfig:
    """The typed data section (unknown keys, wrong types and bad modes are one ConfigError naming them)."""
    return build(VLADataConfig, data, "data")


def _world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def build_vla_data(
    model_cfg: Any,
    data: Mapping[str, Any],
    batch_size: int,
    seed: int,
    processor_from: Path | None = None,
    widen_stats: bool | Literal["constant"] = False,
):
    """-> (sampler, processor, dataset description). Statistics come from ``processor_from`` (resume /
    fine-tune) when given, else from ``data.stats_batches`` sampled batches; ``widen_stats`` widens
    ``processor_from``'s to those batches' spread (`NormStats.widened`; ``"constant"``: only where the checkpoint
    saw a dimension constant). ``data``: a `VLADataConfig`
    (or its plain mapping)."""
    from topovla_ms.data.loader import LoaderConfig, build_replay_buffer
    from topovla_ms.learners.sources import MixedSampler, TensorDictSampler, lerobot_frames
    from topovla_ms.learners.text import HashTokenizer
    from topovla_ms.learners.vla.processor import Processor

    if not isinstance(data, VLADataConfig):
        data = check_data_section(data)
    size = int(model_cfg.image_size)
    dirs, lerobot = list(data.dirs), list(data.lerobot)
    if not dirs and not lerobot:
        raise ValueError("no training data: give --data dataset folders and/or --lerobot LeRobot folders")
    instructions: list[str] = []
    samplers, sizes, described = [], [], {}
    # when both kinds of data are given, each batch holds a fixed share of LeRobot rows
    share = data.lerobot_share
    counts = (
        MixedSampler.split(batch_size, [1 - float(share), float(share)])
        if dirs and lerobot and share is not None
        else [batch_size, batch_size]
    )
    if dirs:
        loader_cfg = LoaderConfig(
            chunk_size=model_cfg.chunk_size,
            image_size=(size, size),
            batch_size=counts[0],
            sources=tuple(data.sources) if data.sources else None,
            success_only=data.success_only,
            draw_prompts=data.draw_prompts,
            seed=seed,
            scratch_dir=data.scratch_dir,
            max_waypoints=data.max_waypoints,
            prompts=data.prompts,  # peek: the loader packs PEEK labels and draws PEEK's images
        )
        if data.nominal_share is not None:
            buffer, info, mix = _nominal_mix(dirs, loader_cfg, data.nominal_share)
            described.update(mix)
        else:
            buffer, info = build_replay_buffer(dirs, loader_cfg)
        for name, have, want in (
            ("state", info.state_dim, model_cfg.state_dim),
            ("action", info.action_dim, model_cfg.action_dim),
        ):
            if have != want:
                raise ValueError(f"dataset {name} dim {have} != model.{name}_dim {want}")
        instructions = list(info.instructions)
        samplers.append(buffer)
        sizes.append(info.num_frames)
        described.update(episodes=info.num_episodes, frames=info.num_frames)
    if lerobot:
        import torch

        extra = torch.cat(
            [
                lerobot_frames(r, chunk_size=model_cfg.chunk_size, image_size=size, instructions=instructions)
                for r in lerobot
            ],
            0,
        )
        if extra["state"].shape[1] != model_cfg.state_dim or extra["action_chunk"].shape[2] != model_cfg.action_dim:
            raise ValueError(
                f"LeRobot data state/action dims {extra['state'].shape[1]}/{extra['action_chunk'].shape[2]} "
                f"!= model's {model_cfg.state_dim}/{model_cfg.action_dim}"
            )
        samplers.append(TensorDictSampler(extra, counts[1], seed))
        sizes.append(int(extra.batch_size[0]))
        described.update(lerobot_frames=int(extra.batch_size[0]))
    if len(samplers) == 1:
        sampler = samplers[0]
    else:
        share = float(share) if share is not None else sizes[1] / sum(sizes)
        sampler = MixedSampler(samplers, [1 - share, share], batch_size)
        described.update(lerobot_share=share)
    if processor_from is not None:
        base = Processor.from_pretrained(processor_from)
        if base.image_size != size:
            raise ValueError(f"checkpoint processor image size {base.image_size} != model.image_size {size}")
        state_stats, action_stats = base.state_stats, base.action_stats
        if widen_stats:
            data_state, data_action = Processor.compute_stats(sampler.sample() for _ in range(data.stats_batches))
            only = widen_stats == "constant"
            state_stats = state_stats.widened(data_state, only_constant=only)
            action_stats = action_stats.widened(data_action, only_constant=only)
        processor = Processor(size, instructions, base.tokenizer, state_stats, action_stats)
    else:
        n_stats = data.stats_batches
        state_stats, action_stats = Processor.compute_stats(sampler.sample() for _ in range(n_stats))
        processor = Processor(
            size,
            instructions,
            HashTokenizer(model_cfg.text_vocab_size, model_cfg.text_max_len),
            state_stats,
            action_stats,
        )
    described["instructions"] = instructions
    return sampler, processor, described


def _nominal_mix(dirs: list, cfg: Any, share: float):
    """Two buffers, nominal frames and Algorithm 1's (correction + continuation) frames, mixed so that every
    batch holds ``share`` nominal rows, whatever the sizes of D_corr and D_cont.

    Sampled uniformly, D_train's nominal frames get fewer updates than D_nominal's frames got in pi_base's
    run of the same length, and the final VLA loses nominal skill; a fixed share keeps their updates per
    frame comparable. Without any non-nominal episode this is the plain nominal buffer.
    """
    from dataclasses import replace

    from topovla_ms.data.format import SOURCES, Dataset
    from topovla_ms.data.loader import build_replay_buffer
    from topovla_ms.learners.sources import MixedSampler

    allowed = set(cfg.sources or SOURCES)
    aug_sources = tuple(s for s in SOURCES if s != "nominal" and s in allowed)
    has_aug = (
        any(Dataset(d).stored(success_only=cfg.success_only, sources=aug_sources) for d in dirs)
        if aug_sources
        else False
    )
    if "nominal" not in allowed or not has_aug:
        buffer, info = build_replay_buffer(dirs, cfg)
        return buffer, info, {"nominal_share": None}
    n_nom, n_aug = MixedSampler.split(cfg.batch_size, [share, 1.0 - share])
    nom, nom_info = build_replay_buffer(dirs, replace(cfg, sources=("nominal",), batch_size=n_nom))
    aug, aug_info = build_replay_buffer(dirs, replace(cfg, sources=aug_sources, batch_size=n_aug, seed=cfg.seed + 1))
    if list(nom_info.instructions) != list(aug_info.instructions):
        raise ValueError(
            f"nominal and augmentation episodes carry different instructions ({nom_info.instructions} vs "
            f"{aug_info.instructions}); train them with data.nominal_share: null"
        )
    info = replace(
        nom_info,
        num_episodes=nom_info.num_episodes + aug_info.num_episodes,
        num_frames=nom_info.num_frames + aug_info.num_frames,
        episode_files=nom_info.episode_files + aug_info.episode_files,
    )
    return (
        MixedSampler([nom, aug], [share, 1.0 - share], cfg.batch_size),
        info,
        {"nominal_share": share, "nominal_frames": nom_info.num_frames, "augment_frames": aug_info.num_frames},
    )


def check_run(run: Mapping[str, Any] | TrainRunConfig, where: str = "") -> TrainRunConfig:
    """The typed run config of a VLA run, validated whole without touching data or disk: sections, policy,
    the data, train and model sections' keys, types and checks (`learners.train.build_run`)."""
    if not isinstance(run, TrainRunConfig):
        run = build_run(run, VLADataConfig, default_policy="native_vla", where=where)
    from topovla_ms.learners.factory import spec

    if spec(run.policy).kind != "vla":
        raise ConfigError(f"policy {run.policy!r} is not a VLA")
    if run.policy != "native_vla":
        raise ConfigError(
            f"policy {run.policy!r} is an adapter: build it from its local weights and pass it to "
            "topovla_ms.learners.train.train (docs/REAL_BACKBONES.md); this command trains native_vla"
        )
    if not run.data.dirs and not run.data.lerobot:
        raise ConfigError("no training data: give --data dataset folders and/or --lerobot LeRobot folders")
    return run


def train_vla(
    run: Mapping[str, Any] | TrainRunConfig,
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train the VLA described by a run config (`TrainRunConfig`, or its plain form from `load_run_config`).
    An output folder that already holds a run is refused unless ``resume`` (continue it) or ``overwrite``
    (replace it)."""
    from topovla_ms.learners.checkpoint import read_config, resolve_checkpoint
    from topovla_ms.learners.factory import make_config, make_model

    run = check_run(run)
    policy, train_cfg, data = run.policy, run.train, run.data
    check_exists(data.dirs, "data.dirs", kind="dataset folder")
    check_exists(data.lerobot, "data.lerobot", kind="LeRobot folder")
    claim_output_dir(train_cfg.output_dir, resume=resume, overwrite=overwrite)
    stats_from, widen = None, False
    if init_from is not None:
        init_ckpt = resolve_checkpoint(init_from)
        # the checkpoint's architecture; the training-time options (augmentation, loss) are this run's
        fields = {k: v for k, v in read_config(init_ckpt).items() if k != "type"}
        for name in getattr(type(run.model), "TRAINING_FIELDS", ()):
            fields[name] = getattr(run.model, name)
        model_cfg = make_config(policy, fields)
        # data.stats: data -> statistics of this run's data (D_train holds actions far outside D_nominal's
        # spread: Algorithm 1's corrections rotate the gripper, 10-45 nominal std devs; BENCHMARKS "VLA learning")
        stats_from = None if data.stats == "data" else init_ckpt
        widen = {"widened": True, "widened_constant": "constant"}.get(data.stats, False)
    else:
        model_cfg = run.model
        if resume:
            stats_from = find_resume_checkpoint(train_cfg.output_dir)
    if train_cfg.batch_size % _world_size():
        raise ValueError(f"train.batch_size {train_cfg.batch_size} not divisible by {_world_size()} ranks")
    rank = int(os.environ.get("RANK", "0"))
    sampler, processor, described = build_vla_data(
        model_cfg, data, train_cfg.batch_size // _world_size(), train_cfg.seed + rank, stats_from, widen
    )
    import torch

    torch.manual_seed(train_cfg.seed)  # the initial weights are the seed's: two runs of one config agree
    model = make_model(policy, model_cfg)
    return train(
        model,
        sampler,
        train_cfg,
        processor=processor,
        resume=resume,
        init_from=init_from,
        extra_config={"policy": policy, "data": to_dict(data), "dataset": described},
    )


def apply_cli(run: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    if args.data:
        run["data"]["dirs"] = list(args.data)
    if getattr(args, "lerobot", None):
        run["data"]["lerobot"] = list(args.lerobot)
    if args.output:
        run["train"]["output_dir"] = args.output
    if args.steps is not None:
        run["train"]["steps"] = args.steps
    return run


def run(args: argparse.Namespace) -> int:
    cfg = check_run(apply_cli(load_run_config(args.config, args.set), args), where=str(args.config))
    res = train_vla(cfg, resume=args.resume, init_from=args.init_from, overwrite=args.overwrite)
    if res.checkpoint is not None:
        print(f"trained to step {res.step}, last loss {res.last_loss:.4f}; checkpoint: {res.checkpoint}")
    return 0
