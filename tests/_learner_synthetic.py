"""Synthetic training batches with exactly the contract's keys and shapes (docs/CONTRACTS.md)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

INSTRUCTIONS = ["thread the cable through the loop", "pick up the box from the rack"]


def synthetic_examples(
    n: int = 4,
    image: int = 32,
    state_dim: int = 32,
    action_dim: int = 14,
    horizon: int = 10,
    points: int = 4,
    seed: int = 0,
) -> TensorDict:
    """``n`` distinct examples: a distinct image colour pattern, state and smooth action chunk each,
    h^v labels tied to the image, waypoints for some and none (nominal) for others."""
    g = torch.Generator().manual_seed(seed)
    rgb = torch.zeros(n, image, image, 3, dtype=torch.uint8)
    for i in range(n):
        colour = torch.randint(30, 225, (3,), generator=g, dtype=torch.uint8)
        rgb[i] = colour
        q = image // 4
        r, c = divmod(i % 16, 4)
        rgb[i, r * q : (r + 1) * q, c * q : (c + 1) * q] = 255 - colour  # a bright square whose place encodes i
    t = torch.linspace(0, 1, horizon)
    phase = torch.rand(n, 1, action_dim, generator=g) * 6.28
    actions = 0.8 * torch.sin(phase + 3 * t[None, :, None])
    is_pad = torch.zeros(n, horizon, dtype=torch.bool)
    is_pad[0, -3:] = True  # the first example ends its episode 3 steps early
    actions[is_pad] = actions[0, -4].clone()
    wp_len = torch.tensor([(i % 3) for i in range(n)], dtype=torch.long).clamp_max(points)
    waypoints = torch.rand(n, points, 2, generator=g)
    waypoints[torch.arange(points)[None] >= wp_len[:, None]] = 0.0
    return TensorDict(
        rgb=rgb,
        state=torch.randn(n, state_dim, generator=g),
        action_chunk=actions,
        action_is_pad=is_pad,
        task_index=torch.arange(n) % len(INSTRUCTIONS),
        hv=torch.tensor([(i % 3) - 1 for i in range(n)], dtype=torch.long),
        h_star=torch.tensor([1 if i % 2 == 0 else 0 for i in range(n)], dtype=torch.long),
        waypoints=waypoints,
        waypoints_len=wp_len,
        prompt_kind=(wp_len > 0).long(),
        batch_size=[n],
    )


class RepeatSampler:
    """A `.sample()` source (like a torchrl ReplayBuffer) that draws random rows of a fixed TensorDict."""

    def __init__(self, data: TensorDict, batch_size: int, seed: int = 0) -> None:
        self.data, self.batch_size = data, batch_size
        self.g = torch.Generator().manual_seed(seed)

    def sample(self) -> TensorDict:
        idx = torch.randint(0, self.data.shape[0], (self.batch_size,), generator=self.g)
        return self.data[idx]


def write_dataset(
    root,
    episodes: int = 3,
    T: int = 12,
    sources=("nominal", "correction", "continuation"),
    image_size=(48, 64),
    seed: int = 0,
    object_points: int = 0,
):
    """A dataset folder of synthetic episodes in the on-disk format (topovla_ms.data); ``object_points > 0``
    makes them PEEK-labellable."""
    from topovla_ms.data.format import DatasetWriter
    from topovla_ms.data.synthetic import synthetic_episode

    w = DatasetWriter(root, {"seed": seed})
    for i in range(episodes):
        w.add(
            synthetic_episode(
                T,
                seed=seed + i,
                source=sources[i % len(sources)],
                image_size=image_size,
                with_env_states=False,
                object_points=object_points,
            ),
            index=i,
        )
    return root


TINY_VLA = [
    "model.image_size=32",
    "model.encoder_channels=[16,32]",
    "model.dim=32",
    "model.heads=2",
    "model.context_depth=1",
    "model.expert_depth=1",
    "train.batch_size=8",
    "train.warmup_steps=2",
    "train.progress=false",
    "train.log_every=1",
    "train.plot=false",
    "data.stats_batches=2",
]
TINY_VLM = [
    "model.image_size=32",
    "model.encoder_channels=[16,32]",
    "model.dim=32",
    "model.heads=2",
    "model.depth=1",
    "model.waypoint_depth=1",
    "model.max_waypoints=8",
    "train.batch_size=8",
    "train.warmup_steps=2",
    "train.progress=false",
    "train.log_every=1",
    "train.plot=false",
]


def save_random_vla(path, image_size: int) -> None:
    """A randomly initialised tiny native VLA (seed 0) with unit state / 0.3 action statistics, saved through
    the learners' own save path: the policy the closed-loop tests drive the Box Pickup env with."""
    import torch

    from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
    from topovla_ms.learners.vla.modeling_native import NativeVLA
    from topovla_ms.learners.vla.processor import NormStats, Processor
    from topovla_ms.tasks import TopoBoxPickupEnv

    torch.manual_seed(0)
    cfg = NativeVLAConfig(
        image_size=image_size,
        encoder_channels=(16, 32),
        dim=32,
        heads=2,
        context_depth=1,
        expert_depth=1,
        num_inference_steps=2,
    )
    NativeVLA(cfg).save_pretrained(path)
    Processor(
        image_size,
        [TopoBoxPickupEnv.instruction],
        state_stats=NormStats(torch.zeros(32), torch.ones(32)),
        action_stats=NormStats(torch.zeros(14), torch.full((14,), 0.3)),
    ).save_pretrained(path)
