"""The two interfaces every stage talks through: a VLA that emits action chunks and a VLM that predicts
h^v and image waypoints.

Algorithm 1, the evaluator and the pipeline only see these protocols, so the native models, the
pi0/pi0.5 and Qwen3-VL adapters and the scripted oracles are interchangeable.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch


@dataclass
class PolicyObservation:
    """What a VLA sees at a policy update (batched over envs)."""

    rgb: torch.Tensor  # uint8 [B, H, W, 3], the (possibly prompted) scene-camera image
    state: torch.Tensor  # float [B, S], robot proprioception (see docs/CONTRACTS.md)
    instruction: Sequence[str]  # one natural-language instruction per env

    def __post_init__(self) -> None:
        if self.rgb.ndim != 4 or self.rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be [B, H, W, 3], got {tuple(self.rgb.shape)}")
        if self.state.ndim != 2 or self.state.shape[0] != self.rgb.shape[0]:
            raise ValueError(f"state must be [B, S] with B={self.rgb.shape[0]}, got {tuple(self.state.shape)}")
        if len(self.instruction) != self.rgb.shape[0]:
            raise ValueError(f"need {self.rgb.shape[0]} instructions, got {len(self.instruction)}")
        if not torch.isfinite(self.state).all():
            raise ValueError("state contains NaN or inf")

    @property
    def batch_size(self) -> int:
        return int(self.rgb.shape[0])


@runtime_checkable
class VLAPolicy(Protocol):
    """Maps an observation to a chunk of `chunk_size` actions; all of them are executed before the next call."""

    chunk_size: int

    def reset(self) -> None: ...

    def act(self, obs: PolicyObservation) -> torch.Tensor:  # float [B, chunk_size, A]
        ...


@runtime_checkable
class VLMPolicy(Protocol):
    """The two calls of the paper's VLM: f_hv(o) and f_way(o, l, h^v, h*)."""

    def predict_hv(self, rgb: torch.Tensor, instruction: Sequence[str]) -> torch.Tensor:  # long [B]
        ...

    def predict_waypoints(
        self,
        rgb: torch.Tensor,
        instruction: Sequence[str],
        hv: torch.Tensor,
        h_star: torch.Tensor,
    ) -> list[torch.Tensor]:  # B tensors [P_i, 2], normalized image coords; empty = no prompt
        ...
