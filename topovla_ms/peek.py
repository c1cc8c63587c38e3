"""The PEEK baseline's image representation and labels (Zhang et al. 2025, arXiv:2509.18282).

PEEK's VLM predicts two point sets per frame: a 2D *gripper path* (what to do) and *masking points*
(where to look). Both are drawn onto every image the policy sees, for H steps until the VLM is asked
again:

- the path is an open polyline from the current gripper position to the sub-trajectory's end, coloured
  by a time gradient from dark red to bright red, drawn opaque on top of the image (PEEK follows HAMSTER
  here), after Ramer-Douglas-Peucker simplification;
- the image is blacked out except for squares of half-size ``mask_pixels`` around each masking point;
  PEEK adds the path points to the masking points, so the route itself stays visible.

Labels come from PEEK's automatic recipe, here with the simulator's privileged state instead of its
point tracker: the trajectory is split into sub-trajectories at gripper open/close events; for a frame
at time t the path is the end-effector's projected positions from t to the end of its sub-trajectory,
and the masking points are the points on objects that *move* during the episode (or, optionally, the
sub-trajectory) plus the moving grippers, at their positions at time t. Static scene structure (the rack
posts, the ring) is not a moving point, so PEEK masks it out;
that is the behaviour the paper's comparison is about, and nothing here adds it back.

Two arms: PEEK's format has one gripper path. For bimanual frames we give one path per arm that moves
in the sub-trajectory, all drawn with the same gradient (PEEK has no per-arm convention), and write
one ``TRAJECTORY:`` block per path in the text target; a single-arm label is exactly PEEK's format.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from topovla_ms.prompts import MAX_TEXT_CHARS, Camera, check_waypoints, empty_waypoints, resample_polyline
from topovla_ms.raster import SUBPIXEL_SHIFT as _SUBPIXEL_SHIFT
from topovla_ms.raster import as_tensor as _as_tensor
from topovla_ms.raster import fixed as _fixed
from topovla_ms.raster import image_to_numpy as _image_to_numpy
from topovla_ms.raster import like as _like
from topovla_ms.raster import to_pixels as _to_pixels

__all__ = [
    "PEEK_KEYS",
    "PeekStyle",
    "DEFAULT_PEEK_STYLE",
    "PeekPrompt",
    "PeekLabelConfig",
    "rdp_simplify",
    "peek_region",
    "peek_mask",
    "draw_peek_path",
    "draw_peek",
    "subtrajectory_bounds",
    "peek_labels",
    "episode_peek_labels",
    "pack_peek",
    "unpack_peek",
    "draw_peek_batch",
    "format_peek",
    "parse_peek",
    "peek_question",
]


@dataclass(frozen=True)
class PeekStyle:
    """PEEK's drawing convention; sizes are fractions of ``min(H, W)``.

    PEEK's released code uses a 3 px line, 2 px RDP tolerance and 10-25 px mask squares at its policy
    resolutions; the defaults here reproduce those proportions at 224 px. Saved and read back like
    `PromptStyle` (``config.to_dict`` / ``config.build``).
    """

    path_color_start: tuple[int, int, int] = (64, 0, 0)  # RGB, first path segment (dark red)
    path_color_end: tuple[int, int, int] = (255, 0, 0)  # last segment (bright red)
    line_width: float = 0.0134  # ~3 px at 224
    min_line_px: int = 1
    mask_half_size: float = 0.09  # half side of the kept square around a masking point (~20 px at 224)
    mask_shape: str = "square"  # PEEK keeps axis-aligned squares; "disk" is offered for ablations
    include_path_in_mask: bool = True  # PEEK concatenates the path points to the masking points
    rdp_tolerance: float = 0.009  # path simplification tolerance (~2 px at 224); 0 disables
    empty_mask: str = "keep"  # no masking points: "keep" the image or "black" it out entirely

    def __post_init__(self) -> None:
        for name in ("path_color_start", "path_color_end"):
            c = getattr(self, name)
            if len(c) != 3 or any(not 0 <= int(v) <= 255 for v in c):
                raise ValueError(f"{name} must be 3 ints in [0, 255], got {c!r}")
            object.__setattr__(self, name, tuple(int(v) for v in c))
        if self.mask_shape not in ("square", "disk"):
            raise ValueError(f"mask_shape must be 'square' or 'disk', got {self.mask_shape!r}")
        if self.empty_mask not in ("keep", "black"):
            raise ValueError(f"empty_mask must be 'keep' or 'black', got {self.empty_mask!r}")
        if not (self.line_width > 0 and self.mask_half_size > 0 and self.rdp_tolerance >= 0):
            raise ValueError("line_width and mask_half_size must be > 0, rdp_tolerance >= 0")

    def line_px(self, height: int, width: int) -> int:
        return max(self.min_line_px, int(round(self.line_width * min(height, width))))

    def mask_px(self, height: int, width: int) -> int:
        return max(1, int(round(self.mask_half_size * min(height, width))))


DEFAULT_PEEK_STYLE = PeekStyle()


@dataclass(frozen=True)
class PeekPrompt:
    """One frame's PEEK representation (what its VLM predicts and what is drawn)."""

    paths: tuple[torch.Tensor, ...]  # each [P_i, 2] normalized, temporal order
    mask_points: torch.Tensor  # [K, 2] normalized
    arms: tuple[int, ...] = ()  # which arm each path belongs to (labels only; the VLM does not say)

    def __post_init__(self) -> None:
        object.__setattr__(self, "paths", tuple(check_waypoints(p, "path") for p in self.paths))
        object.__setattr__(self, "mask_points", check_waypoints(self.mask_points, "mask_points"))


# --------------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------------


def rdp_simplify(points: Any, tolerance: float) -> torch.Tensor:
    """Ramer-Douglas-Peucker simplification of a ``[N, 2]`` polyline (ends kept), as PEEK applies to paths."""
    p = _as_tensor(points, "points", torch.float64)
    if p.ndim != 2 or p.shape[-1] != 2:
        raise ValueError(f"points must be [N, 2], got {tuple(p.shape)}")
    n = p.shape[0]
    if n <= 2 or tolerance <= 0:
        return p.float()
    pts = p.numpy()
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    stack = [(0, n - 1)]
    while stack:  # iterative, so long paths cannot hit the recursion limit
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = pts[i], pts[j]
        ab = b - a
        rel = pts[i + 1 : j] - a
        denom = float(np.hypot(*ab))
        if denom < 1e-12:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        else:
            dist = np.abs(ab[0] * rel[:, 1] - ab[1] * rel[:, 0]) / denom
        k = int(np.argmax(dist))
        if dist[k] > tolerance:
            m = i + 1 + k
            keep[m] = True
            stack.extend([(i, m), (m, j)])
    return torch.from_numpy(pts[keep]).float()


def peek_region(image_size: Sequence[int], mask_points: Any, half_size_px: int, shape: str = "square") -> np.ndarray:
    """Boolean ``[H, W]``: True inside the union of the regions kept around the masking points."""
    h, w = (int(s) for s in image_size)
    pts = check_waypoints(mask_points, "mask_points")
    keep = np.zeros((h, w), dtype=bool)
    if pts.shape[0] == 0:
        return keep
    px = _to_pixels(pts.double().numpy(), h, w)
    if shape == "square":
        # PEEK: img[y - r : y + r, x - r : x + r] around the integer pixel of each point
        for x, y in np.rint(px).astype(int):
            keep[
                max(0, y - half_size_px) : max(0, y + half_size_px), max(0, x - half_size_px) : max(0, x + half_size_px)
            ] = True
    elif shape == "disk":
        yy, xx = np.mgrid[0:h, 0:w]
        for x, y in px:
            keep |= (xx - x) ** 2 + (yy - y) ** 2 <= half_size_px**2
    else:
        raise ValueError(f"shape must be 'square' or 'disk', got {shape!r}")
    return keep


def peek_mask(
    image: Any, mask_points: Any, half_size: float | None = None, style: PeekStyle = DEFAULT_PEEK_STYLE
) -> Any:
    """Black out every pixel outside the regions around ``mask_points [K, 2]`` (normalized).

    ``half_size`` (fraction of ``min(H, W)``) overrides ``style.mask_half_size``. Returns the input's type.
    """
    arr, ref = _image_to_numpy(image)
    h, w = arr.shape[:2]
    pts = check_waypoints(mask_points, "mask_points")
    if pts.shape[0] == 0:
        return _like(arr.copy() if style.empty_mask == "keep" else np.zeros_like(arr), ref)
    r = style.mask_px(h, w) if half_size is None else max(1, int(round(half_size * min(h, w))))
    keep = peek_region((h, w), pts, r, style.mask_shape)
    return _like(arr * keep[..., None].astype(np.uint8), ref)


def draw_peek_path(image: Any, path: Any, style: PeekStyle = DEFAULT_PEEK_STYLE) -> Any:
    """Draw one PEEK path ``[P, 2]``: dark red at its start to bright red at its end, drawn opaque.

    Opaque overwrite (not blending) matches PEEK: path pixels replace the image's. No arrowhead; the
    direction is carried by the gradient. PEEK's code colours whole segments by vertex index after RDP
    simplification, which turns a straight path into one dark segment; here the colour follows arc
    length in short (~2 line widths) pieces, so every path shows its direction.
    """
    arr, ref = _image_to_numpy(image)
    out = np.ascontiguousarray(arr).copy()
    wp = check_waypoints(path, "path")
    if wp.shape[0] == 0:
        return _like(out, ref)
    h, w = arr.shape[:2]
    px = _to_pixels(wp.double().numpy(), h, w)
    tol = style.rdp_tolerance * min(h, w)
    if tol > 0 and px.shape[0] > 2:
        px = rdp_simplify(px, tol).double().numpy()
    thick = style.line_px(h, w)
    seg = np.linalg.norm(np.diff(px, axis=0), axis=1) if px.shape[0] > 1 else np.zeros(0)
    total = float(seg.sum())
    if px.shape[0] == 1 or total < 1e-6:
        c = style.path_color_end
        cv2.circle(
            out,
            tuple(int(v) for v in _fixed(px[:1])[0, 0]),
            max(1, thick) << _SUBPIXEL_SHIFT,
            c,
            -1,
            cv2.LINE_8,
            _SUBPIXEL_SHIFT,
        )
        return _like(out, ref)
    n = max(2, int(math.ceil(total / max(3.0 * thick, 4.0))) + 1)
    dense = resample_polyline(torch.from_numpy(px), n).numpy()
    # keep the RDP corners exactly: merge them into the dense samples by arc length
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    dcum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s_all = np.unique(np.concatenate([cum, dcum * (total / max(dcum[-1], 1e-12))]))
    pts = np.stack([np.interp(s_all, cum, px[:, 0]), np.interp(s_all, cum, px[:, 1])], axis=-1)
    fx = _fixed(pts).reshape(-1, 2).tolist()
    frac = np.clip(0.5 * (s_all[:-1] + s_all[1:]) / total, 0.0, 1.0)[:, None]
    a, b = np.array(style.path_color_start, np.float64), np.array(style.path_color_end, np.float64)
    colors = np.rint(a + (b - a) * frac).astype(int).tolist()
    for i in range(len(pts) - 1):
        cv2.line(out, tuple(fx[i]), tuple(fx[i + 1]), tuple(colors[i]), thick, cv2.LINE_8, _SUBPIXEL_SHIFT)
    return _like(out, ref)


def draw_peek(
    image: Any,
    paths: Any,
    mask_points: Any,
    style: PeekStyle = DEFAULT_PEEK_STYLE,
) -> Any:
    """PEEK's policy input: mask the image around the masking points, then draw the path(s) on top.

    ``paths`` is one ``[P, 2]`` path or a sequence of them (one per arm); a :class:`PeekPrompt` may be
    passed as ``paths`` with ``mask_points=None``.
    """
    if isinstance(paths, PeekPrompt):
        if mask_points is not None:
            raise ValueError("pass either a PeekPrompt or (paths, mask_points), not both")
        paths, mask_points = paths.paths, paths.mask_points
    if isinstance(paths, (list, tuple)):
        path_list = [check_waypoints(p, "path") for p in paths]
    else:
        path_list = [check_waypoints(paths, "path")]
    masks = check_waypoints(mask_points if mask_points is not None else empty_waypoints(), "mask_points")
    if style.include_path_in_mask:
        masks = torch.cat([masks, *path_list], dim=0)
    out = peek_mask(image, masks, style=style)
    for p in path_list:
        out = draw_peek_path(out, p, style)
    return out


# --------------------------------------------------------------------------------------------------
# Labels from simulated data (PEEK's automatic recipe with privileged state)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PeekLabelConfig:
    move_threshold: float = 0.01  # m: an object point / gripper is "moving" if it travels farther than this
    # where motion counts: over the whole "episode" (PEEK's released labelling uses movement across the
    # video, so the box is a masking point before it is lifted) or only within the "subtrajectory"
    scope: str = "episode"
    max_path_points: int = 8  # after RDP, paths are resampled to at most this many points
    rdp_tolerance: float = 0.01  # normalized RDP tolerance for label paths
    max_mask_points: int = 12  # farthest-point subsampling of the object + gripper points

    def __post_init__(self) -> None:
        if self.scope not in ("subtrajectory", "episode"):
            raise ValueError(f"scope must be 'subtrajectory' or 'episode', got {self.scope!r}")
        if self.max_path_points < 2 or self.max_mask_points < 1:
            raise ValueError("max_path_points must be >= 2 and max_mask_points >= 1")


def subtrajectory_bounds(gripper_closed: Any) -> list[tuple[int, int]]:
    """Split ``[T]`` or ``[T, A]`` gripper states into ``[start, end]`` (inclusive) segments at every open/close event.

    PEEK segments trajectories where the gripper changes state; with two arms, an event on either arm
    starts a new segment. The frame where the state changes begins the next segment.
    """
    g = _as_tensor(gripper_closed, "gripper_closed").bool()
    if g.ndim == 1:
        g = g.unsqueeze(-1)
    if g.ndim != 2 or g.shape[0] < 1:
        raise ValueError(f"gripper_closed must be [T] or [T, A] with T >= 1, got {tuple(g.shape)}")
    change = (g[1:] != g[:-1]).any(dim=-1)
    starts = [0] + (torch.nonzero(change).reshape(-1) + 1).tolist()
    ends = [s - 1 for s in starts[1:]] + [g.shape[0] - 1]
    return list(zip(starts, ends))


def _farthest_points(xy: torch.Tensor, k: int) -> torch.Tensor:
    """Deterministic farthest-point subsampling (starting from index 0)."""
    if xy.shape[0] <= k:
        return xy
    chosen = [0]
    d = (xy - xy[0]).norm(dim=-1)
    for _ in range(k - 1):
        i = int(torch.argmax(d))
        chosen.append(i)
        d = torch.minimum(d, (xy - xy[i]).norm(dim=-1))
    return xy[sorted(chosen)]


def peek_labels(
    ee_traj_world: Any,
    object_points_world: Any,
    camera: Camera,
    t: int = 0,
    gripper_closed: Any = None,
    cfg: PeekLabelConfig = PeekLabelConfig(),
) -> PeekPrompt:
    """PEEK's label for frame ``t`` of an episode.

    Args:
        ee_traj_world: ``[T, 3]`` or ``[T, A, 3]`` end-effector (TCP) positions, one column per arm.
        object_points_world: ``[T, N, 3]`` points on the scene objects over time (surface samples of
            the box, cable, rope, ... transformed by their poses); static structure may be included: it
            never moves, so it never becomes a masking point.
        camera: the scene camera (single, not batched).
        t: the frame to label.
        gripper_closed: ``[T]`` or ``[T, A]`` gripper states for sub-trajectory splitting; None treats
            the whole episode as one sub-trajectory.

    Returns a :class:`PeekPrompt` with one path per arm that moves in the sub-trajectory containing
    ``t`` (from its position at ``t`` to the sub-trajectory's end) and masking points on moving objects
    and moving grippers at time ``t``, all in normalized image coordinates.
    """
    ee = _as_tensor(ee_traj_world, "ee_traj_world", torch.float64)
    if ee.ndim == 2:
        ee = ee.unsqueeze(1)
    if ee.ndim != 3 or ee.shape[-1] != 3:
        raise ValueError(f"ee_traj_world must be [T, 3] or [T, A, 3], got {tuple(ee.shape)}")
    obj = _as_tensor(object_points_world, "object_points_world", torch.float64)
    if obj.ndim != 3 or obj.shape[-1] != 3 or obj.shape[0] != ee.shape[0]:
        raise ValueError(f"object_points_world must be [T={ee.shape[0]}, N, 3], got {tuple(obj.shape)}")
    if not (torch.isfinite(ee).all() and torch.isfinite(obj).all()):
        raise ValueError("trajectories contain NaN or inf")
    T = ee.shape[0]
    if not 0 <= t < T:
        raise ValueError(f"t={t} outside [0, {T})")
    if gripper_closed is None:
        seg = (0, T - 1)
    else:
        g = _as_tensor(gripper_closed, "gripper_closed")
        if g.shape[0] != T:
            raise ValueError(f"gripper_closed has {g.shape[0]} frames, trajectories have {T}")
        seg = next(b for b in subtrajectory_bounds(g) if b[0] <= t <= b[1])
    s0, s1 = seg if cfg.scope == "subtrajectory" else (0, T - 1)

    def moved(x: torch.Tensor) -> torch.Tensor:  # x [T', M, 3] -> bool [M]
        return (x - x[:1]).norm(dim=-1).amax(dim=0) > cfg.move_threshold

    arm_moving = moved(ee[s0 : s1 + 1])  # [A]
    obj_moving = moved(obj[s0 : s1 + 1]) if obj.shape[1] else torch.zeros(0, dtype=torch.bool)

    paths, arms = [], []
    for a in range(ee.shape[1]):
        future = ee[t : seg[1] + 1, a]
        if not bool(arm_moving[a]) or (future - future[:1]).norm(dim=-1).max() <= cfg.move_threshold:
            continue
        proj = camera.project(future)
        xy = proj.normalized[proj.in_front].clamp(0.0, 1.0)
        if xy.shape[0] < 2:
            continue
        xy = rdp_simplify(xy, cfg.rdp_tolerance)
        if xy.shape[0] > cfg.max_path_points:
            xy = resample_polyline(xy, cfg.max_path_points)
        paths.append(xy.float())
        arms.append(a)

    pts_world = torch.cat([obj[t][obj_moving], ee[t][arm_moving]], dim=0)
    if pts_world.shape[0]:
        proj = camera.project(pts_world)
        mask_xy = proj.normalized[proj.valid].float()
        mask_xy = _farthest_points(mask_xy, cfg.max_mask_points)
    else:
        mask_xy = empty_waypoints()
    return PeekPrompt(paths=tuple(paths), mask_points=mask_xy, arms=tuple(arms))


def episode_peek_labels(
    ee_traj_world: Any,
    object_points_world: Any,
    camera: Camera,
    gripper_closed: Any = None,
    cfg: PeekLabelConfig = PeekLabelConfig(),
) -> list[PeekPrompt]:
    """:func:`peek_labels` for every frame of an episode (``T`` prompts)."""
    n = _as_tensor(ee_traj_world, "ee_traj_world").shape[0]
    return [peek_labels(ee_traj_world, object_points_world, camera, t, gripper_closed, cfg) for t in range(n)]


PEEK_KEYS = ("peek_paths", "peek_paths_len", "peek_mask", "peek_mask_len")  # the fields of pack_peek, stored per frame


def pack_peek(
    prompts: Sequence[PeekPrompt], max_paths: int = 2, max_path_points: int = 8, max_mask_points: int = 16
) -> dict[str, torch.Tensor]:
    """Fixed-size tensors for storing PEEK prompts beside an episode (zero padded).

    Keys: ``peek_paths [T, max_paths, max_path_points, 2]``, ``peek_paths_len [T, max_paths]``,
    ``peek_mask [T, max_mask_points, 2]``, ``peek_mask_len [T]``. Oversized prompts are an error, not truncated.
    """
    n = len(prompts)
    paths = torch.zeros(n, max_paths, max_path_points, 2)
    plen = torch.zeros(n, max_paths, dtype=torch.long)
    mask = torch.zeros(n, max_mask_points, 2)
    mlen = torch.zeros(n, dtype=torch.long)
    for i, pr in enumerate(prompts):
        if len(pr.paths) > max_paths:
            raise ValueError(f"prompt {i} has {len(pr.paths)} paths > max_paths={max_paths}")
        for j, p in enumerate(pr.paths):
            if p.shape[0] > max_path_points:
                raise ValueError(f"prompt {i} path {j} has {p.shape[0]} points > max_path_points={max_path_points}")
            paths[i, j, : p.shape[0]] = p
            plen[i, j] = p.shape[0]
        k = pr.mask_points.shape[0]
        if k > max_mask_points:
            raise ValueError(f"prompt {i} has {k} mask points > max_mask_points={max_mask_points}")
        mask[i, :k] = pr.mask_points
        mlen[i] = k
    return dict(peek_paths=paths, peek_paths_len=plen, peek_mask=mask, peek_mask_len=mlen)


def unpack_peek(packed: Mapping[str, Any]) -> list[PeekPrompt]:
    """Inverse of :func:`pack_peek` (empty paths are dropped)."""
    try:
        paths = _as_tensor(packed["peek_paths"], "peek_paths").float()
        plen = _as_tensor(packed["peek_paths_len"], "peek_paths_len", torch.long)
        mask = _as_tensor(packed["peek_mask"], "peek_mask").float()
        mlen = _as_tensor(packed["peek_mask_len"], "peek_mask_len", torch.long)
    except KeyError as e:
        raise KeyError(f"packed PEEK prompts miss {e.args[0]!r}") from e
    if (
        paths.ndim != 4
        or plen.shape != paths.shape[:2]
        or mask.ndim != 3
        or mlen.shape != mask.shape[:1]
        or mask.shape[0] != paths.shape[0]
    ):
        raise ValueError("inconsistent packed PEEK shapes")
    if (plen < 0).any() or (plen > paths.shape[2]).any() or (mlen < 0).any() or (mlen > mask.shape[1]).any():
        raise ValueError("packed PEEK lengths out of range")
    out = []
    for i in range(paths.shape[0]):
        ps = tuple(paths[i, j, : int(plen[i, j])] for j in range(paths.shape[1]) if int(plen[i, j]) > 0)
        out.append(PeekPrompt(paths=ps, mask_points=mask[i, : int(mlen[i])]))
    return out


def draw_peek_batch(images: Any, packed: Mapping[str, Any], style: PeekStyle = DEFAULT_PEEK_STYLE) -> Any:
    """PEEK's policy inputs for a batch: ``images [B, H, W, 3]`` with :func:`pack_peek` tensors of batch ``B``."""
    arr, ref = _image_to_numpy(images, "images", batched=True)
    prompts = unpack_peek(packed)
    if len(prompts) != arr.shape[0]:
        raise ValueError(f"{arr.shape[0]} images but {len(prompts)} PEEK prompts")
    out = (
        np.stack([draw_peek(arr[i], prompts[i], None, style) for i in range(arr.shape[0])])
        if len(prompts)
        else arr.copy()
    )
    return _like(out, ref)


# --------------------------------------------------------------------------------------------------
# PEEK's text format
# --------------------------------------------------------------------------------------------------

# ASCII digits only: `\d` would also read fullwidth or Arabic-Indic digits (and float() would accept them)
_FLOAT_PAIR_RE = re.compile(
    r"\(\s*([0-9]{1,3}(?:\.[0-9]{1,6})?|\.[0-9]{1,6})\s*,\s*([0-9]{1,3}(?:\.[0-9]{1,6})?|\.[0-9]{1,6})\s*\)"
)


def _ans_body(chunk: str) -> str | None:
    """The text of the first ``<ans>...</ans>`` in ``chunk`` (None if there is none), in linear time: the
    leftmost ``<ans>`` and the first ``</ans>`` after it (what a lazy regex finds, without its quadratic
    retries from every ``<ans>`` of an unterminated output)."""
    start = chunk.find("<ans>")
    if start < 0:
        return None
    end = chunk.find("</ans>", start + 5)
    return None if end < 0 else chunk[start + 5 : end]


_LIST_SEP_RE = re.compile(r"\s*,\s*")


def _fmt_points(p: torch.Tensor) -> str:
    return "<ans>[" + ", ".join(f"({x:.2f}, {y:.2f})" for x, y in p.tolist()) + "]</ans>"


def format_peek(prompt: PeekPrompt) -> str:
    """PEEK's VLM target: ``"TRAJECTORY: <ans>[(0.61, 0.50), ...]</ans> MASK: <ans>[(0.58, 0.47), ...]</ans>"``.

    Two decimals as in PEEK's released data; one ``TRAJECTORY:`` block per path (none moving -> one empty block).
    """
    trajs = prompt.paths if prompt.paths else (empty_waypoints(),)
    return " ".join(f"TRAJECTORY: {_fmt_points(p)}" for p in trajs) + f" MASK: {_fmt_points(prompt.mask_points)}"


def _parse_point_list(body: str) -> torch.Tensor | None:
    s = body.strip()
    if not (s.startswith("[") and s.endswith("]")):
        return None
    s = s[1:-1]
    if not s.strip():
        return empty_waypoints()
    pairs, pos = [], 0
    for m in _FLOAT_PAIR_RE.finditer(s):
        sep = s[pos : m.start()]
        if (sep.strip() != "") if not pairs else (_LIST_SEP_RE.fullmatch(sep) is None):
            return None
        pairs.append((float(m.group(1)), float(m.group(2))))
        pos = m.end()
    if not pairs or s[pos:].strip():
        return None
    return torch.tensor(pairs, dtype=torch.float32).clamp(0.0, 1.0)  # PEEK clips to [0, 1]


def parse_peek(text: Any, max_points: int = 64) -> tuple[PeekPrompt, str | None]:
    """Parse PEEK-format output. Never raises; on any malformation returns an empty prompt and a reason."""
    empty = PeekPrompt(paths=(), mask_points=empty_waypoints())
    try:
        if isinstance(text, (bytes, bytearray, memoryview)):
            text = bytes(text).decode("utf-8", errors="replace")
        if not isinstance(text, str):
            return empty, f"expected text, got {type(text).__name__}"
        if len(text) > MAX_TEXT_CHARS:
            return empty, f"output too long ({len(text)} > {MAX_TEXT_CHARS} chars)"
        mpos = text.rfind("MASK:")
        if mpos < 0:
            return empty, "no MASK: block"
        traj_part, mask_part = text[:mpos], text[mpos + len("MASK:") :]
        if "TRAJECTORY:" not in traj_part:
            return empty, "no TRAJECTORY: block"
        mask_body = _ans_body(mask_part)
        if mask_body is None:
            return empty, "MASK: has no <ans>...</ans>"
        mask = _parse_point_list(mask_body)
        if mask is None:
            return empty, "malformed MASK point list"
        paths = []
        for chunk in traj_part.split("TRAJECTORY:")[1:]:
            body = _ans_body(chunk)
            if body is None:
                return empty, "TRAJECTORY: has no <ans>...</ans>"
            p = _parse_point_list(body)
            if p is None:
                return empty, "malformed TRAJECTORY point list"
            if p.shape[0]:
                paths.append(p)
        if mask.shape[0] > max_points or any(p.shape[0] > max_points for p in paths):
            return empty, f"more than {max_points} points"
        return PeekPrompt(paths=tuple(paths), mask_points=mask), None
    except Exception as e:
        return empty, f"parser error: {type(e).__name__}"


def peek_question(instruction: str) -> str:
    """User text of PEEK's VLM query (after PEEK's released VQA data), answered by :func:`format_peek`'s text."""
    return (
        f"In the image, please execute the command described in '{instruction}'.\n"
        "Provide a sequence of points denoting the trajectory of a robot gripper and a set of points denoting "
        "the areas the robot must see to achieve the goal. Format your answer as "
        "TRAJECTORY: <ans>[(x1, y1), (x2, y2), ...]</ans> MASK: <ans>[(x1, y1), (x2, y2), ...]</ans>, "
        "with coordinates normalized to [0, 1] (x right, y down)."
    )
