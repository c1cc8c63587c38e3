"""`topovla export`: a dataset folder -> LeRobot v3.0 (VLA fine-tuning) or LLaMA-Factory sharegpt (VLM)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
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
        default="v3.0",
        choices=("v3.0", "v2.1"),
        help="LeRobot: v3.0 (current LeRobot) or v2.1 (openpi's pinned LeRobot)",
    )
    p.add_argument("--every", type=int, default=1, help="LLaMA-Factory: keep every n-th observation")
    p.add_argument("--name", default="topovla", help="LLaMA-Factory: dataset name prefix")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")


def run(args: argparse.Namespace) -> int:
    sources = tuple(args.sources) if args.sources else None
    if args.format == "lerobot":
        from topovla_ms.data.export_lerobot import LeRobotExportConfig, export_lerobot

        cfg = LeRobotExportConfig(
            version=args.lerobot_version,
            image_size=tuple(args.image_size) if args.image_size else (224, 224),
            draw_prompts=not args.no_prompts,
            success_only=not args.include_failed,
            sources=sources,
            overwrite=args.overwrite,
        )
        info = export_lerobot(args.data, args.out, cfg)
        print(
            f"LeRobot {info['codebase_version']} dataset in {args.out}: {info['total_episodes']} episodes, "
            f"{info['total_frames']} frames, {info['total_tasks']} tasks"
        )
    else:
        from topovla_ms.data.export_llamafactory import LlamaFactoryExportConfig, export_llamafactory

        cfg = LlamaFactoryExportConfig(
            name=args.name,
            every=args.every,
            image_size=tuple(args.image_size) if args.image_size else None,
            success_only=not args.include_failed,
            sources=sources,
            overwrite=args.overwrite,
        )
        counts = export_llamafactory(args.data, args.out, cfg)
        print(f"LLaMA-Factory sharegpt data in {args.out}: {json.dumps(counts)}")
    return 0
