"""Visual prompts (Sec. V-B): projection, waypoint extraction, the arrow renderer and the VLM text formats.

One module owns every convention a prompt passes through, because the same drawing must be produced
when the dataset is read for VLA training and when the VLM's output is rendered at deployment; a
mismatch in colour, width or coordinate convention is a train/test shift the VLA never saw.

Coordinate conventions (also in docs/CONTRACTS.md):
- Pixels follow OpenCV: ``(u, v)`` with ``u`` right, ``v`` down, the *centre* of the top-left pixel at
  ``(0, 0)``; a point is inside the image when ``-0.5 <= u < W - 0.5`` and ``-0.5 <= v < H - 0.5``.
- Normalized coordinates are ``x = (u + 0.5) / W``, ``y = (v + 0.5) / H`` in ``[0, 1]`` (x right,
  y down), so they do not depend on the resolution the image is rendered or resized at.
- ``image_size`` is always ``(height, width)``, the order of an image array's shape.

The simulator-free core: torch, numpy and opencv only.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from topovla_ms.raster import SUBPIXEL as _SUBPIXEL
from topovla_ms.raster import SUBPIXEL_SHIFT as _SUBPIXEL_SHIFT
from topovla_ms.raster import as_tensor as _as_tensor
from topovla_ms.raster import fixed as _fixed
from topovla_ms.raster import image_to_numpy as _image_to_numpy
from topovla_ms.raster import like as _like
from topovla_ms.raster import to_pixels as _to_pixels

__all__ = [
    "PromptKind",
    "Projection",
    "Camera",
    "project_points",
    "look_at_extrinsic",
    "intrinsic_from_fov",
    "WaypointConfig",
    "resample_polyline",
    "correction_waypoints",
    "continuation_waypoints",
    "prompt_waypoints",
    "episode_waypoints",
    "prompt_kind_for",
    "empty_waypoints",
    "check_waypoints",
    "pad_waypoints",
    "unpad_waypoints",
    "PromptStyle",
    "DEFAULT_STYLE",
    "render_prompt_layer",
    "blend_layer",
    "draw_prompt",
    "draw_prompts",
    "WAYPOINT_GRID",
    "EMPTY_WAYPOINTS_TEXT",
    "format_waypoints",
    "parse_waypoints",
    "format_hv",
    "parse_hv",
    "hv_question",
    "waypoint_question",
]

# PEEK prompts live in topovla_ms.peek, which imports this module (never the other way round).


class PromptKind(enum.IntEnum):
    """What a frame's prompt means; stored as ``extras/prompt_kind`` (0 none, 1 correction, 2 continuation)."""

    NONE = 0  # nominal frame: no drawing, the observation is left untouched
    CORRECTION = 1  # h^v correction: the full path that moves the signature to h* (cyan)
    CONTINUATION = 2  # task continuation: an arrow toward the next task subgoal (green)


# --------------------------------------------------------------------------------------------------
# Projection
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Projection:
    """Result of projecting 3D points; every field has the points' leading shape ``[..., P]``.

    Points at or behind the camera plane have no meaningful image location: their ``pixels`` and
    ``normalized`` are NaN and ``in_front`` is False, so no caller can draw them by accident.
    """

    pixels: torch.Tensor  # [..., P, 2] (u, v) in OpenCV pixel coordinates
    normalized: torch.Tensor  # [..., P, 2] (x, y), [0, 1] inside the image
    depth: torch.Tensor  # [..., P] camera-frame z (metres when the extrinsic is in metres)
    in_front: torch.Tensor  # bool [..., P]: depth > near
    in_image: torch.Tensor  # bool [..., P]: in front and inside the image bounds

    @property
    def valid(self) -> torch.Tensor:
        return self.in_front & self.in_image


def _check_image_size(image_size: Sequence[int]) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in image_size)
    except (TypeError, ValueError) as e:
        raise ValueError(f"image_size must be (height, width), got {image_size!r}") from e
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive, got {(h, w)}")
    return h, w


def project_points(
    points_world: Any,
    intrinsic_cv: Any,
    extrinsic_cv: Any,
    image_size: Sequence[int],
    near: float = 1e-4,
) -> Projection:
    """Project world points into a pinhole camera (OpenCV convention, ManiSkill's camera params).

    Args:
        points_world: ``[..., P, 3]`` world-frame points.
        intrinsic_cv: ``[..., 3, 3]`` camera matrix K.
        extrinsic_cv: ``[..., 3, 4]`` world -> camera ``[R | t]``.
        image_size: ``(height, width)`` of the image the intrinsics belong to.
        near: points with camera depth ``<= near`` count as behind the camera.

    Leading dims broadcast (one camera for many trajectories, or a camera per env). Computed in float64;
    floating outputs keep the points' dtype (float32 for integer input).
    """
    h, w = _check_image_size(image_size)
    p = _as_tensor(points_world, "points_world")
    k = _as_tensor(intrinsic_cv, "intrinsic_cv")
    e = _as_tensor(extrinsic_cv, "extrinsic_cv")
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"points_world must be [..., P, 3], got {tuple(p.shape)}")
    if k.ndim < 2 or k.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsic_cv must be [..., 3, 3], got {tuple(k.shape)}")
    if e.ndim < 2 or e.shape[-2:] != (3, 4):
        raise ValueError(f"extrinsic_cv must be [..., 3, 4], got {tuple(e.shape)}")
    out_dtype = p.dtype if p.is_floating_point() else torch.float32
    p64, k64, e64 = p.double(), k.double().to(p.device), e.double().to(p.device)
    for name, t in (("points_world", p64), ("intrinsic_cv", k64), ("extrinsic_cv", e64)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} contains NaN or inf")
    rot, trans = e64[..., :3, :3], e64[..., :3, 3]
    cam = p64 @ rot.transpose(-1, -2) + trans.unsqueeze(-2)  # [..., P, 3]
    uvw = cam @ k64.transpose(-1, -2)
    depth = cam[..., 2]
    in_front = depth > near
    safe_z = torch.where(in_front, uvw[..., 2], torch.ones_like(uvw[..., 2]))
    uv = uvw[..., :2] / safe_z.unsqueeze(-1)
    uv = torch.where(in_front.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
    size = torch.tensor([w, h], dtype=torch.float64, device=p.device)
    norm = (uv + 0.5) / size
    inside = (uv >= -0.5) & (uv < size - 0.5)
    in_image = in_front & inside.all(dim=-1)
    return Projection(
        pixels=uv.to(out_dtype),
        normalized=norm.to(out_dtype),
        depth=depth.to(out_dtype),
        in_front=in_front,
        in_image=in_image,
    )


def intrinsic_from_fov(fov_y: float, image_size: Sequence[int]) -> torch.Tensor:
    """Square-pixel K for a vertical field of view (radians), principal point at the image centre."""
    h, w = _check_image_size(image_size)
    if not 0.0 < fov_y < math.pi:
        raise ValueError(f"fov_y must be in (0, pi) radians, got {fov_y}")
    f = 0.5 * h / math.tan(0.5 * fov_y)
    return torch.tensor([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def look_at_extrinsic(
    eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)
) -> torch.Tensor:
    """World -> camera ``[R | t]`` (OpenCV: x right, y down, z forward) for a camera at ``eye`` looking
    at ``target``."""
    eye_t = torch.as_tensor(eye, dtype=torch.float64)
    fwd = torch.as_tensor(target, dtype=torch.float64) - eye_t
    if fwd.norm() < 1e-12:
        raise ValueError("eye and target coincide")
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, torch.as_tensor(up, dtype=torch.float64))
    if right.norm() < 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    rot = torch.stack([right, down, fwd])  # rows: camera axes in world coordinates
    return torch.cat([rot, (-rot @ eye_t).unsqueeze(-1)], dim=-1)


@dataclass(frozen=True)
class Camera:
    """A scene camera: intrinsics, world -> camera extrinsics (OpenCV) and the image size they belong to."""

    intrinsic_cv: torch.Tensor  # [3, 3] or [B, 3, 3]
    extrinsic_cv: torch.Tensor  # [3, 4] or [B, 3, 4]
    height: int
    width: int

    def __post_init__(self) -> None:
        k = _as_tensor(self.intrinsic_cv, "intrinsic_cv", torch.float64)
        e = _as_tensor(self.extrinsic_cv, "extrinsic_cv", torch.float64)
        if k.shape[-2:] != (3, 3) or e.shape[-2:] != (3, 4):
            raise ValueError(f"camera needs K [.., 3, 3] and [R|t] [.., 3, 4], got {tuple(k.shape)}, {tuple(e.shape)}")
        if not (torch.isfinite(k).all() and torch.isfinite(e).all()):
            raise ValueError("camera parameters contain NaN or inf")
        _check_image_size((self.height, self.width))
        object.__setattr__(self, "intrinsic_cv", k)
        object.__setattr__(self, "extrinsic_cv", e)

    @property
    def image_size(self) -> tuple[int, int]:
        return (int(self.height), int(self.width))

    @classmethod
    def from_params(cls, params: Mapping[str, Any], image_size: Sequence[int]) -> Camera:
        """From ``env.unwrapped.scene_camera_params()`` or an episode's attrs (``camera_intrinsic`` /
        ``camera_extrinsic``)."""
        for k_key, e_key in (("intrinsic_cv", "extrinsic_cv"), ("camera_intrinsic", "camera_extrinsic")):
            if k_key in params and e_key in params:
                h, w = _check_image_size(image_size)
                return cls(params[k_key], params[e_key], h, w)
        raise KeyError(f"camera params need intrinsic_cv/extrinsic_cv, got keys {sorted(params)}")

    @classmethod
    def look_at(cls, eye, target, fov_y: float, image_size: Sequence[int], up=(0.0, 0.0, 1.0)) -> Camera:
        h, w = _check_image_size(image_size)
        return cls(intrinsic_from_fov(fov_y, (h, w)), look_at_extrinsic(eye, target, up), h, w)

    def index(self, i: int) -> Camera:
        """The camera of env ``i`` when the parameters are batched (a no-op for a single camera)."""
        k = self.intrinsic_cv[i] if self.intrinsic_cv.ndim == 3 else self.intrinsic_cv
        e = self.extrinsic_cv[i] if self.extrinsic_cv.ndim == 3 else self.extrinsic_cv
        return Camera(k, e, self.height, self.width)

    def project(self, points_world: Any, near: float = 1e-4) -> Projection:
        return project_points(points_world, self.intrinsic_cv, self.extrinsic_cv, self.image_size, near)

    def unproject(self, normalized: Any, depth: Any) -> torch.Tensor:
        """Inverse of :meth:`project`: normalized image coords ``[..., P, 2]`` at camera depth ``[..., P]`` -> world."""
        xy = _as_tensor(normalized, "normalized", torch.float64)
        z = _as_tensor(depth, "depth", torch.float64)
        size = torch.tensor([self.width, self.height], dtype=torch.float64)
        uv = xy * size - 0.5
        ones = torch.ones_like(uv[..., :1])
        rays = torch.cat([uv, ones], dim=-1) @ torch.linalg.inv(self.intrinsic_cv).transpose(-1, -2)
        cam = rays * z.unsqueeze(-1)
        rot, trans = self.extrinsic_cv[..., :3, :3], self.extrinsic_cv[..., :3, 3]
        return (cam - trans.unsqueeze(-2)) @ rot  # R^T (cam - t), row-vector form


# --------------------------------------------------------------------------------------------------
# Waypoint extraction
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WaypointConfig:
    """How end-effector trajectories become image waypoints ``W_t``."""

    max_points: int = 8  # correction paths are resampled by image arc length to at most this many points
    continuation_points: int = 2  # points on the continuation arrow (2 = start + subgoal)
    out_of_image: str = "clip"  # "clip": clamp to the border (keeps direction); "drop": remove those points
    min_length: float = 1e-3  # normalized path length under which a path collapses to a single point

    def __post_init__(self) -> None:
        if self.max_points < 2:
            raise ValueError(f"max_points must be >= 2, got {self.max_points}")
        if self.continuation_points < 2:
            raise ValueError(f"continuation_points must be >= 2, got {self.continuation_points}")
        if self.out_of_image not in ("clip", "drop"):
            raise ValueError(f"out_of_image must be 'clip' or 'drop', got {self.out_of_image!r}")
        if not self.min_length >= 0:
            raise ValueError(f"min_length must be >= 0, got {self.min_length}")


def empty_waypoints(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The nominal prompt: a ``[0, 2]`` sequence."""
    return torch.zeros(0, 2, dtype=dtype)


def resample_polyline(points: Any, n: int) -> torch.Tensor:
    """Resample ``[..., N, D]`` polylines to ``n`` points equally spaced in arc length (ends kept).

    A zero-length polyline returns its first point repeated. Batched over leading dims.
    """
    p = _as_tensor(points, "points")
    if not p.is_floating_point():
        p = p.float()
    if p.ndim < 2 or p.shape[-2] < 1:
        raise ValueError(f"points must be [..., N>=1, D], got {tuple(p.shape)}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if p.shape[-2] == 1:
        return p.expand(*p.shape[:-2], n, p.shape[-1]).clone()
    seg = (p[..., 1:, :] - p[..., :-1, :]).norm(dim=-1)  # [..., N-1]
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], dim=-1)  # [..., N]
    total = cum[..., -1:]
    frac = torch.linspace(0.0, 1.0, n, dtype=p.dtype, device=p.device)
    target = frac * total  # [..., n]
    idx = torch.searchsorted(cum.contiguous(), target.contiguous(), right=True).clamp(1, p.shape[-2] - 1)
    lo, hi = idx - 1, idx
    c_lo, c_hi = cum.gather(-1, lo), cum.gather(-1, hi)
    span = c_hi - c_lo
    t = torch.where(
        span > 0, (target - c_lo) / torch.where(span > 0, span, torch.ones_like(span)), torch.zeros_like(span)
    )
    t = t.clamp(0.0, 1.0).unsqueeze(-1)
    gather = lambda i: p.gather(-2, i.unsqueeze(-1).expand(*i.shape, p.shape[-1]))
    out = gather(lo) * (1 - t) + gather(hi) * t
    out[..., -1, :] = p[..., -1, :]  # exact end point despite float error
    return out


def _dedupe_consecutive(xy: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    if xy.shape[0] <= 1:
        return xy
    keep = torch.ones(xy.shape[0], dtype=torch.bool)
    keep[1:] = (xy[1:] - xy[:-1]).norm(dim=-1) > eps
    return xy[keep]


def _image_path(traj_world: Any, camera: Camera, cfg: WaypointConfig) -> torch.Tensor:
    """Project a ``[T, 3]`` path and apply the out-of-image policy; behind-camera points are always dropped."""
    traj = _as_tensor(traj_world, "trajectory", torch.float64)
    if traj.ndim != 2 or traj.shape[-1] != 3:
        raise ValueError(f"trajectory must be [T, 3], got {tuple(traj.shape)}")
    if camera.intrinsic_cv.ndim != 2:
        raise ValueError("waypoint extraction needs a single camera; use camera.index(i) for batched params")
    proj = camera.project(traj)
    keep = proj.in_front if cfg.out_of_image == "clip" else proj.valid
    xy = proj.normalized[keep]
    if cfg.out_of_image == "clip":
        xy = xy.clamp(0.0, 1.0)
    return _dedupe_consecutive(xy)


def correction_waypoints(ee_traj_world: Any, camera: Camera, cfg: WaypointConfig = WaypointConfig()) -> torch.Tensor:
    """The h^v-correction prompt: the *full* remaining EE path ``[T, 3]`` -> ``[P <= max_points, 2]`` normalized.

    Keeping the whole path (not just its end) is what lets a prompt show a curved route around a rack
    post. Resampling is by image-space arc length so that the drawn points and the VLM target are evenly
    spread along what the policy sees. Returns an empty sequence when no point projects in front of the
    camera, one point when the projected path is shorter than ``cfg.min_length``.
    """
    xy = _image_path(ee_traj_world, camera, cfg)
    if xy.shape[0] == 0:
        return empty_waypoints()
    length = (xy[1:] - xy[:-1]).norm(dim=-1).sum() if xy.shape[0] > 1 else torch.zeros(())
    if float(length) < cfg.min_length:
        return xy[:1].float()
    return resample_polyline(xy, min(cfg.max_points, xy.shape[0])).float()


def continuation_waypoints(
    ee_pos_world: Any, subgoal_world: Any, camera: Camera, cfg: WaypointConfig = WaypointConfig()
) -> torch.Tensor:
    """The task-continuation prompt: an arrow from the current EE position ``[3]`` toward the next subgoal ``[3]``.

    With ``continuation_points > 2`` the straight 3D segment is sampled before projection, so the drawn
    arrow follows the segment's perspective image exactly.
    """
    a = _as_tensor(ee_pos_world, "ee_pos_world", torch.float64).reshape(-1)
    b = _as_tensor(subgoal_world, "subgoal_world", torch.float64).reshape(-1)
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"ee_pos_world and subgoal_world must be [3], got {tuple(a.shape)}, {tuple(b.shape)}")
    s = torch.linspace(0.0, 1.0, cfg.continuation_points, dtype=torch.float64).unsqueeze(-1)
    xy = _image_path(a + s * (b - a), camera, cfg)
    if xy.shape[0] == 0:
        return empty_waypoints()
    if xy.shape[0] == 1 or float((xy[-1] - xy[0]).norm()) < cfg.min_length:
        return xy[:1].float()
    return xy.float()


def prompt_waypoints(
    kind: int | PromptKind,
    camera: Camera,
    ee_traj_world: Any = None,
    subgoal_world: Any = None,
    cfg: WaypointConfig = WaypointConfig(),
) -> torch.Tensor:
    """Waypoints for a frame of a trajectory of the given kind.

    ``CORRECTION`` needs the remaining EE path ``ee_traj_world [T, 3]``; ``CONTINUATION`` needs the
    current EE position (``ee_traj_world[0]`` or a ``[3]``) and ``subgoal_world [3]``; ``NONE`` gives ``[0, 2]``.
    """
    kind = PromptKind(int(kind))
    if kind == PromptKind.NONE:
        return empty_waypoints()
    if ee_traj_world is None:
        raise ValueError(f"{kind.name} prompts need ee_traj_world")
    traj = _as_tensor(ee_traj_world, "ee_traj_world", torch.float64)
    if kind == PromptKind.CORRECTION:
        return correction_waypoints(traj, camera, cfg)
    if subgoal_world is None:
        raise ValueError("CONTINUATION prompts need subgoal_world")
    start = traj.reshape(-1, 3)[0]
    return continuation_waypoints(start, subgoal_world, camera, cfg)


def episode_waypoints(
    kind: int | PromptKind,
    ee_traj_world: Any,
    camera: Camera,
    subgoals_world: Any = None,
    cfg: WaypointConfig = WaypointConfig(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame waypoints of a whole trajectory, in the episode layout ``extras/waypoints`` / ``waypoints_len``.

    ``ee_traj_world [T, 3]`` is the prompted arm's EE path. For ``CORRECTION`` frame ``t`` gets the
    remaining path ``ee[t:]`` (the motion still needed to reach h*); for ``CONTINUATION`` the arrow from
    ``ee[t]`` to ``subgoals_world[t]`` (``[T, 3]``, or ``[3]`` for one subgoal); ``NONE`` gives zeros.
    Returns ``(waypoints float [T, P, 2], lengths long [T])`` with ``P = cfg.max_points``.
    """
    kind = PromptKind(int(kind))
    traj = _as_tensor(ee_traj_world, "ee_traj_world", torch.float64)
    if traj.ndim != 2 or traj.shape[-1] != 3:
        raise ValueError(f"ee_traj_world must be [T, 3], got {tuple(traj.shape)}")
    n = traj.shape[0]
    P = max(cfg.max_points, cfg.continuation_points)
    if kind == PromptKind.NONE:
        return torch.zeros(n, P, 2), torch.zeros(n, dtype=torch.long)
    if kind == PromptKind.CORRECTION:
        seqs = [correction_waypoints(traj[t:], camera, cfg) for t in range(n)]
    else:
        if subgoals_world is None:
            raise ValueError("CONTINUATION prompts need subgoals_world")
        goals = _as_tensor(subgoals_world, "subgoals_world", torch.float64)
        goals = goals.reshape(1, 3).expand(n, 3) if goals.numel() == 3 else goals
        if goals.shape != (n, 3):
            raise ValueError(f"subgoals_world must be [3] or [T={n}, 3], got {tuple(goals.shape)}")
        seqs = [continuation_waypoints(traj[t], goals[t], camera, cfg) for t in range(n)]
    return pad_waypoints(seqs, P)


def prompt_kind_for(hv: Any, h_star: Any) -> torch.Tensor:
    """Deployment rule: the VLM's waypoints are a correction (cyan) where ``hv != h*``, else a continuation."""
    hv_t = _as_tensor(hv, "hv", torch.long)
    hs_t = _as_tensor(h_star, "h_star", torch.long)
    return torch.where(hv_t != hs_t, int(PromptKind.CORRECTION), int(PromptKind.CONTINUATION)).long()


def check_waypoints(waypoints: Any, name: str = "waypoints", atol: float = 1e-4) -> torch.Tensor:
    """Validate one ``[P, 2]`` normalized sequence (finite, within ``[0, 1]`` up to ``atol``) -> float32."""
    w = _as_tensor(waypoints, name)
    if w.numel() == 0:
        return empty_waypoints()
    if w.ndim != 2 or w.shape[-1] != 2:
        raise ValueError(f"{name} must be [P, 2], got {tuple(w.shape)}")
    w = w.float()
    if not torch.isfinite(w).all():
        raise ValueError(f"{name} contains NaN or inf")
    if (w < -atol).any() or (w > 1 + atol).any():
        raise ValueError(f"{name} must be normalized to [0, 1], got range [{float(w.min()):.4g}, {float(w.max()):.4g}]")
    return w.clamp(0.0, 1.0)


def pad_waypoints(seqs: Sequence[Any], max_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ragged ``[P_i, 2]`` sequences -> ``(waypoints [B, max_points, 2] zero-padded, lengths long [B])``."""
    out = torch.zeros(len(seqs), max_points, 2, dtype=torch.float32)
    lengths = torch.zeros(len(seqs), dtype=torch.long)
    for i, s in enumerate(seqs):
        w = check_waypoints(s, f"waypoints[{i}]")
        if w.shape[0] > max_points:
            raise ValueError(f"waypoints[{i}] has {w.shape[0]} points, more than max_points={max_points}")
        out[i, : w.shape[0]] = w
        lengths[i] = w.shape[0]
    return out, lengths


def unpad_waypoints(waypoints: Any, lengths: Any) -> list[torch.Tensor]:
    """Inverse of :func:`pad_waypoints`."""
    w = _as_tensor(waypoints, "waypoints")
    n = _as_tensor(lengths, "lengths", torch.long).reshape(-1)
    if w.ndim != 3 or w.shape[-1] != 2 or w.shape[0] != n.shape[0]:
        raise ValueError(f"need waypoints [B, P, 2] and lengths [B], got {tuple(w.shape)}, {tuple(n.shape)}")
    if (n < 0).any() or (n > w.shape[1]).any():
        raise ValueError(f"lengths must lie in [0, {w.shape[1]}], got {n.tolist()}")
    return [w[i, : int(n[i])].float() for i in range(w.shape[0])]


# --------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PromptStyle:
    """The drawing convention shared by dataset reading, VLA training and deployment.

    Sizes are fractions of ``min(H, W)`` so a prompt looks the same at every resolution. Colours are
    RGB (the images are RGB). Save ``config.to_dict(style)`` beside a dataset or checkpoint and rebuild with
    ``config.build(PromptStyle, d)`` (saved lists back to tuples, unknown keys refused) so deployment draws
    exactly what training drew.
    """

    correction_color: tuple[int, int, int] = (0, 255, 255)  # cyan, as in the paper's figures
    continuation_color: tuple[int, int, int] = (0, 255, 0)  # green
    alpha: float = 0.85  # opacity of the prompt layer
    line_width: float = 0.012  # polyline thickness / min(H, W)
    min_line_px: int = 2
    arrow_length: float = 0.065  # arrowhead length (tip to base) / min(H, W)
    min_arrow_px: int = 5
    arrow_half_angle_deg: float = 28.0
    antialias: bool = True

    def __post_init__(self) -> None:
        for name in ("correction_color", "continuation_color"):
            c = getattr(self, name)
            if len(c) != 3 or any((not isinstance(v, (int, np.integer))) or not 0 <= v <= 255 for v in c):
                raise ValueError(f"{name} must be 3 ints in [0, 255], got {c!r}")
            object.__setattr__(self, name, tuple(int(v) for v in c))
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not (self.line_width > 0 and self.arrow_length > 0):
            raise ValueError("line_width and arrow_length must be > 0")
        if not 5.0 <= self.arrow_half_angle_deg <= 80.0:
            raise ValueError(f"arrow_half_angle_deg must be in [5, 80], got {self.arrow_half_angle_deg}")

    def color(self, kind: int | PromptKind) -> tuple[int, int, int]:
        kind = PromptKind(int(kind))
        if kind == PromptKind.CORRECTION:
            return self.correction_color
        if kind == PromptKind.CONTINUATION:
            return self.continuation_color
        raise ValueError("PromptKind.NONE has no colour")

    def line_px(self, height: int, width: int) -> int:
        return max(self.min_line_px, int(round(self.line_width * min(height, width))))

    def arrow_px(self, height: int, width: int) -> float:
        return max(float(self.min_arrow_px), self.arrow_length * min(height, width))


DEFAULT_STYLE = PromptStyle()


def _point_at_arclength(pts: np.ndarray, cum: np.ndarray, s: float) -> np.ndarray:
    i = int(np.clip(np.searchsorted(cum, s, side="right"), 1, len(pts) - 1))
    span = cum[i] - cum[i - 1]
    t = 0.0 if span <= 0 else (s - cum[i - 1]) / span
    return pts[i - 1] * (1 - t) + pts[i] * t


def _draw_arrow_coverage(
    cov: np.ndarray, pts: np.ndarray, thickness: int, head_len: float, half_angle: float, aa: bool
) -> None:
    """Polyline + filled arrowhead into a single-channel coverage mask (255 = fully covered)."""
    line_type = cv2.LINE_AA if aa else cv2.LINE_8
    if len(pts) == 1 or np.ptp(pts, axis=0).max() < 1e-9:  # a single point: a dot marks the target
        radius = max(2, int(round(1.2 * thickness)))
        cv2.circle(
            cov, tuple(int(v) for v in _fixed(pts[:1])[0, 0]), radius * _SUBPIXEL, 255, -1, line_type, _SUBPIXEL_SHIFT
        )
        return
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    tip = pts[-1]
    # Direction of the head: from the point one head-length back along the path, not the last (possibly
    # tiny) segment, so a dense or jittery path still gets a well-defined arrow.
    back = _point_at_arclength(pts, cum, max(0.0, total - head_len))
    d = tip - back
    if np.linalg.norm(d) < 1e-9:
        d = tip - pts[0]
    d = d / max(np.linalg.norm(d), 1e-12)
    head = min(head_len, max(total, 0.5 * head_len))
    if total > 0.6 * head:  # stop the line inside the head so its round cap cannot poke past the tip
        cut = total - 0.6 * head
        k = int(np.searchsorted(cum, cut, side="right"))
        line = np.concatenate([pts[:k], _point_at_arclength(pts, cum, cut)[None]], axis=0)
        if len(line) >= 2:
            cv2.polylines(cov, [_fixed(line)], False, 255, thickness, line_type, _SUBPIXEL_SHIFT)
    w = head * math.tan(half_angle)
    normal = np.array([-d[1], d[0]])
    base = tip - d * head
    tri = np.stack([tip, base + normal * w, base - normal * w])
    cv2.fillPoly(cov, [_fixed(tri)], 255, line_type, _SUBPIXEL_SHIFT)


def _prompt_coverage(h: int, w: int, waypoints: Any, kind: int | PromptKind, style: PromptStyle) -> np.ndarray | None:
    """Single-channel coverage ``uint8 [H, W]`` of a prompt, or None when nothing is drawn."""
    kind = PromptKind(int(kind))
    wp = check_waypoints(waypoints)
    if kind == PromptKind.NONE:
        if wp.shape[0]:
            raise ValueError(f"PromptKind.NONE with {wp.shape[0]} waypoints: nominal frames carry no prompt")
        return None
    if wp.shape[0] == 0:
        return None
    cov = np.zeros((h, w), dtype=np.uint8)
    pts = _to_pixels(wp.double().numpy(), h, w)
    _draw_arrow_coverage(
        cov, pts, style.line_px(h, w), style.arrow_px(h, w), math.radians(style.arrow_half_angle_deg), style.antialias
    )
    return cov


def render_prompt_layer(
    image_size: Sequence[int], waypoints: Any, kind: int | PromptKind, style: PromptStyle = DEFAULT_STYLE
) -> np.ndarray:
    """The transparent prompt layer: RGBA uint8 ``[H, W, 4]`` (alpha 0 where nothing is drawn).

    Deterministic: the same inputs give the same bytes (cv2 rasterization at 1/16 px, no randomness).
    """
    h, w = _check_image_size(image_size)
    layer = np.zeros((h, w, 4), dtype=np.uint8)
    cov = _prompt_coverage(h, w, waypoints, kind, style)
    if cov is None:
        return layer
    layer[..., 3] = np.round(cov.astype(np.float32) * style.alpha).astype(np.uint8)
    layer[layer[..., 3] > 0, :3] = np.array(style.color(kind), dtype=np.uint8)
    return layer


def blend_layer(image: np.ndarray, layer: np.ndarray) -> np.ndarray:
    """Alpha-blend an RGBA layer onto a uint8 RGB image (pixels with alpha 0 keep their exact bytes)."""
    out = np.ascontiguousarray(image).copy()
    _blend_into(out, layer[..., 3], layer[..., :3])
    return out


def _blend_into(out: np.ndarray, alpha_u8: np.ndarray, color: Any) -> None:
    """In place, touching only pixels with non-zero alpha (a prompt covers a few percent of the image)."""
    mask = alpha_u8 > 0
    if not mask.any():
        return
    a = alpha_u8[mask].astype(np.float32)[:, None] / 255.0
    c = np.asarray(color, dtype=np.float32)
    if c.ndim == 3:
        c = c[mask]
    px = out[mask].astype(np.float32)
    out[mask] = np.clip(np.rint(px * (1.0 - a) + c * a), 0, 255).astype(np.uint8)


def _draw_into(out: np.ndarray, waypoints: Any, kind: int | PromptKind, style: PromptStyle) -> None:
    h, w = out.shape[:2]
    cov = _prompt_coverage(h, w, waypoints, kind, style)
    if cov is not None:
        alpha = np.round(cov.astype(np.float32) * style.alpha).astype(np.uint8)
        _blend_into(out, alpha, style.color(kind))


def draw_prompt(image: Any, waypoints: Any, kind: int | PromptKind, style: PromptStyle = DEFAULT_STYLE) -> Any:
    """Draw one prompt on an RGB uint8 ``[H, W, 3]`` image (numpy or torch; returns the same type, a new array).

    ``waypoints [P, 2]`` are normalized and in temporal order; the arrowhead sits on the last one. An
    empty sequence (or kind NONE with no waypoints) returns a byte-identical copy.
    """
    arr, ref = _image_to_numpy(image)
    wp = check_waypoints(waypoints)
    out = np.ascontiguousarray(arr).copy()
    if wp.shape[0]:
        _draw_into(out, wp, kind, style)
    return _like(out, ref)


def draw_prompts(images: Any, waypoints: Any, lengths: Any, kinds: Any, style: PromptStyle = DEFAULT_STYLE) -> Any:
    """Batched :func:`draw_prompt`: ``images [B, H, W, 3]``, ``waypoints [B, P, 2]`` (padded), ``lengths [B]``,
    ``kinds [B]``.

    Frames with length 0 are copied unchanged; a NONE frame with a non-zero length is an error (the data
    disagrees with itself).
    """
    arr, ref = _image_to_numpy(images, "images", batched=True)
    b = arr.shape[0]
    kinds_t = _as_tensor(kinds, "kinds", torch.long).reshape(-1)
    seqs = unpad_waypoints(waypoints, lengths)
    if len(seqs) != b or kinds_t.shape[0] != b:
        raise ValueError(f"batch sizes differ: images {b}, waypoints {len(seqs)}, kinds {kinds_t.shape[0]}")
    out = arr.copy()
    for i in range(b):
        if seqs[i].shape[0] or int(kinds_t[i]) == int(PromptKind.NONE):
            _draw_into(out[i], seqs[i], int(kinds_t[i]), style)  # NONE + waypoints raises inside
    return _like(out, ref)


# --------------------------------------------------------------------------------------------------
# Text formats (the VLM's targets)
# --------------------------------------------------------------------------------------------------

WAYPOINT_GRID = 1000  # normalized coords are written as integers q = floor(x * 1000) in [0, 999]
WP_OPEN, WP_CLOSE = "<wp>", "</wp>"
EMPTY_WAYPOINTS_TEXT = WP_OPEN + WP_CLOSE  # the nominal target: "no prompt"
HV_OPEN, HV_CLOSE = "<hv>", "</hv>"
MAX_TEXT_CHARS = 100_000  # longer model output is rejected before any regex runs
# ASCII digits only: `\d` would also read fullwidth or Arabic-Indic digits (and int() would accept them)
_PAIR_RE = re.compile(r"\(\s*([+-]?[0-9]{1,7})\s*,\s*([+-]?[0-9]{1,7})\s*\)")
_SEP_RE = re.compile(r"\s*,\s*")
_HV_RE = re.compile(r"<hv>\s*([+-]?[0-9]{1,7})\s*</hv>")


def format_waypoints(waypoints: Any) -> str:
    """``[P, 2]`` normalized -> ``"<wp>(x1,y1),(x2,y2),...</wp>"`` with integers in ``[0, 1000)``.

    Integer grid coordinates tokenize into few tokens and leave no float formatting ambiguity; a
    1/1000 grid is below a pixel at the resolutions VLMs see. Empty input gives ``"<wp></wp>"``.
    """
    w = check_waypoints(waypoints)
    q = torch.clamp(torch.floor(w.double() * WAYPOINT_GRID), 0, WAYPOINT_GRID - 1).long().tolist()
    return WP_OPEN + ",".join(f"({x},{y})" for x, y in q) + WP_CLOSE


def _text_or_reason(text: Any) -> tuple[str | None, str | None]:
    if isinstance(text, (bytes, bytearray, memoryview)):
        text = bytes(text).decode("utf-8", errors="replace")
    if not isinstance(text, str):
        return None, f"expected text, got {type(text).__name__}"
    if len(text) > MAX_TEXT_CHARS:
        return None, f"output too long ({len(text)} > {MAX_TEXT_CHARS} chars)"
    return text, None


def parse_waypoints(text: Any, max_points: int = 64) -> tuple[torch.Tensor, str | None]:
    """Parse the VLM's waypoint output. Never raises.

    Returns ``(waypoints [P, 2] float32 normalized, None)`` on success (``P = 0`` for ``"<wp></wp>"``),
    or ``(empty [0, 2], reason)`` when the output is malformed: an absent or unterminated block, a
    broken pair, a coordinate outside ``[0, 1000)`` or more than ``max_points`` points. A malformed
    output draws nothing rather than a guess, so a confused VLM leaves the observation unchanged.
    Text around the first ``<wp>...</wp>`` block is ignored. Integers decode to grid-cell centres.
    """
    try:
        s, reason = _text_or_reason(text)
        if s is None:
            return empty_waypoints(), reason
        start = s.find(WP_OPEN)
        if start < 0:
            return empty_waypoints(), "no <wp> block"
        end = s.find(WP_CLOSE, start + len(WP_OPEN))
        if end < 0:
            return empty_waypoints(), "unterminated <wp> block"
        body = s[start + len(WP_OPEN) : end]
        if not body.strip():
            return empty_waypoints(), None
        pairs: list[tuple[int, int]] = []
        pos = 0
        for m in _PAIR_RE.finditer(body):
            sep = body[pos : m.start()]
            ok = sep.strip() == "" if not pairs else _SEP_RE.fullmatch(sep) is not None
            if not ok:
                return empty_waypoints(), f"malformed waypoint list near {sep[:20]!r}"
            pairs.append((int(m.group(1)), int(m.group(2))))
            if len(pairs) > max_points:
                return empty_waypoints(), f"more than {max_points} waypoints"
            pos = m.end()
        tail = body[pos:]
        if not pairs or tail.strip():
            return empty_waypoints(), f"malformed waypoint list near {tail[:20]!r}"
        q = torch.tensor(pairs, dtype=torch.float64)
        if (q < 0).any() or (q >= WAYPOINT_GRID).any():
            return empty_waypoints(), f"coordinate outside [0, {WAYPOINT_GRID})"
        return ((q + 0.5) / WAYPOINT_GRID).float(), None
    except Exception as e:
        return empty_waypoints(), f"parser error: {type(e).__name__}"


def format_hv(hv: int) -> str:
    """The first VLM call's target: ``"<hv>-1</hv>"`` (signed integer h^v)."""
    if isinstance(hv, torch.Tensor):
        if hv.numel() != 1:
            raise ValueError(f"format_hv takes one integer, got a tensor of shape {tuple(hv.shape)}")
        hv = hv.item()
    if isinstance(hv, float) and not float(hv).is_integer() or isinstance(hv, bool):
        raise ValueError(f"h^v must be an integer, got {hv!r}")
    return f"{HV_OPEN}{int(hv)}{HV_CLOSE}"


def parse_hv(text: Any, max_abs: int = 99) -> tuple[int | None, str | None]:
    """Parse ``"<hv>k</hv>"`` from model output. Never raises: ``(k, None)`` or ``(None, reason)``."""
    try:
        s, reason = _text_or_reason(text)
        if s is None:
            return None, reason
        m = _HV_RE.search(s)
        if m is None:
            return None, "no <hv>integer</hv> block"
        v = int(m.group(1))
        if abs(v) > max_abs:
            return None, f"h^v {v} outside [-{max_abs}, {max_abs}]"
        return v, None
    except Exception as e:
        return None, f"parser error: {type(e).__name__}"


def hv_question(instruction: str) -> str:
    """User text of the VLM's first call f_hv (the image precedes it in the same turn)."""
    return f"Task: {instruction}\nWhat is the current virtual h-signature h^v of the scene? Answer as <hv>integer</hv>."


def waypoint_question(instruction: str, hv: int, h_star: int) -> str:
    """User text of the waypoint call f_way(o, l, h^v, h*); its answer is :func:`format_waypoints`'s text."""
    return (
        f"Task: {instruction}\n"
        f"The current virtual h-signature is h^v = {int(hv)}; the demonstrated one is h^v* = {int(h_star)}.\n"
        "Give the image-space end-effector waypoints that guide the robot as <wp>(x,y),...</wp> with integer "
        "coordinates in [0, 1000) (x right, y down), or <wp></wp> if no guidance is needed."
    )
