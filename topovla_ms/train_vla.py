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
from pathlib import Path
from typing import Any

from topovla_ms.learners.train import (
    TrainConfig,
    TrainResult,
    check_run_sections,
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
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override any preset entry")


DATA_KEYS = {
    "dirs",
    "lerobot",
    "lerobot_share",
    "sources",
    "success_only",
    "draw_prompts",
    "stats_batches",
    "scratch_dir",
    "max_waypoints",
    "prompts",
    "nominal_share",
    "stats",
}


def check_data_section(data: Mapping[str, Any]) -> None:
    """Unknown keys are errors, so a typo (or an unsupported mode) never silently trains something else."""
    unknown = set(data) - DATA_KEYS
    if unknown:
        raise ValueError(f"unknown data keys {sorted(unknown)}; known: {sorted(DATA_KEYS)}")
    prompts = data.get("prompts", "ours")
    if prompts not in ("ours", "peek", "none"):
        raise ValueError(
            f"data.prompts must be 'ours' (waypoint arrows), 'peek' (PEEK masks + paths) or 'none', got {prompts!r}"
        )
    if prompts != "ours" and data.get("lerobot"):
        raise ValueError("LeRobot recordings carry the images they were exported with; use them with prompts='ours'")
    if data.get("stats", "checkpoint") not in ("checkpoint", "data"):
        raise ValueError(
            f"data.stats must be 'checkpoint' (a fine-tuned model keeps its checkpoint's normalisation "
            f"statistics) or 'data' (recomputed on this run's data), got {data.get('stats')!r}"
        )
    share = data.get("nominal_share")
    if share is not None and not (isinstance(share, (int, float)) and 0.0 < float(share) < 1.0):
        raise ValueError(f"data.nominal_share must be a number in (0, 1) or null, got {share!r}")


def _world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def build_vla_data(
    model_cfg: Any, data: Mapping[str, Any], batch_size: int, seed: int, processor_from: Path | None = None
):
    """-> (sampler, processor, dataset description). Statistics come from ``processor_from`` (resume /
    fine-tune) when given, else from ``data.stats_batches`` sampled batches."""
    from topovla_ms.data.loader import LoaderConfig, build_replay_buffer
    from topovla_ms.learners.sources import MixedSampler, TensorDictSampler, lerobot_frames
    from topovla_ms.learners.text import HashTokenizer
    from topovla_ms.learners.vla.processor import Processor

    size = int(model_cfg.image_size)
    dirs, lerobot = list(data.get("dirs") or []), list(data.get("lerobot") or [])
    if not dirs and not lerobot:
        raise ValueError("no training data: give --data dataset folders and/or --lerobot LeRobot folders")
    instructions: list[str] = []
    samplers, sizes, described = [], [], {}
    # when both kinds of data are given, each batch holds a fixed share of LeRobot rows
    share = data.get("lerobot_share")
    counts = (
        MixedSampler.split(batch_size, [1 - float(share), float(share)])
        if dirs and lerobot and share is not None
        else [batch_size, batch_size]
    )
    if dirs:
        sources = data.get("sources")
        loader_cfg = LoaderConfig(
            chunk_size=model_cfg.chunk_size,
            image_size=(size, size),
            batch_size=counts[0],
            sources=tuple(sources) if sources else None,
            success_only=bool(data.get("success_only", True)),
            draw_prompts=bool(data.get("draw_prompts", True)),
            seed=seed,
            scratch_dir=data.get("scratch_dir"),
            max_waypoints=int(data.get("max_waypoints", 16)),
            prompts=data.get("prompts", "ours"),  # peek: the loader packs PEEK labels and draws PEEK's images
        )
        if data.get("nominal_share") is not None:
            buffer, info, mix = _nominal_mix(dirs, loader_cfg, float(data["nominal_share"]))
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
        processor = Processor(size, instructions, base.tokenizer, base.state_stats, base.action_stats)
    else:
        n_stats = int(data.get("stats_batches", 16))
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


def check_run(run: Mapping[str, Any], where: str = "run config") -> tuple[str, TrainConfig]:
    """Validate a whole VLA run config without touching data or disk: sections, policy, data keys, the
    train section's and (unless fine-tuning) the model section's keys and types. -> (policy, TrainConfig)."""
    from topovla_ms.learners.factory import make_config, spec

    check_run_sections(run, where)
    policy = run.get("policy", "native_vla")
    if spec(policy).kind != "vla":
        raise ValueError(f"policy {policy!r} is not a VLA")
    if policy != "native_vla":
        raise ValueError(
            f"policy {policy!r} is an adapter: build it from its local weights and pass it to "
            "topovla_ms.learners.train.train (docs/REAL_BACKBONES.md); this command trains native_vla"
        )
    data = run.get("data") or {}
    check_data_section(data)
    if not data.get("dirs") and not data.get("lerobot"):
        raise ValueError("no training data: give --data dataset folders and/or --lerobot LeRobot folders")
    train_cfg = TrainConfig.from_dict(run.get("train") or {})
    make_config(policy, run.get("model") or {})
    return policy, train_cfg


def train_vla(
    run: Mapping[str, Any], *, resume: bool = False, init_from: str | Path | None = None, overwrite: bool = False
) -> TrainResult:
    """Train the VLA described by a run config (see `load_run_config`). An output folder that already
    holds a run is refused unless ``resume`` (continue it) or ``overwrite`` (replace it)."""
    from topovla_ms.learners.checkpoint import read_config, resolve_checkpoint
    from topovla_ms.learners.factory import make_config, make_model

    policy, train_cfg = check_run(run)
    claim_output_dir(train_cfg.output_dir, resume=resume, overwrite=overwrite)
    stats_from = None
    if init_from is not None:
        init_ckpt = resolve_checkpoint(init_from)
        model_dict = {k: v for k, v in read_config(init_ckpt).items() if k != "type"}  # the checkpoint's architecture
        # data.stats: data -> statistics of this run's data (D_train holds actions far outside D_nominal's
        # spread: Algorithm 1's corrections rotate the gripper, 10-45 nominal std devs; BENCHMARKS "VLA learning")
        stats_from = None if run["data"].get("stats") == "data" else init_ckpt
    else:
        model_dict = dict(run["model"])
        if resume:
            stats_from = find_resume_checkpoint(train_cfg.output_dir)
    model_cfg = make_config(policy, model_dict)
    if train_cfg.batch_size % _world_size():
        raise ValueError(f"train.batch_size {train_cfg.batch_size} not divisible by {_world_size()} ranks")
    rank = int(os.environ.get("RANK", "0"))
    sampler, processor, described = build_vla_data(
        model_cfg, run["data"], train_cfg.batch_size // _world_size(), train_cfg.seed + rank, stats_from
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
        extra_config={"policy": policy, "data": dict(run["data"]), "dataset": described},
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
    cfg = apply_cli(load_run_config(args.config, args.set), args)
    res = train_vla(cfg, resume=args.resume, init_from=args.init_from, overwrite=args.overwrite)
    if res.checkpoint is not None:
        print(f"trained to step {res.step}, last loss {res.last_loss:.4f}; checkpoint: {res.checkpoint}")
    return 0
