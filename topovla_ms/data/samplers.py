"""Replay-buffer samplers beyond torchrl's own (used by ``topovla_ms.data.loader``)."""

from __future__ import annotations

import torch
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["BalancedSampler"]


class BalancedSampler(Sampler):
    """A torchrl sampler that draws every value of one integer frame field equally often (uniformly
    among the frames holding it), with replacement.

    Why: the VLM's h^v call sees the rare class (h^v != h*, a few frames before each correction) in a
    few percent of uniform batches and learns to predict the majority class (BENCHMARKS.md, "Pipeline").
    Weights are computed from the storage once it stops growing between calls.
    """

    requires_shared_state = False

    def __init__(self, key: str) -> None:
        super().__init__()
        self.key = key
        self._weights: torch.Tensor | None = None
        self.counts: dict[int, int] = {}

    def _refresh(self, storage) -> None:
        labels = torch.as_tensor(storage[: len(storage)][self.key]).reshape(len(storage)).long()
        values, inverse, counts = torch.unique(labels, return_inverse=True, return_counts=True)
        self._weights = (1.0 / counts.double())[inverse]
        self.counts = {int(v): int(c) for v, c in zip(values, counts)}

    def class_counts(self, storage) -> dict[int, int]:
        """Frames per value of ``key`` in ``storage`` (what the weights equalise), without sampling."""
        if self._weights is None or len(self._weights) != len(storage):
            self._refresh(storage)
        return dict(self.counts)

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        if self._weights is None or len(self._weights) != len(storage):
            self._refresh(storage)
        index = torch.multinomial(self._weights, batch_size, replacement=True, generator=storage._rng)
        return index, {}

    # torchrl's Sampler protocol: nothing to persist (the weights are a function of the storage)
    def _empty(self) -> None:
        self._weights = None

    def extend(self, index) -> None:
        self._weights = None

    def add(self, index) -> None:
        self._weights = None

    def update_priority(self, *args, **kwargs) -> None:
        return None

    def mark_update(self, *args, **kwargs) -> None:
        return None

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        self._weights = None

    def dumps(self, path) -> None:
        return None

    def loads(self, path) -> None:
        self._weights = None

    @property
    def default_priority(self) -> float:
        return 1.0
