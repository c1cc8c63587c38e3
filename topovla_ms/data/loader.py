"""Read dataset folders for training: a torchrl replay buffer of VLA frames and a frame iterator for the VLM.

`build_replay_buffer` flattens every stored episode into frames (one per action), precomputes the
`H_a`-step action chunk of each frame (padded with the episode's last action and flagged in
`action_is_pad` where the chunk runs past the end, as LeRobot does), resizes images once, and fills a
`LazyMemmapStorage`, so sampling a batch is a memory-mapped gather, not an HDF5 decode. Our prompts are drawn
on the sampled batch (a buffer transform), never stored: the same buffer trains prompted and unprompted
policies, and the drawing code is the one used at deployment (`topovla_ms.prompts.draw_prompts`).

`LoaderConfig.prompts` picks the representation: ``"ours"`` (the waypoint arrows), ``"peek"`` (the PEEK
baseline: per-frame PEEK labels are computed once from the stored end-effector poses, object points,
camera and gripper commands by `topovla_ms.peek.episode_peek_labels`, packed into the buffer
(`peek_paths`, `peek_paths_len`, `peek_mask`, `peek_mask_len`) and drawn with
`topovla_ms.peek.draw_peek_batch`, the evaluator's drawing) or ``"none"``. PEEK's image is a fixed
function of the frame (no per-sample randomness) and costs ~4 ms per frame to draw, so a ``"peek"``
buffer stores it drawn once at build time instead of redrawing every sampled batch (~120 ms per batch
of 32; BENCHMARKS.md, "PEEK baseline"); with ``draw_prompts=False`` it stores the raw frames.

Batch fields follow docs/CONTRACTS.md ("Training batches"); `task_index` indexes `DatasetInfo.instructions`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from topovla_ms.data.format import SOURCES, Dataset, Episode, EpisodeRecord
from topovla_ms.peek import (
    DEFAULT_PEEK_STYLE,
    PeekLabelConfig,
    PeekStyle,
    draw_peek_batch,
    episode_peek_labels,
    pack_peek,
)
from topovla_ms.prompts import Camera

PromptFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
PROMPT_MODES = ("ours", "peek", "none")
# flattened action layout (docs/CONTRACTS.md): [left(7), right(7)], the gripper command last per arm
GRIPPER_DIMS = (6, 13)


@dataclass
class LoaderConfig:
    """How episode folders become training frames."""

    chunk_size: int = 10  # H_a, the action-chunk horizon (paper: 10)
    image_size: tuple[int, int] | None = (224, 224)  # (H, W) stored in the buffer; None keeps the recorded size
    max_waypoints: int = 16  # P of the `waypoints` field; longer sequences are an error
    sources: tuple[str, ...] | None = None  # keep only these episode sources; None keeps all
    success_only: bool = True  # D_nominal holds successful episodes only
    draw_prompts: bool = True  # draw the prompts (of `prompts`) on sampled images
    prompts: str = "ours"  # "ours" (waypoint arrows), "peek" (PEEK labels in the buffer, PEEK drawing) or "none"
    peek_labels: PeekLabelConfig = field(default_factory=PeekLabelConfig)  # PEEK's labelling recipe
    peek_style: PeekStyle = DEFAULT_PEEK_STYLE  # PEEK's drawing (the evaluator's default)
    peek_max_paths: int = 2  # slots of the packed PEEK fields (one path per moving arm)
    peek_max_path_points: int = 8
    peek_max_mask_points: int = 16
    batch_size: int = 32
    seed: int = 0  # sampler generator seed
    scratch_dir: str | None = None  # where the memmap lives (kept); None: a temporary one, deleted at exit
    balance_key: str | None = None  # e.g. "hv": sample every value of this frame field equally often

    def __post_init__(self) -> None:
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        if self.image_size is not None:
            self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
            if len(self.image_size) != 2 or min(self.image_size) < 1:
                raise ValueError(f"image_size must be (H, W) with positive entries, got {self.image_size}")
        if self.max_waypoints < 0:
            raise ValueError("max_waypoints must be >= 0")
        if self.sources is not None:
            bad = set(self.sources) - set(SOURCES)
            if bad:
                raise ValueError(f"unknown sources {sorted(bad)}; valid: {SOURCES}")
            self.sources = tuple(self.sources)
        if self.batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if self.balance_key is not None and self.balance_key not in BALANCE_KEYS:
            raise ValueError(f"balance_key must be one of {BALANCE_KEYS} or None, got {self.balance_key!r}")
        if self.prompts not in PROMPT_MODES:
            raise ValueError(f"prompts must be one of {PROMPT_MODES}, got {self.prompts!r}")
        if isinstance(self.peek_labels, Mapping):  # from YAML
            self.peek_labels = PeekLabelConfig(**self.peek_labels)
        if isinstance(self.peek_style, Mapping):  # built directly from saved data (the loader builds it typed)
            from topovla_ms.config import build

            self.peek_style = build(PeekStyle, self.peek_style, "peek_style")
        if self.peek_max_paths < 1:
            raise ValueError("peek_max_paths must be >= 1")
        if self.peek_labels.max_path_points > self.peek_max_path_points:
            raise ValueError(
                f"peek_labels.max_path_points={self.peek_labels.max_path_points} exceeds "
                f"peek_max_path_points={self.peek_max_path_points}"
            )
        if self.peek_labels.max_mask_points > self.peek_max_mask_points:
            raise ValueError(
                f"peek_labels.max_mask_points={self.peek_labels.max_mask_points} exceeds "
                f"peek_max_mask_points={self.peek_max_mask_points}"
            )


# integer per-frame fields a batch can be balanced over
BALANCE_KEYS = ("hv", "h_star", "prompt_kind", "task_index")


@dataclass
class DatasetInfo:
    """What a training loop needs besides the frames."""

    instructions: list[str]  # task_index -> instruction
    tasks: list[str]  # task_index -> task short name
    num_episodes: int
    num_frames: int
    state_dim: int
    action_dim: int
    image_size: tuple[int, int]
    chunk_size: int
    episode_files: list[str] = field(default_factory=list)  # episode_index -> .h5 path


def _as_dirs(data_dirs: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(data_dirs, (str, Path)):
        return [Path(data_dirs)]
    dirs = [Path(d) for d in data_dirs]
    if not dirs:
        raise ValueError("no dataset folders given")
    return dirs


def _select(data_dirs: Sequence[Path], cfg: LoaderConfig) -> list[tuple[Dataset, EpisodeRecord]]:
    out = []
    for d in data_dirs:
        ds = Dataset(d)
        for r in ds.stored(success_only=cfg.success_only, sources=cfg.sources):
            out.append((ds, r))
    if not out:
        raise ValueError(
            f"no stored episodes match (success_only={cfg.success_only}, sources={cfg.sources}) "
            f"in {list(map(str, data_dirs))}"
        )
    return out


def resize_images(rgb: torch.Tensor, size: tuple[int, int] | None) -> torch.Tensor:
    """uint8 `[N, H, W, 3]` -> uint8 `[N, h, w, 3]` (antialiased bilinear); a no-op at the same size."""
    if size is None or tuple(rgb.shape[1:3]) == tuple(size):
        return rgb
    x = rgb.permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return x.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def action_chunks(actions: torch.Tensor, chunk_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`[T, A]` -> (`[T, H_a, A]` chunks starting at every step, bool `[T, H_a]` pad mask).

    Steps past the episode end repeat the last action and are flagged, so a loss can mask them.
    """
    T = actions.shape[0]
    idx = torch.arange(T)[:, None] + torch.arange(chunk_size)[None, :]
    pad = idx >= T
    return actions[idx.clamp_(max=T - 1)], pad


def episode_frames(
    ep: Episode,
    *,
    chunk_size: int,
    image_size: tuple[int, int] | None,
    max_waypoints: int,
    task_index: int,
    episode_index: int,
    path: str = "",
) -> TensorDict:
    """The `T` training frames of one episode (observations 0..T-1 paired with their action chunks)."""
    T = ep.length
    P = ep.waypoints.shape[1]
    lens = torch.from_numpy(ep.waypoints_len[:T].copy())
    if T and int(lens.max()) > max_waypoints:
        raise ValueError(f"{path}: {int(lens.max())} waypoints at one step > max_waypoints={max_waypoints}")
    wp = torch.zeros(T, max_waypoints, 2)
    k = min(P, max_waypoints)
    wp[:, :k] = torch.from_numpy(ep.waypoints[:T, :k].copy())
    chunk, pad = action_chunks(torch.from_numpy(ep.actions), chunk_size)
    rgb = resize_images(torch.from_numpy(ep.rgb[:T]), image_size)
    return TensorDict(
        {
            "rgb": rgb,
            "state": torch.from_numpy(ep.state[:T].copy()),
            "action_chunk": chunk,
            "action_is_pad": pad,
            "task_index": torch.full((T,), task_index, dtype=torch.long),
            "hv": torch.from_numpy(ep.hv[:T].copy()),
            "hv_valid": torch.from_numpy(ep.hv_valid[:T].copy()),
            "h_star": torch.full((T,), ep.h_star, dtype=torch.long),
            "waypoints": wp,
            "waypoints_len": lens,
            "prompt_kind": torch.from_numpy(ep.prompt_kind[:T].copy()),
            "episode_index": torch.full((T,), episode_index, dtype=torch.long),
            "frame_index": torch.arange(T),
        },
        batch_size=[T],
    )


def peek_gripper_closed(actions: np.ndarray) -> np.ndarray:
    """``bool [T+1, 2]``: each arm's gripper command in effect at each observation (closed = command < 0).

    Observation ``t`` gets the command sent from it (action ``t``); the last observation keeps the last
    one. PEEK splits sub-trajectories at gripper open/close events; commands switch at a single step,
    whatever the grasped object's thickness does to the finger joints.
    """
    a = np.asarray(actions)
    if a.ndim != 2 or a.shape[1] <= max(GRIPPER_DIMS):
        raise ValueError(f"PEEK labels need the flattened [left(7), right(7)] actions, got shape {a.shape}")
    g = a[:, list(GRIPPER_DIMS)] < 0
    return np.concatenate([g, g[-1:]], 0)


def episode_peek_fields(ep: Episode, cfg: LoaderConfig, path: str = "") -> dict[str, torch.Tensor]:
    """Packed PEEK labels of the episode's ``T`` training frames (`topovla_ms.peek.pack_peek` keys).

    Labels use all ``T + 1`` observations (a frame's path runs to the end of its sub-trajectory), the
    episode's camera at its recorded resolution (normalized coordinates do not depend on it), the TCP
    positions from ``ee_pose``, ``object_points`` and the gripper commands.
    """
    if ep.object_points is None:
        raise ValueError(
            f"{path}: prompts='peek' needs extras/object_points (points on the moved objects, recorded "
            "from env.peek_object_points()); this episode has none, re-record it"
        )
    if min(ep.rgb.shape[1:3]) < 1:
        raise ValueError(f"{path}: PEEK labels need the episode's images (the camera intrinsics belong to their size)")
    cam = Camera(ep.camera_intrinsic, ep.camera_extrinsic, *ep.rgb.shape[1:3])
    labels = episode_peek_labels(
        ep.ee_pose[..., :3], ep.object_points, cam, gripper_closed=peek_gripper_closed(ep.actions), cfg=cfg.peek_labels
    )
    return pack_peek(labels[: ep.length], cfg.peek_max_paths, cfg.peek_max_path_points, cfg.peek_max_mask_points)


def default_prompt_fn() -> PromptFn:
    """`topovla_ms.prompts.draw_prompts`, looked up on first use."""
    from topovla_ms.prompts import draw_prompts

    return draw_prompts


class DrawPrompts:
    """Replay-buffer transform: draw each sampled frame's waypoints on its `rgb` (prompt_kind 0 untouched)."""

    def __init__(self, prompt_fn: PromptFn | None = None):
        self._fn = prompt_fn

    def __call__(self, td: TensorDict) -> TensorDict:
        if self._fn is None:
            self._fn = default_prompt_fn()
        lens = td["waypoints_len"]
        if not bool((lens > 0).any()):
            return td
        td = td.clone(recurse=False)
        out = torch.as_tensor(self._fn(td["rgb"], td["waypoints"], lens, td["prompt_kind"]))
        if out.shape != td["rgb"].shape or out.dtype != torch.uint8:
            raise ValueError(
                f"prompt_fn returned {tuple(out.shape)} {out.dtype}, expected {tuple(td['rgb'].shape)} uint8"
            )
        td.set("rgb", out)
        return td


def build_replay_buffer(
    data_dirs: str | Path | Sequence[str | Path],
    cfg: LoaderConfig | None = None,
    *,
    prompt_fn: PromptFn | None = None,
):
    """Fill a `TensorDictReplayBuffer` over `LazyMemmapStorage` with every frame of the selected episodes.

    Returns `(buffer, info)`; `buffer.sample()` gives a TensorDict of `cfg.batch_size` frames with the
    fields of docs/CONTRACTS.md "Training batches" (plus `episode_index`, `frame_index`). With
    `cfg.draw_prompts`, sampled images carry their prompts, drawn by `prompt_fn` (default
    `topovla_ms.prompts.draw_prompts(images, waypoints, lengths, kinds)`). With `cfg.prompts="peek"` the
    batches also hold the packed PEEK labels and the images are PEEK's, drawn into the storage at build
    time (`prompt_fn` must then be None).
    """
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.samplers import RandomSampler

    from topovla_ms.data.samplers import BalancedSampler

    cfg = cfg or LoaderConfig()
    if cfg.prompts != "ours" and prompt_fn is not None:
        raise ValueError(f"prompt_fn draws our waypoint prompts; it does not apply to prompts={cfg.prompts!r}")
    dirs = _as_dirs(data_dirs)
    selected = _select(dirs, cfg)
    total = sum(r.length for _, r in selected)
    # no scratch_dir: torchrl's temporary memmap, removed when the process exits
    storage = LazyMemmapStorage(total, scratch_dir=cfg.scratch_dir, existsok=cfg.scratch_dir is not None)
    gen = torch.Generator().manual_seed(int(cfg.seed))
    buffer = TensorDictReplayBuffer(
        storage=storage,
        sampler=RandomSampler() if cfg.balance_key is None else BalancedSampler(cfg.balance_key),
        batch_size=cfg.batch_size,
        transform=_transform(cfg, prompt_fn),
        generator=gen,
    )
    instructions: list[str] = []
    tasks: list[str] = []
    files: list[str] = []
    state_dim = action_dim = -1
    image_size: tuple[int, int] | None = cfg.image_size
    n_frames = 0
    for ds, rec in selected:
        path = ds.path(rec)
        ep = ds.read(rec, load_env_states=False)
        if ep.length != rec.length:
            raise ValueError(f"{path}: manifest says {rec.length} steps, the file has {ep.length}")
        if state_dim < 0:
            state_dim, action_dim = ep.state.shape[1], ep.actions.shape[1]
            image_size = image_size or tuple(ep.rgb.shape[1:3])
        elif (ep.state.shape[1], ep.actions.shape[1]) != (state_dim, action_dim):
            raise ValueError(
                f"{path}: state/action dims {ep.state.shape[1]}/{ep.actions.shape[1]} differ from "
                f"the first episode's {state_dim}/{action_dim}"
            )
        elif cfg.image_size is None and tuple(ep.rgb.shape[1:3]) != image_size:
            raise ValueError(f"{path}: image size {ep.rgb.shape[1:3]} differs from {image_size}; set image_size")
        if ep.instruction not in instructions:
            instructions.append(ep.instruction)
            tasks.append(ep.task)
        td = episode_frames(
            ep,
            chunk_size=cfg.chunk_size,
            image_size=image_size,
            max_waypoints=cfg.max_waypoints,
            task_index=instructions.index(ep.instruction),
            episode_index=len(files),
            path=str(path),
        )
        if cfg.prompts == "peek":
            peek = episode_peek_fields(ep, cfg, str(path))
            td.update(peek)
            if cfg.draw_prompts:  # drawn once (module docstring), on the recorded frames and then resized:
                # deployment's order (drawn on the camera image, resized by the policy's processor)
                drawn = torch.as_tensor(draw_peek_batch(ep.rgb[: ep.length], peek, cfg.peek_style))
                td.set("rgb", resize_images(drawn, image_size))
        buffer.extend(td)
        files.append(str(path))
        n_frames += ep.length
    info = DatasetInfo(
        instructions=instructions,
        tasks=tasks,
        num_episodes=len(files),
        num_frames=n_frames,
        state_dim=state_dim,
        action_dim=action_dim,
        image_size=tuple(image_size),
        chunk_size=cfg.chunk_size,
        episode_files=files,
    )
    return buffer, info


def _transform(cfg: LoaderConfig, prompt_fn: PromptFn | None) -> Any:
    """Our arrows are drawn per sampled batch; PEEK's images are drawn into the storage (or not at all)."""
    return DrawPrompts(prompt_fn) if cfg.draw_prompts and cfg.prompts == "ours" else None


@dataclass
class VLMFrame:
    """One observation for the VLM's two call types (raw image: the VLM sees unprompted observations)."""

    image: np.ndarray  # uint8 [H, W, 3]
    hv: int
    hv_valid: bool
    h_star: int
    waypoints: np.ndarray  # float32 [L, 2] normalized (L = 0: nominal, no prompt)
    prompt_kind: int
    instruction: str
    task: str
    source: str
    episode: str  # .h5 path
    frame_index: int


def iter_frames(
    data_dirs: str | Path | Sequence[str | Path],
    *,
    every: int = 1,
    success_only: bool = True,
    sources: tuple[str, ...] | None = None,
    image_size: tuple[int, int] | None = None,
    include_last: bool = True,
) -> Iterator[VLMFrame]:
    """Yield every `every`-th observation of the selected episodes (episode by episode, in order)."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    cfg = LoaderConfig(sources=sources, success_only=success_only, image_size=image_size)
    for ds, rec in _select(_as_dirs(data_dirs), cfg):
        ep = ds.read(rec, load_env_states=False)
        n = ep.length + 1 if include_last else ep.length
        idx = np.arange(0, n, every)
        rgb = ep.rgb[idx]
        if image_size is not None:
            rgb = resize_images(torch.from_numpy(rgb), tuple(image_size)).numpy()
        for j, t in enumerate(idx):
            L = int(ep.waypoints_len[t])
            yield VLMFrame(
                image=rgb[j],
                hv=int(ep.hv[t]),
                hv_valid=bool(ep.hv_valid[t]),
                h_star=ep.h_star,
                waypoints=ep.waypoints[t, :L].copy(),
                prompt_kind=int(ep.prompt_kind[t]),
                instruction=ep.instruction,
                task=ep.task,
                source=ep.source,
                episode=str(ds.path(rec)),
                frame_index=int(t),
            )
