"""Configuration of the native VLM: h^v classification + waypoint prediction from one compact model."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from topovla_ms.learners.layers import check_encoder_geometry


@dataclass
class NativeVLMConfig:
    """Every hyperparameter of `NativeVLM`, with its default and unit (quickstart size)."""

    type: str = "native_vlm"
    image_size: int = 96  # square input side in pixels
    encoder_channels: tuple[int, ...] = (32, 64, 128)  # conv stages (patchify stem, then stride-2 stages)
    stem_stride: int = 4
    dim: int = 128  # token width
    heads: int = 4
    depth: int = 3  # shared transformer layers over [query/labels, image, instruction] tokens
    waypoint_depth: int = 2  # decoder layers of the waypoint head (queries cross-attend to the context)
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    text_vocab_size: int = 4096
    text_max_len: int = 24
    # the integer h^v values the task admits; classes are their indices (h* uses the same table)
    hv_values: tuple[int, ...] = (-1, 0, 1, 2)
    max_waypoints: int = 8  # fixed number of point slots; a per-slot validity flag encodes the count
    hv_loss_weight: float = 1.0  # cross-entropy of the h^v call
    waypoint_loss_weight: float = 10.0  # L1 in normalised image coordinates (x right, y down, in [0, 1])
    valid_loss_weight: float = 1.0  # BCE of the per-slot validity (stop) flags
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        self.hv_values = tuple(int(v) for v in self.hv_values)
        if len(self.hv_values) < 1 or len(set(self.hv_values)) != len(self.hv_values):
            raise ValueError(f"hv_values must be distinct integers, got {self.hv_values}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}")
        if self.max_waypoints < 1:
            raise ValueError(f"max_waypoints must be >= 1, got {self.max_waypoints}")
        check_encoder_geometry(self.image_size, self.stem_stride, self.encoder_channels)


@dataclass
class NativePeekVLMConfig(NativeVLMConfig):
    """The PEEK baseline's VLM on the native architecture: from (o, l) predict PEEK's gripper path(s) and
    masking points (`topovla_ms.peek.pack_peek` layout). ``hv_values`` and the waypoint settings are unused."""

    type: str = "native_peek_vlm"
    max_paths: int = 2  # one path per moving arm (PEEK has one; bimanual frames get up to two)
    max_path_points: int = 8
    max_mask_points: int = 16
    mask_loss_weight: float = 10.0  # L1 of the masking points

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("max_paths", "max_path_points", "max_mask_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
