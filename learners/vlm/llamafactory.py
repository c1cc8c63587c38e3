"""A LLaMA-Factory training YAML with the paper's VLM settings, for users who fine-tune Qwen3-VL at scale.

LLaMA-Factory does not install beside our stack (it pins older transformers/peft and needs torchvision),
so it is an export target, not a dependency: ``topovla export --format llamafactory`` writes the data
(``dataset_info.json`` with ``{name}_hv`` and ``{name}_waypoints``), this module writes the recipe, and
``llamafactory-cli train <yaml>`` runs it in LLaMA-Factory's own environment. The resulting LoRA adapter
is a peft folder that :class:`~topovla_ms.learners.vlm.qwen.QwenVLM` can load after
:func:`import_llamafactory_adapter` wraps it in our checkpoint layout.

Paper settings (Sec. VI): LoRA rank 8 / alpha 16, one epoch, global batch 32, 4,096-token context,
at most 262,144 image pixels, FP16, cosine schedule with 10% warm-up; learning rate 5e-5 for Box Pickup
and 1e-4 for Cable Threading. Rope Pulling has no VLM in the paper; it gets Cable Threading's rate.
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from topovla_ms.config import add_set_argument, to_dict

PAPER_LR = {"box_pickup": 5e-5, "cable_threading": 1e-4, "rope_pulling": 1e-4}


@dataclass
class LlamaFactoryRecipe:
    """Everything the YAML says; defaults are the paper's."""

    model_name_or_path: str  # local Qwen3-VL-8B-Instruct folder (or hub id where the user has access)
    dataset_dir: str  # the `topovla export --format llamafactory` output folder
    output_dir: str = "saves/topovla-qwen3vl-lora"  # LLaMA-Factory's output folder
    task: str = "box_pickup"  # picks the learning rate
    dataset_name: str = "topovla"  # the export's name: datasets {name}_hv and {name}_waypoints
    calls: tuple[str, ...] = ("hv", "waypoints")
    learning_rate: float | None = None  # None: the paper's rate for `task`
    lora_rank: int = 8
    lora_alpha: int = 16
    lora_dropout: float = 0.05
    num_train_epochs: float = 1.0
    global_batch_size: int = 32
    num_gpus: int = 4  # the paper: four A40s
    per_device_train_batch_size: int = 1
    cutoff_len: int = 4096
    image_max_pixels: int = 262_144
    precision: str = "fp16"  # the paper: FP16 ("bf16" on Ampere+ is the safer choice)
    lr_scheduler_type: str = "cosine"
    warmup_ratio: float = 0.1
    template: str = "qwen3_vl_nothink"  # Qwen3-VL-Instruct answers without a <think> block
    save_steps: int = 500
    logging_steps: int = 10
    extra: dict[str, Any] = field(default_factory=dict)  # any further LLaMA-Factory keys, verbatim

    def __post_init__(self) -> None:
        self.calls = tuple(self.calls)
        if self.learning_rate is None:
            if self.task not in PAPER_LR:
                raise ValueError(f"unknown task {self.task!r}: pass learning_rate or one of {sorted(PAPER_LR)}")
            self.learning_rate = PAPER_LR[self.task]
        if set(self.calls) - {"hv", "waypoints"} or not self.calls:
            raise ValueError(f"calls must be a non-empty subset of ('hv', 'waypoints'), got {self.calls}")
        if self.precision not in ("fp16", "bf16", "fp32"):
            raise ValueError(f"precision must be fp16, bf16 or fp32, got {self.precision!r}")
        per_step = self.per_device_train_batch_size * self.num_gpus
        if per_step <= 0 or self.global_batch_size % per_step:
            raise ValueError(
                f"global_batch_size {self.global_batch_size} is not a multiple of per_device_train_batch_size "
                f"{self.per_device_train_batch_size} x num_gpus {self.num_gpus}"
            )

    @property
    def gradient_accumulation_steps(self) -> int:
        return self.global_batch_size // (self.per_device_train_batch_size * self.num_gpus)

    def to_yaml_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            # model
            "model_name_or_path": self.model_name_or_path,
            "image_max_pixels": self.image_max_pixels,
            "trust_remote_code": True,
            # method: LoRA on the language model; the vision tower and its merger stay frozen
            "stage": "sft",
            "do_train": True,
            "finetuning_type": "lora",
            "lora_rank": self.lora_rank,
            "lora_alpha": self.lora_alpha,
            "lora_dropout": self.lora_dropout,
            "lora_target": "all",
            "freeze_vision_tower": True,
            "freeze_multi_modal_projector": True,
            # dataset
            "dataset_dir": self.dataset_dir,
            "dataset": ",".join(f"{self.dataset_name}_{c}" for c in self.calls),
            "template": self.template,
            "cutoff_len": self.cutoff_len,
            "overwrite_cache": True,
            "preprocessing_num_workers": 8,
            "dataloader_num_workers": 4,
            # output
            "output_dir": self.output_dir,
            "logging_steps": self.logging_steps,
            "save_steps": self.save_steps,
            "plot_loss": True,
            "overwrite_output_dir": True,
            "report_to": "none",
            # train
            "per_device_train_batch_size": self.per_device_train_batch_size,
            "gradient_accumulation_steps": self.gradient_accumulation_steps,
            "learning_rate": float(self.learning_rate),
            "num_train_epochs": float(self.num_train_epochs),
            "lr_scheduler_type": self.lr_scheduler_type,
            "warmup_ratio": self.warmup_ratio,
            "ddp_timeout": 180000000,
        }
        if self.precision != "fp32":
            d[self.precision] = True
        d.update(self.extra)
        return d


def write_llamafactory_yaml(path: str | Path, recipe: LlamaFactoryRecipe, check_dataset: bool = True) -> Path:
    """Write the recipe as YAML; with ``check_dataset`` the export's ``dataset_info.json`` must list the
    datasets the recipe trains on (a typo is caught here, not an hour into a cluster job)."""
    if check_dataset:
        info_file = Path(recipe.dataset_dir) / "dataset_info.json"
        if not info_file.is_file():
            raise FileNotFoundError(f"{info_file} not found: run `topovla export --format llamafactory` first")
        try:
            info = json.loads(info_file.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"corrupt {info_file}: {e}") from e
        missing = [n for n in recipe.to_yaml_dict()["dataset"].split(",") if n not in info]
        if missing:
            raise ValueError(f"{info_file} lacks datasets {missing}; it has {sorted(info)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = (
        "# LLaMA-Factory recipe for the topovla VLM (paper settings); written by topovla_ms.learners.vlm.llamafactory\n"
        "# run:  llamafactory-cli train " + path.name + "\n"
    )
    path.write_text(header + yaml.safe_dump(recipe.to_yaml_dict(), sort_keys=False))
    return path


def import_llamafactory_adapter(
    adapter_dir: str | Path, out: str | Path, base_model_path: str | Path, instructions: Sequence[str] = ()
) -> Path:
    """Wrap a LLaMA-Factory LoRA output (a peft folder) as our adapter checkpoint, so that
    ``QwenVLM.from_pretrained(out)`` / the factory load it. The base model's tokenizer and image
    processor are copied in when the adapter folder lacks them."""
    from topovla_ms.learners.vlm.configuration_qwen import QwenVLMConfig
    from topovla_ms.learners.vlm.qwen import ADAPTER_DIR, CONFIG_FILE

    src, base, out = Path(adapter_dir), Path(base_model_path), Path(out)
    cfg_file = src / "adapter_config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{src} has no adapter_config.json: not a LoRA output folder")
    lora = json.loads(cfg_file.read_text())
    dst = out / ADAPTER_DIR
    if dst.exists():
        raise FileExistsError(f"{dst} exists")
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("checkpoint-*", "optimizer.pt", "*.bin.index.json"))
    for name in (
        "tokenizer.json",
        "tokenizer_config.json",
        "chat_template.jinja",
        "preprocessor_config.json",
        "vocab.json",
        "merges.txt",
        "special_tokens_map.json",
    ):
        if not (dst / name).exists() and (base / name).exists():
            shutil.copy2(base / name, dst / name)
    cfg = QwenVLMConfig(
        model_path=str(base),
        lora_r=int(lora.get("r", 8)),
        lora_alpha=int(lora.get("lora_alpha", 16)),
        lora_dropout=float(lora.get("lora_dropout", 0.0)),
        instructions=tuple(instructions),
    )
    (out / CONFIG_FILE).write_text(json.dumps(to_dict(cfg), indent=1))
    return out


# ----------------------------------------------------------------------------------------- command line
@dataclass
class RecipeConfig:
    """`topovla llamafactory-recipe`'s settings (`--config` / `--set recipe.lora_rank=16`; the flags are
    shorthands on top). The recipe's required keys may come from the file or from `--model` / `--data`."""

    out: str  # the YAML file to write
    recipe: LlamaFactoryRecipe
    check_dataset: bool = True  # require the export's dataset_info.json to list the recipe's datasets


# flag -> the RecipeConfig key it sets
FLAG_KEYS = {
    "out": "out",
    "model": "recipe.model_name_or_path",
    "data": "recipe.dataset_dir",
    "output_dir": "recipe.output_dir",
    "task": "recipe.task",
    "name": "recipe.dataset_name",
    "lr": "recipe.learning_rate",
    "gpus": "recipe.num_gpus",
    "per_device_batch": "recipe.per_device_train_batch_size",
    "precision": "recipe.precision",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="YAML with RecipeConfig fields; flags override it")
    add_set_argument(parser, "recipe.lora_rank=16", what="RecipeConfig field")
    parser.add_argument("--model", default=None, help="local Qwen3-VL folder (recipe.model_name_or_path)")
    parser.add_argument("--data", default=None, help="the LLaMA-Factory export folder (recipe.dataset_dir)")
    parser.add_argument("--out", default=None, help="YAML file to write")
    parser.add_argument(
        "--output-dir", default=None, help="LLaMA-Factory output_dir (default: saves/topovla-qwen3vl-lora)"
    )
    parser.add_argument("--task", default=None, choices=sorted(PAPER_LR), help="default: box_pickup")
    parser.add_argument("--name", default=None, help="dataset name used at export (default: topovla)")
    parser.add_argument("--lr", type=float, default=None, help="override the paper's learning rate")
    parser.add_argument("--gpus", type=int, default=None, help="default: 4")
    parser.add_argument("--per-device-batch", type=int, default=None, help="default: 1")
    parser.add_argument("--precision", default=None, choices=["fp16", "bf16", "fp32"], help="default: fp16")
    parser.add_argument("--no-check", action="store_true", help="do not require dataset_info.json to exist")


def config_from_args(args: argparse.Namespace) -> RecipeConfig:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given, built once
    (`config.load_config`): the recipe's required keys may come from any of the three."""
    from topovla_ms.config import load_config, parse_overrides

    given = {key: getattr(args, flag) for flag, key in FLAG_KEYS.items() if getattr(args, flag) is not None}
    if args.no_check:
        given["check_dataset"] = False
    return load_config(RecipeConfig, args.config, {**parse_overrides(args.overrides), **given})


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    recipe = cfg.recipe
    path = write_llamafactory_yaml(cfg.out, recipe, check_dataset=cfg.check_dataset)
    print(
        f"wrote {path}: lr {recipe.learning_rate:g}, global batch {recipe.global_batch_size} = "
        f"{recipe.per_device_train_batch_size} x {recipe.num_gpus} GPUs "
        f"x {recipe.gradient_accumulation_steps} accumulation"
    )
    return 0
