"""Building blocks shared by the native VLA and VLM: a from-scratch conv image tokenizer, time features and
the save/load pair every native model has.

No pretrained weights: the quickstart trains on a 2-core CPU, so the encoder is a short strided conv
stack whose last feature map becomes a grid of tokens with learned 2-D position embeddings.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Self

import torch
from torch import nn

from topovla_ms.config import ConfigError, build, to_dict
from topovla_ms.learners.checkpoint import (
    load_weights,
    read_config,
    resolve_checkpoint,
    save_weights,
    write_config,
)


def _groups(channels: int) -> int:
    for g in (8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1


class ConvImageEncoder(nn.Module):
    """``float [B, 3, S, S]`` in [0, 1] -> tokens ``[B, (S / stride)^2, dim]``.

    A patchify stem (kernel = stride = ``stem_stride``, cheap at full resolution) followed by one
    stride-2 residual-free conv stage per further entry of ``channels``; the total stride is
    ``stem_stride * 2^(len(channels) - 1)``.
    """

    def __init__(self, image_size: int, channels: Sequence[int], dim: int, stem_stride: int = 4) -> None:
        super().__init__()
        if not channels:
            raise ValueError("encoder needs at least one conv stage")
        stride_total = stem_stride * 2 ** (len(channels) - 1)
        if image_size % stride_total:
            raise ValueError(f"image_size {image_size} must be divisible by the encoder stride {stride_total}")
        layers: list[nn.Module] = [
            nn.Conv2d(3, channels[0], stem_stride, stride=stem_stride),
            nn.GroupNorm(_groups(channels[0]), channels[0]),
            nn.GELU(),
        ]
        c_in = channels[0]
        for c in channels[1:]:
            layers += [
                nn.Conv2d(c_in, c, 3, stride=2, padding=1),
                nn.GroupNorm(_groups(c), c),
                nn.GELU(),
                nn.Conv2d(c, c, 3, padding=1),
                nn.GroupNorm(_groups(c), c),
                nn.GELU(),
            ]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, dim, 1)
        self.grid = image_size // stride_total
        self.pos = nn.Parameter(torch.randn(1, self.grid * self.grid, dim) * 0.02)
        self.image_size = image_size

    @staticmethod
    def stride(channels: Sequence[int], stem_stride: int) -> int:
        return stem_stride * 2 ** (len(channels) - 1)

    @property
    def num_tokens(self) -> int:
        return self.grid * self.grid

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim != 4 or image.shape[1] != 3 or image.shape[-1] != self.image_size:
            raise ValueError(f"expected image [B, 3, {self.image_size}, {self.image_size}], got {tuple(image.shape)}")
        x = self.proj(self.net((image - 0.5) / 0.25))
        return x.flatten(2).transpose(1, 2) + self.pos


def random_shift(image: torch.Tensor, pad: int) -> torch.Tensor:
    """DrQ's random-shift augmentation: ``float [B, C, S, S]`` -> the same shape, each image translated by
    an integer offset in ``[-pad, pad]`` pixels per axis, edges replicated.

    The cheapest augmentation that makes small from-scratch visuomotor encoders generalise across the few
    demonstrations a CPU can learn from (DrQ, diffusion_policy's crop randomizer). Offsets come from torch's
    global RNG, which the training loop seeds, so a run is reproducible; call it only in training.
    """
    if pad <= 0:
        return image
    b, _, h, w = image.shape
    if h != w:
        raise ValueError(f"random_shift expects square images, got {h}x{w}")
    padded = torch.nn.functional.pad(image, (pad, pad, pad, pad), mode="replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=image.device, dtype=image.dtype)[:h]
    base = torch.stack(torch.meshgrid(arange, arange, indexing="xy"), -1)[None].expand(b, -1, -1, -1)
    shift = torch.randint(0, 2 * pad + 1, (b, 1, 1, 2), device=image.device).to(image.dtype) * (2.0 * eps)
    return torch.nn.functional.grid_sample(
        padded, base + shift, mode="nearest", padding_mode="zeros", align_corners=False
    )


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """pi0's sine-cosine features of the flow-matching time ``t [B]`` in [0, 1] -> ``[B, dim]``."""
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.float()[:, None] * (2 * math.pi / period)[None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def transformer_encoder(dim: int, depth: int, heads: int, mlp_ratio: float, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        dim, heads, int(dim * mlp_ratio), dropout=dropout, activation="gelu", batch_first=True, norm_first=True
    )
    return nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)


def transformer_decoder(dim: int, depth: int, heads: int, mlp_ratio: float, dropout: float) -> nn.TransformerDecoder:
    layer = nn.TransformerDecoderLayer(
        dim, heads, int(dim * mlp_ratio), dropout=dropout, activation="gelu", batch_first=True, norm_first=True
    )
    return nn.TransformerDecoder(layer, depth)


def image_text_tokens(
    image_encoder: nn.Module,
    text_encoder: nn.Module,
    batch: Mapping[str, torch.Tensor],
    image_type: torch.Tensor,
    text_type: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The context tokens every native model starts from: conv image tokens ``[B, N_img, D]`` and instruction
    tokens ``[B, L, D]``, each plus its learned type embedding ``[D]``, and the text padding mask ``[B, L]``."""
    image = image_encoder(batch["image"]) + image_type
    text, text_pad = text_encoder(batch["text_ids"])
    return image, text + text_type, text_pad


class NativeCheckpointMixin:
    """``save_pretrained`` / ``from_pretrained`` for a native model built from one dataclass config: the
    folder holds ``topovla_ms.config.to_dict(config)`` (its ``"type"`` names the model) beside the weights,
    enough to rebuild it (`topovla_ms.config.build`). Subclasses set ``config_class``; a checkpoint of
    another type is a ValueError, not a silent misload."""

    config_class: Any
    config: Any

    def save_pretrained(self, path: str | Path) -> None:
        write_config(path, to_dict(self.config))
        save_weights(self, path)

    @classmethod
    def from_pretrained(cls, path: str | Path) -> Self:
        path = resolve_checkpoint(path)
        d = read_config(path)
        if d["type"] != cls.config_class.type:
            raise ValueError(f"checkpoint {path} holds a {d['type']!r} model, not {cls.config_class.type!r}")
        try:
            cfg = build(cls.config_class, d)
        except ConfigError as e:  # a config.json this code cannot read: say which one
            raise ConfigError(f"{path / 'config.json'}: {e}") from None
        model = cls(cfg)
        load_weights(model, path)
        return model


def check_encoder_geometry(image_size: int, stem_stride: int, encoder_channels: tuple[int, ...]) -> None:
    """The conv encoder (patchify stem, then stride-2 stages) must tile the square input exactly; shared by
    every native model's config."""
    stride = stem_stride * 2 ** (len(encoder_channels) - 1)
    if not encoder_channels or image_size % stride:
        raise ValueError(f"image_size {image_size} must be divisible by the encoder stride {stride}")
