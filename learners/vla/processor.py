"""Pre/post-processing kept out of the models (LeRobot's processor split).

A `Processor` turns a training batch (docs/CONTRACTS.md, "Training batches") or a `PolicyObservation`
into model inputs: images resized to the model's square input in [0, 1], state and action chunks
normalised with dataset statistics, instructions looked up by ``task_index`` and hashed into token ids.
It is saved as ``processor.json`` beside the weights, because a checkpoint is only usable with the
statistics it was trained under. The native VLM uses the same class without state/action statistics.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from topovla_ms.learners.text import HashTokenizer

PROCESSOR_FILE = "processor.json"


@dataclass
class NormStats:
    """Per-dimension mean/std; ``std`` is floored so constant dimensions (a closed gripper) stay finite."""

    mean: torch.Tensor
    std: torch.Tensor
    min_std: float = 1e-3

    def __post_init__(self) -> None:
        self.mean = torch.as_tensor(self.mean, dtype=torch.float32).flatten()
        self.std = torch.as_tensor(self.std, dtype=torch.float32).flatten()
        if self.mean.shape != self.std.shape:
            raise ValueError(f"mean {tuple(self.mean.shape)} and std {tuple(self.std.shape)} differ in shape")
        if not (torch.isfinite(self.mean).all() and torch.isfinite(self.std).all()):
            raise ValueError("normalisation statistics contain NaN or inf")
        self.std = self.std.clamp_min(self.min_std)

    @property
    def dim(self) -> int:
        return int(self.mean.numel())

    @classmethod
    def from_data(cls, x: torch.Tensor, mask: torch.Tensor | None = None) -> NormStats:
        """Statistics over every leading dim of ``x [..., D]``, counting only entries where ``mask`` is True."""
        x = x.reshape(-1, x.shape[-1]).double()
        if mask is not None:
            x = x[mask.reshape(-1)]
        if x.shape[0] == 0:
            raise ValueError("no (unpadded) samples to compute statistics from")
        if not torch.isfinite(x).all():
            raise ValueError("data contain NaN or inf; cannot compute normalisation statistics")
        return cls(x.mean(0).float(), x.std(0, unbiased=False).float())

    def widened(self, other: NormStats, only_constant: bool = False) -> NormStats:
        """These statistics with each dimension's spread widened to ``other``'s where that is larger.

        A fine-tune on data that leaves the checkpoint's spread in a few dimensions (Algorithm 1's
        corrections turn the wrist and open a gripper that D_nominal never moves) keeps the checkpoint's
        normalisation everywhere else: there, the model's targets are the ones it was trained on.
        ``only_constant`` widens just the dimensions the checkpoint saw constant (std at the floor): a
        gripper D_nominal never opens is a target of ~2,000 under the floor, and one such dimension then
        owns the whole (clipped) gradient. There the model predicted the mean, and still does.
        """
        if other.dim != self.dim:
            raise ValueError(f"cannot widen {self.dim}-dim statistics with {other.dim}-dim ones")
        wide = torch.maximum(self.std, other.std)
        if only_constant:
            wide = torch.where(self.std <= self.min_std * (1 + 1e-6), wide, self.std)
        return NormStats(self.mean.clone(), wide, self.min_std)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return (x - self.mean.to(x.device)) / self.std.to(x.device)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return x * self.std.to(x.device) + self.mean.to(x.device)

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"last dim {x.shape[-1]} does not match the statistics' dim {self.dim}")

    def to_dict(self) -> dict[str, list[float]]:
        """Tensors as lists (not a dataclass copy, so kept beside `from_dict`)."""
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NormStats:
        return cls(torch.tensor(d["mean"]), torch.tensor(d["std"]))


def resize_images(rgb: torch.Tensor, size: int) -> torch.Tensor:
    """``uint8 [B, H, W, 3]`` -> ``float [B, 3, size, size]`` in [0, 1] (antialiased bilinear).

    Non-square images are stretched: waypoints are stored in normalised image coordinates, so they stay
    valid after a square resize.
    """
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be [B, H, W, 3], got {tuple(rgb.shape)}")
    if rgb.dtype != torch.uint8:
        raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
    x = rgb.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.clamp_(0.0, 1.0)


class Processor:
    """Batch/observation -> model inputs, and normalised actions -> env actions."""

    def __init__(
        self,
        image_size: int,
        instructions: Sequence[str],
        tokenizer: HashTokenizer | None = None,
        state_stats: NormStats | None = None,
        action_stats: NormStats | None = None,
    ) -> None:
        if image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {image_size}")
        self.image_size = int(image_size)
        self.instructions = list(instructions)
        self.tokenizer = tokenizer or HashTokenizer()
        self.state_stats = state_stats
        self.action_stats = action_stats
        self._instruction_ids = self.tokenizer(self.instructions) if self.instructions else None

    # ----------------------------------------------------------------------------------------- stats
    @staticmethod
    def compute_stats(batches: Iterable[Mapping[str, torch.Tensor]]) -> tuple[NormStats, NormStats]:
        """State and action statistics from a few sampled batches (padded chunk steps excluded)."""
        states, actions, masks = [], [], []
        for b in batches:
            states.append(b["state"].float().cpu())
            actions.append(b["action_chunk"].float().cpu())
            masks.append(~b["action_is_pad"].bool().cpu())
        if not states:
            raise ValueError("no batches given to compute statistics from")
        return (
            NormStats.from_data(torch.cat(states)),
            NormStats.from_data(torch.cat(actions), torch.cat(masks)),
        )

    # ------------------------------------------------------------------------------------ language
    def instruction_ids_for_tasks(self, task_index: torch.Tensor) -> torch.Tensor:
        if self._instruction_ids is None:
            raise ValueError("processor has no instructions; cannot look up instructions by task_index")
        task_index = task_index.long().cpu()
        n = self._instruction_ids.shape[0]
        if task_index.numel() and (task_index.min() < 0 or task_index.max() >= n):
            raise ValueError(f"task_index out of range [0, {n}): {task_index.unique().tolist()}")
        return self._instruction_ids[task_index]

    def instruction_ids(self, instruction: Sequence[str]) -> torch.Tensor:
        return self.tokenizer(list(instruction))

    # -------------------------------------------------------------------------------------- batches
    def preprocess(
        self, batch: Mapping[str, torch.Tensor], device: torch.device | str | None = None
    ) -> dict[str, torch.Tensor]:
        """A training batch -> model inputs (``image``, ``text_ids`` and, when present, normalised
        ``state``/``action`` plus the VLM labels, passed through unchanged)."""
        device = torch.device(device) if device is not None else batch["rgb"].device
        out: dict[str, torch.Tensor] = {
            "image": resize_images(batch["rgb"].to(device), self.image_size),
            "text_ids": self.instruction_ids_for_tasks(batch["task_index"]).to(device),
        }
        if "state" in batch.keys() and self.state_stats is not None:
            out["state"] = self._finite(self.state_stats.normalize(batch["state"].to(device).float()), "state")
        if "action_chunk" in batch.keys() and self.action_stats is not None:
            out["action"] = self._finite(
                self.action_stats.normalize(batch["action_chunk"].to(device).float()), "action_chunk"
            )
            out["action_is_pad"] = batch["action_is_pad"].to(device).bool()
            out["action_raw"] = batch["action_chunk"].to(device).float()  # binary gripper labels (NativeVLA)
        for key in (
            "hv",
            "hv_valid",
            "h_star",
            "waypoints",
            "waypoints_len",
            "prompt_kind",
            "has_waypoints",
            "peek_paths",
            "peek_paths_len",
            "peek_mask",
            "peek_mask_len",
        ):
            if key in batch.keys():
                out[key] = batch[key].to(device)
        return out

    def preprocess_observation(
        self, rgb: torch.Tensor, state: torch.Tensor | None, instruction: Sequence[str], device: torch.device | str
    ) -> dict[str, torch.Tensor]:
        """A deployment observation -> model inputs (no labels)."""
        out = {
            "image": resize_images(rgb.to(device), self.image_size),
            "text_ids": self.instruction_ids(instruction).to(device),
        }
        if state is not None:
            if self.state_stats is None:
                raise ValueError("processor has no state statistics")
            out["state"] = self._finite(self.state_stats.normalize(state.to(device).float()), "state")
        return out

    def unnormalize_actions(self, action: torch.Tensor) -> torch.Tensor:
        if self.action_stats is None:
            raise ValueError("processor has no action statistics")
        return self.action_stats.unnormalize(action)

    @staticmethod
    def _finite(x: torch.Tensor, name: str) -> torch.Tensor:
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf")
        return x

    # ------------------------------------------------------------------------------------ save/load
    def to_dict(self) -> dict[str, Any]:
        """``processor.json``: the tokenizer's settings and the statistics' tensors as lists; a processor is no
        dataclass (it holds tensors and a tokenizer), so this pair does real work and stays."""
        return {
            "image_size": self.image_size,
            "instructions": self.instructions,
            "tokenizer": {
                "vocab_size": self.tokenizer.vocab_size,
                "max_len": self.tokenizer.max_len,
                "bigrams": self.tokenizer.bigrams,
            },
            "state_stats": self.state_stats.to_dict() if self.state_stats else None,
            "action_stats": self.action_stats.to_dict() if self.action_stats else None,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Processor:
        return cls(
            image_size=d["image_size"],
            instructions=d["instructions"],
            tokenizer=HashTokenizer(**d["tokenizer"]),
            state_stats=NormStats.from_dict(d["state_stats"]) if d.get("state_stats") else None,
            action_stats=NormStats.from_dict(d["action_stats"]) if d.get("action_stats") else None,
        )

    def save_pretrained(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / PROCESSOR_FILE).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def from_pretrained(cls, path: str | Path) -> Processor:
        f = Path(path) / PROCESSOR_FILE
        if not f.is_file():
            raise FileNotFoundError(f"no {PROCESSOR_FILE} in checkpoint {path}")
        try:
            return cls.from_dict(json.loads(f.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"corrupt {f}: {e}") from e
