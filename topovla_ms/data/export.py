"""`topovla export`: a dataset folder -> LeRobot v3.0 (VLA fine-tuning) or LLaMA-Factory sharegpt (VLM)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from topovla_ms.config import add_set_argument


def add_arguments(p: argparse.ArgumentParser) -> None:
    # flags left unset keep the --config file's value, else the export config's default
    p.add_argument(
        "--config",
        help="YAML with the format's export config fields (LeRobotExportConfig / LlamaFactoryExportConfig)",
    )
    add_set_argument(p, "crf=23 (lerobot) or --set image_format=jpg", what="export config field")
    p.add_argument("--format", required=True, choices=("lerobot", "llamafactory"))
    p.add_argument("--data", required=True, nargs="+", type=Path, help="one or more dataset folders")
    p.add_argument("--out", required=True, type=Path, help="output folder (must be empty or absent)")
    p.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="resize images (LeRobot default 224 224; LLaMA-Factory default: recorded size)",
    )
    p.add_argument("--sources", nargs="+", default=None, choices=("nominal", "correction", "continuation"))
    p.add_argument("--include-failed", action="store_true", help="also export stored failed episodes")
    p.add_argument("--no-prompts", action="store_true", help="LeRobot: do not draw prompts into the frames")
    p.add_argument(
        "--lerobot-version",
        default=None,
        choices=("v3.0", "v2.1"),
        help="LeRobot: v3.0 (current LeRobot, default) or v2.1 (openpi's pinned LeRobot)",
    )
    p.add_argument("--every", type=int, default=None, help="LLaMA-Factory: keep every n-th observation (default 1)")
    p.add_argument("--name", default=None, help="LLaMA-Factory: dataset name prefix (default topovla)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")


def config_from_args(args: argparse.Namespace) -> Any:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given, as the format's export
    config (`config.load_config`: unknown keys and wrong types are one line naming them)."""
    from topovla_ms.config import load_config, to_dict

    if args.format == "lerobot":
        from topovla_ms.data.export_lerobot import LeRobotExportConfig as cls

        flags = {"version": args.lerobot_version, "draw_prompts": False if args.no_prompts else None}
    else:
        from topovla_ms.data.export_llamafactory import LlamaFactoryExportConfig as cls

        flags = {"name": args.name, "every": args.every}
    flags.update(
        image_size=list(args.image_size) if args.image_size else None,
        success_only=False if args.include_failed else None,
        sources=list(args.sources) if args.sources else None,
        overwrite=True if args.overwrite else None,
    )
    cfg = load_config(cls, args.config, list(args.overrides))
    given = {k: v for k, v in flags.items() if v is not None}
    return load_config(cls, {**to_dict(cfg), **given}) if given else cfg


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.format == "lerobot":
        from topovla_ms.data.export_lerobot import export_lerobot

        info = export_lerobot(args.data, args.out, cfg)
        print(
            f"LeRobot {info['codebase_version']} dataset in {args.out}: {info['total_episodes']} episodes, "
            f"{info['total_frames']} frames, {info['total_tasks']} tasks"
        )
    else:
        from topovla_ms.data.export_llamafactory import export_llamafactory

        counts = export_llamafactory(args.data, args.out, cfg)
        print(f"LLaMA-Factory sharegpt data in {args.out}: {json.dumps(counts)}")
    return 0
