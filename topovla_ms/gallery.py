"""`topovla gallery`: example prompted observations for every task, so a reader sees the conventions.

For each task it writes ``{task}_correction.png`` (cyan h^v-correction path), ``{task}_continuation.png``
(green arrow to the next subgoal) and ``{task}_peek.png`` (PEEK's masked image + gradient path), each a
panel *observation | prompted observation*, plus ``index.md`` with the VLM text target of every panel.

Simulator scenes (``--source sim``) use the real initial observation, the real scene camera and real TCP
and object positions; Cable Threading and Rope Pulling also run their scripted oracle, so the correction
path (the oracle's align + thread), the continuation arrow (the oracle's next subgoal) and PEEK's
trajectory are what the expert really does. A small painter's-algorithm renderer over the same camera and
layout (``--source synthetic``) needs no SAPIEN; ``--source auto`` uses the simulator and falls back to
it (saying why) when the simulator scenario fails.

``--data DIR ...`` takes the panels from recorded datasets instead: the correction and continuation panels
are frames of Algorithm 1's own D_corr / D_cont episodes (``topovla augment``), with their stored waypoints
drawn by the function the training loader and the evaluator use, and the PEEK panel is a D_nominal frame
with the labels PEEK's VLA is trained on. Those are the pictures the policies really learn from; tasks the
data does not hold fall back to ``--source``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from topovla_ms.config import add_set_argument
from topovla_ms.peek import PeekLabelConfig, draw_peek, format_peek, peek_labels
from topovla_ms.prompts import (
    Camera,
    PromptKind,
    continuation_waypoints,
    correction_waypoints,
    draw_prompt,
    format_waypoints,
    resample_polyline,
)

# The scene camera of topovla_ms.tasks.scene.TopoBimanualEnv (kept here so synthetic mode needs no SAPIEN).
SCENE_EYE, SCENE_TARGET, SCENE_FOV, SCENE_SIZE = (1.05, -0.55, 0.85), (0.35, 0.0, 0.1), 0.95, (224, 224)


@dataclass
class Scenario:
    """Everything one task's gallery panels need, in world coordinates."""

    task: str
    source: str  # "sim" or "synthetic"
    camera: Camera
    image: np.ndarray  # uint8 [H, W, 3]: the scene with h^v != h* (correction and PEEK panels)
    correction_path: torch.Tensor | None  # [T, 3] EE path of the correcting arm; None: the task has none
    correction_note: str
    continuation_image: np.ndarray  # the scene with h^v == h*
    continuation: tuple[torch.Tensor, torch.Tensor]  # (current EE [3], next subgoal [3])
    continuation_note: str
    peek_ee: torch.Tensor  # [T, 2, 3] scripted EE trajectory of both arms
    peek_objects: torch.Tensor  # [T, N, 3] points on objects and static structure
    peek_gripper: torch.Tensor  # [T, 2] bool
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Path helpers (shared by the sim and synthetic scenarios)
# --------------------------------------------------------------------------------------------------


def smooth_path(corners, n: int = 60, iterations: int = 3) -> torch.Tensor:
    """Chaikin corner cutting through ``[K, 3]`` corner points (ends kept), resampled to ``n`` points."""
    p = torch.as_tensor(np.asarray(corners, dtype=np.float64))
    for _ in range(iterations):
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        mid = torch.stack([q, r], dim=1).reshape(-1, 3)
        p = torch.cat([p[:1], mid, p[-1:]], dim=0)
    return resample_polyline(p, n)


def _segment(a, b, n: int) -> torch.Tensor:
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    s = torch.linspace(0, 1, n, dtype=torch.float64).unsqueeze(-1)
    return a + s * (b - a)


def _hold(p, n: int) -> torch.Tensor:
    return torch.as_tensor(p, dtype=torch.float64).reshape(1, 3).expand(n, 3).clone()


def _box_corners(center, half) -> torch.Tensor:
    c, h = np.asarray(center, dtype=np.float64), np.asarray(half, dtype=np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return torch.as_tensor(c + signs * h)


# --------------------------------------------------------------------------------------------------
# Box Pickup: geometry -> scripted trajectories (sim or synthetic geometry)
# --------------------------------------------------------------------------------------------------


@dataclass
class BoxGeometry:
    gate_x: float
    half_width: float  # post |y|
    rack_height: float
    box_center: tuple[float, float, float]
    box_half: tuple[float, float, float]
    handles: tuple[tuple[float, float, float], tuple[float, float, float]]  # (left, right) opening centres
    ee_mismatched: tuple[tuple[float, float, float], tuple[float, float, float]]  # right TCP through the gate
    ee_matched: tuple[tuple[float, float, float], tuple[float, float, float]]


def _box_plans(g: BoxGeometry):
    """Correction path (right arm back out of the gate and around its post), continuation, PEEK trajectory."""
    left0, right0 = (np.asarray(p, dtype=np.float64) for p in g.ee_mismatched)
    lh, rh = (np.asarray(p, dtype=np.float64) for p in g.handles)
    back_x = g.gate_x - 0.10
    out_y = -(g.half_width + 0.08)
    z = float(right0[2])
    correction = smooth_path(
        [right0, [back_x, right0[1], z], [back_x, out_y, z], [g.gate_x + 0.03, min(out_y, rh[1]), rh[2] + 0.02]], n=60
    )
    m_right = np.asarray(g.ee_matched[1], dtype=np.float64)
    continuation = (torch.as_tensor(m_right), torch.as_tensor(rh))
    # PEEK's labels need a whole episode: approach (both arms, right one around its post), grasp, lift.
    n_app, n_lift = 60, 20
    right_app = torch.cat([correction, _segment(correction[-1], rh, 20)[1:]])
    right_app = resample_polyline(right_app, n_app)
    left_app = smooth_path([left0, [g.gate_x - 0.06, lh[1] + 0.08, lh[2] + 0.04], lh], n=n_app)
    lift = torch.tensor([0.0, 0.0, 0.10], dtype=torch.float64)
    s = torch.linspace(0, 1, n_lift, dtype=torch.float64).unsqueeze(-1)
    ee = torch.cat(
        [torch.stack([left_app, right_app], 1), torch.stack([left_app[-1] + s * lift, right_app[-1] + s * lift], 1)]
    )
    T = ee.shape[0]
    box_pts = torch.cat([_box_corners(g.box_center, g.box_half), torch.as_tensor(np.stack([lh, rh]))])
    offset = torch.zeros(T, 1, 3, dtype=torch.float64)
    offset[n_app:, 0] = s * lift
    moving = box_pts.unsqueeze(0) + offset
    posts = torch.tensor(
        [[g.gate_x, sgn * g.half_width, zz] for sgn in (-1, 1) for zz in np.linspace(0, g.rack_height, 5)]
        + [[g.gate_x, yy, g.rack_height] for yy in np.linspace(-g.half_width, g.half_width, 5)],
        dtype=torch.float64,
    )
    objects = torch.cat([moving, posts.unsqueeze(0).expand(T, -1, -1)], dim=1)
    gripper = torch.zeros(T, 2, dtype=torch.bool)
    gripper[n_app:] = True
    return correction, continuation, ee, objects, gripper


# --------------------------------------------------------------------------------------------------
# Synthetic renderer: a painter's algorithm over projected primitives (no SAPIEN)
# --------------------------------------------------------------------------------------------------


class Painter:
    """Draws world-space quads, cuboids and tubes into an image through a :class:`Camera`, far to near."""

    def __init__(self, camera: Camera, background=(72, 76, 86)):
        self.camera = camera
        self.items: list[tuple[float, Callable[[np.ndarray], None]]] = []
        self.background = background

    def _px(self, pts) -> tuple[np.ndarray, np.ndarray, bool]:
        proj = self.camera.project(torch.as_tensor(np.asarray(pts, dtype=np.float64)))
        ok = bool(proj.in_front.all())
        return proj.pixels.numpy(), proj.depth.numpy(), ok

    def quad(self, pts, color, depth_bias: float = 0.0) -> None:
        px, d, ok = self._px(pts)
        if ok:
            poly = np.round(px * 16).astype(np.int32)
            self.items.append(
                (float(d.mean()) + depth_bias, lambda im: cv2.fillPoly(im, [poly], color, cv2.LINE_AA, 4))
            )

    def cuboid(self, center, half, color, light=(0.3, -0.5, 0.8)) -> None:
        c, h = np.asarray(center, dtype=np.float64), np.asarray(half, dtype=np.float64)
        eye = -self.camera.extrinsic_cv[:, :3].numpy().T @ self.camera.extrinsic_cv[:, 3].numpy()
        light = np.asarray(light) / np.linalg.norm(light)
        for axis in range(3):
            for sgn in (-1.0, 1.0):
                n = np.zeros(3)
                n[axis] = sgn
                fc = c + n * h
                if np.dot(eye - fc, n) <= 0:  # back face
                    continue
                u, v = [i for i in range(3) if i != axis]
                corners = []
                for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    p = fc.copy()
                    p[u] += su * h[u]
                    p[v] += sv * h[v]
                    corners.append(p)
                shade = 0.55 + 0.45 * max(0.0, float(np.dot(n, light)))
                self.quad(corners, tuple(int(min(255, ch * shade)) for ch in color))

    def tube(self, pts, radius: float, color, segments: bool = True) -> None:
        px, d, ok = self._px(pts)
        if not ok:
            return
        f = float(self.camera.intrinsic_cv[0, 0])
        for i in range(len(px) - 1):
            a, b = px[i], px[i + 1]
            w = max(1, int(round(2 * radius * f / float((d[i] + d[i + 1]) / 2))))
            pa, pb = tuple(np.round(a * 16).astype(int)), tuple(np.round(b * 16).astype(int))
            self.items.append(
                (
                    float((d[i] + d[i + 1]) / 2),
                    lambda im, pa=pa, pb=pb, w=w: cv2.line(im, pa, pb, color, w, cv2.LINE_AA, 4),
                )
            )

    def gripper(self, tcp, color=(235, 235, 235)) -> None:
        """A schematic Panda hand pointing +x at a TCP: palm block and two fingers."""
        t = np.asarray(tcp, dtype=np.float64)
        self.cuboid(t + [-0.07, 0, 0.0], [0.02, 0.05, 0.015], color)
        for sgn in (-1, 1):
            self.tube([t + [-0.05, sgn * 0.03, 0], t + [0.01, sgn * 0.015, 0]], 0.008, color)
        self.tube([t + [-0.09, 0, 0.0], t + [-0.25, 0, 0.12]], 0.03, (210, 210, 210))  # forearm stub

    def render(self) -> np.ndarray:
        h, w = self.camera.image_size
        img = np.empty((h, w, 3), np.uint8)
        img[:] = self.background
        for _, draw in sorted(self.items, key=lambda it: -it[0]):
            draw(img)
        return img


def _table(p: Painter) -> None:
    p.quad([[-0.35, -0.8, 0], [0.95, -0.8, 0], [0.95, 0.8, 0], [-0.35, 0.8, 0]], (209, 189, 158), depth_bias=10.0)


def _synthetic_box() -> Scenario:
    cam = Camera.look_at(SCENE_EYE, SCENE_TARGET, SCENE_FOV, SCENE_SIZE)
    g = BoxGeometry(
        gate_x=0.40,
        half_width=0.15,
        rack_height=0.32,
        box_center=(0.60, 0.0, 0.10),
        box_half=(0.06, 0.11, 0.10),
        handles=((0.60, 0.215, 0.14), (0.60, -0.215, 0.14)),
        ee_mismatched=((0.22, 0.40, 0.21), (0.46, -0.05, 0.17)),
        ee_matched=((0.22, 0.40, 0.21), (0.25, -0.38, 0.22)),
    )

    def scene(ee) -> np.ndarray:
        p = Painter(cam)
        _table(p)
        for sgn in (-1, 1):
            p.tube(
                [[g.gate_x, sgn * g.half_width, 0], [g.gate_x, sgn * g.half_width, g.rack_height]], 0.01, (92, 92, 102)
            )
            hx, hy, hz = g.handles[0 if sgn > 0 else 1]
            yo = sgn * 0.32
            loop = [[hx, sgn * 0.11, hz - 0.06], [hx, yo, hz - 0.06], [hx, yo, hz + 0.04], [hx, sgn * 0.11, hz + 0.04]]
            p.tube(loop, 0.01, (38, 89, 191))
        p.tube([[g.gate_x, -g.half_width, g.rack_height], [g.gate_x, g.half_width, g.rack_height]], 0.01, (92, 92, 102))
        p.cuboid(g.box_center, g.box_half, (204, 115, 38))
        for tcp in ee:
            p.gripper(tcp)
        return p.render()

    corr, cont, ee, objs, grip = _box_plans(g)
    return Scenario(
        "box_pickup",
        "synthetic",
        cam,
        scene(g.ee_mismatched),
        corr,
        "right gripper starts through the gate (h^v = 1, h* = 0): back out and around its post",
        scene(g.ee_matched),
        cont,
        "h^v = h*: reach for the right handle",
        ee,
        objs,
        grip,
    )


def _synthetic_cable() -> Scenario:
    cam = Camera.look_at(SCENE_EYE, SCENE_TARGET, SCENE_FOV, SCENE_SIZE)
    c, r = np.array([0.45, 0.0, 0.22]), 0.09
    anchor = np.array([0.30, -0.45, 0.01])
    ring = [c + r * np.array([math.cos(a), 0.0, math.sin(a)]) for a in np.linspace(0, 2 * math.pi, 33)]

    def cable(tip, via) -> torch.Tensor:
        return smooth_path([anchor, [0.33, -0.30, 0.03], via, tip], n=30)

    def scene(ee, cable_pts) -> np.ndarray:
        p = Painter(cam)
        _table(p)
        p.tube([c + [0, 0, -r], [c[0], c[1], 0.0]], 0.012, (120, 120, 128))
        p.tube(ring, 0.008, (200, 60, 60))
        p.tube(cable_pts.numpy(), 0.007, (30, 30, 30))
        for tcp in ee:
            p.gripper(tcp)
        return p.render()

    left0 = np.array([0.22, 0.38, 0.22])
    tip_wrong = np.array([0.47, 0.16, 0.12])  # went below the ring: cable not threaded (h^v = 0, h* = 1)
    via_wrong = np.array([0.47, 0.0, 0.10])
    correction = smooth_path([tip_wrong, [0.47, -0.18, 0.12], [0.45, -0.18, 0.22], [0.45, 0.16, 0.22]], n=60)
    tip_ok = np.array([0.45, 0.16, 0.22])
    cont = (torch.as_tensor(left0), torch.as_tensor(tip_ok + [0.0, 0.04, 0.0]))
    # PEEK episode: right arm threads the tip (segment 0), left grasps it (segment 1) and pulls it through
    T0, T1 = 60, 30
    right = torch.cat([correction, _hold(correction[-1], T1)])
    left = torch.cat([_segment(left0, left0, T0), _segment(left0, tip_ok + [0, 0.04, 0.0], T1)])
    ee = torch.stack([left, right], 1)
    cab = torch.stack(
        [cable(torch.as_tensor(right[t]).numpy(), c + [0, -0.1, 0] if t >= 40 else via_wrong) for t in range(T0 + T1)]
    )
    ring_pts = torch.as_tensor(np.stack(ring[::4])).unsqueeze(0).expand(T0 + T1, -1, -1)
    objs = torch.cat([cab, ring_pts], dim=1)
    grip = torch.zeros(T0 + T1, 2, dtype=torch.bool)
    grip[:, 1] = True
    grip[T0:, 0] = True
    return Scenario(
        "cable_threading",
        "synthetic",
        cam,
        scene([left0, tip_wrong], cable(tip_wrong, via_wrong)),
        correction,
        "cable passed below the ring (h^v = 0, h* = 1): back out and thread it through the ring centre",
        scene([left0, tip_ok], cable(tip_ok, c + [0, -0.1, 0])),
        cont,
        "h^v = h*: the left arm takes the threaded tip",
        ee,
        objs,
        grip,
    )


def _synthetic_rope() -> Scenario:
    cam = Camera.look_at(SCENE_EYE, SCENE_TARGET, SCENE_FOV, SCENE_SIZE)
    rope = smooth_path([[0.62, 0.20, 0.01], [0.50, 0.05, 0.01], [0.58, -0.08, 0.01], [0.45, -0.22, 0.01]], n=30)
    left0, right0 = np.array([0.22, 0.36, 0.22]), np.array([0.22, -0.36, 0.22])

    def scene(ee, rope_pts) -> np.ndarray:
        p = Painter(cam)
        _table(p)
        p.tube(rope_pts.numpy(), 0.01, (170, 40, 150))
        for tcp in ee:
            p.gripper(tcp)
        return p.render()

    grasp = rope[-1].numpy() + [0.0, 0.0, 0.03]
    cont = (torch.as_tensor(right0), torch.as_tensor(grasp))
    # PEEK episode: right arm reaches the rope end (seg 0), grasps and pulls it toward the robot (seg 1)
    T0, T1 = 30, 30
    pull_to = np.array([0.25, -0.30, 0.10])
    right = torch.cat([_segment(right0, grasp, T0), _segment(grasp, pull_to, T1)])
    left = _hold(left0, T0 + T1)
    ee = torch.stack([left, right], 1)
    ropes = [rope] * T0 + [
        rope + (right[T0 + i] - right[T0]).unsqueeze(0) * torch.linspace(0, 1, 30, dtype=torch.float64).unsqueeze(-1)
        for i in range(T1)
    ]
    objs = torch.stack(ropes)
    grip = torch.zeros(T0 + T1, 2, dtype=torch.bool)
    grip[T0:, 1] = True
    img = scene([left0, right0], rope)
    return Scenario(
        "rope_pulling",
        "synthetic",
        cam,
        img,
        None,
        "Rope Pulling has no obstacle loop: h^v never needs correcting, so it has no correction prompts",
        img,
        cont,
        "reach for the rope end",
        ee,
        objs,
        grip,
    )


SYNTHETIC: dict[str, Callable[[], Scenario]] = {
    "box_pickup": _synthetic_box,
    "cable_threading": _synthetic_cable,
    "rope_pulling": _synthetic_rope,
}


# --------------------------------------------------------------------------------------------------
# Simulator scenarios (real observations)
# --------------------------------------------------------------------------------------------------


@contextmanager
def _sim_env(task: str):
    """One single-env instance of a registered task (state obs: the gallery renders the scene camera itself)."""
    from topovla_ms.tasks import make_env

    env = make_env(task, obs_mode="state", num_envs=1, flatten=False)
    try:
        yield env
    finally:
        env.close()


def _observe(u) -> tuple[np.ndarray, Camera]:
    """The scene camera's current image and its real intrinsics / extrinsics."""
    img = u.render_scene_rgb()[0].cpu().numpy()
    cam = Camera.from_params({k: v[0] for k, v in u.scene_camera_params().items()}, img.shape[:2])
    return img, cam


def _hv(u) -> int | None:
    info = u.evaluate()
    return int(info["hv"][0]) if "hv" in info else None


@dataclass
class Rollout:
    """An oracle-driven episode of env 0: per frame the state *before* the step and the subgoal its action pursued."""

    ee: torch.Tensor  # [T, 2, 3] TCP positions (left, right)
    objects: torch.Tensor  # [T, K, 3] env.peek_object_points()
    gripper: torch.Tensor  # [T, 2] bool: the commanded gripper is closed
    subgoal: torch.Tensor  # [T] long: index into the oracle's subgoal_names

    def __add__(self, other: Rollout) -> Rollout:
        return Rollout(
            *(
                torch.cat([a, b])
                for a, b in zip(
                    (self.ee, self.objects, self.gripper, self.subgoal),
                    (other.ee, other.objects, other.gripper, other.subgoal),
                )
            )
        )

    def first(self, name: str, names: list[str]) -> int:
        hit = (self.subgoal == names.index(name)).nonzero()
        if hit.numel() == 0:
            raise RuntimeError(f"the oracle never reached subgoal {name!r}")
        return int(hit[0, 0])


def _roll_out(env, oracle, until: str | None, max_steps: int) -> Rollout:
    """Step the oracle until its action first pursues subgoal ``until`` (that step is taken), or until it is done."""
    u = env.unwrapped
    stop = None if until is None else oracle.subgoal_names.index(until)
    ee, objs, grip, sub = [], [], [], []
    for _ in range(max_steps):
        if bool(oracle.done[0]):
            break
        ee.append(u.ee_poses()[0, :, :3].double().cpu())
        objs.append(u.peek_object_points()[0].double().cpu())
        action = oracle.act(env)
        grip.append((action[0, [6, 13]] < 0).cpu())  # flat action: [left(7), right(7)], gripper last
        sub.append(int(oracle.subgoal_index[0]))
        env.step(action)
        if stop is not None and sub[-1] >= stop:
            break
    else:
        if stop is not None:
            raise RuntimeError(f"the oracle did not reach {until!r} in {max_steps} steps")
    if not ee:
        raise RuntimeError("the oracle was done before its first step")
    return Rollout(torch.stack(ee), torch.stack(objs), torch.stack(grip), torch.tensor(sub, dtype=torch.long))


def _next_subgoal_arrow(env, oracle) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(TCP, target, arm) of the arm with the farther way to go to the oracle's current subgoal."""
    ee = env.unwrapped.ee_poses()[0, :, :3].double().cpu()
    target = oracle.next_subgoal_targets(env)[0, :, :3].double().cpu()
    arm = int(torch.linalg.norm(target - ee, dim=-1).argmax())
    return ee[arm], target[arm], arm


def _sim_box(seed: int) -> Scenario:
    with _sim_env("box_pickup") as env:
        u = env.unwrapped

        def snapshot(mismatch: bool, s: int):
            env.reset(seed=s, options=dict(mismatch=mismatch))
            img, cam = _observe(u)
            return img, cam, u.ee_poses()[0, :, :3].double()

        # the right TCP must really start through the gate; try a few seeds if IK placed it elsewhere
        for s in range(seed, seed + 8):
            img_m, cam, ee_m = snapshot(True, s)
            gx, p = float(u.gate_x[0]), float(u.rack_half_width[0])
            if bool(u.mismatched[0]) and ee_m[1, 0] > gx and abs(float(ee_m[1, 1])) < p:
                break
        else:
            raise RuntimeError("no seed put the right TCP through the gate")
        centres, _ = u.handle_frames()
        box_p = u.box.pose.p[0].double().tolist()
        geom = BoxGeometry(
            gate_x=gx,
            half_width=p,
            rack_height=float(u.rack_height[0]),
            box_center=tuple(box_p),
            box_half=tuple(u.box_half_size),
            handles=tuple(tuple(c) for c in centres[0].double().tolist()),
            ee_mismatched=tuple(tuple(e) for e in ee_m.tolist()),
            ee_matched=((0, 0, 0), (0, 0, 0)),
        )
        # the continuation panel: same rack/box seed, no mismatch
        img_c, cam_c, ee_c = snapshot(False, s)
        geom.ee_matched = tuple(tuple(e) for e in ee_c.tolist())
        centres_c, _ = u.handle_frames()
        corr, _, ee, objs, grip = _box_plans(geom)
        cont = (ee_c[1], centres_c[0, 1].double())
        hv = _hv(u)
    sc = Scenario(
        "box_pickup",
        "sim",
        cam,
        img_m,
        corr,
        f"seed {s}: right gripper starts through the gate (h^v = 1, h* = 0): back out and around its post",
        img_c,
        cont,
        f"seed {s}, no mismatch (h^v = {hv}): reach for the right handle",
        ee,
        objs,
        grip,
    )
    if not torch.allclose(cam.intrinsic_cv, cam_c.intrinsic_cv):
        sc.notes.append("camera changed between resets")
    return sc


def _sim_cable(seed: int) -> Scenario:
    """The real start (tip before the ring: h^v = 0, h* = 1) and the oracle's own threading and hand-over."""
    from topovla_ms.planning.oracle import make_oracle

    with _sim_env("cable_threading") as env:
        u = env.unwrapped
        oracle = make_oracle(env)
        names = oracle.subgoal_names
        for s in range(seed, seed + 4):  # the scripted threading may miss the ring on a rare seed
            env.reset(seed=s)
            img0, cam = _observe(u)
            hv0 = _hv(u)
            oracle.reset(env)
            head = _roll_out(env, oracle, until="left_descend", max_steps=200)
            if hv0 == 0 and _hv(u) == 1:
                break
        else:
            raise RuntimeError(f"the oracle threaded the cable on none of seeds {seed}..{seed + 3}")
        # h^v = h* now and the left TCP hovers over the protruding tip: its next subgoal is the tip link itself
        img_c, _ = _observe(u)
        cont_ee, cont_goal, arm = _next_subgoal_arrow(env, oracle)
        nxt = names[int(oracle.subgoal_index[0])]
        tail = _roll_out(env, oracle, until=None, max_steps=200)
    ep = head + tail
    # the correcting motion is the right arm's align + thread: the held tip goes through the ring
    corr = ep.ee[: ep.first("left_pre", names) + 1, 1]
    return Scenario(
        "cable_threading",
        "sim",
        cam,
        img0,
        corr,
        f"seed {s}: the held tip starts before the ring (h^v = 0, h* = 1): the oracle's align + thread carries "
        "it through the ring (right TCP path)",
        img_c,
        (cont_ee, cont_goal),
        f"seed {s}, threaded (h^v = 1 = h*): the {('left', 'right')[arm]} arm's next subgoal `{nxt}`",
        ep.ee,
        ep.objects,
        ep.gripper,
    )


def _sim_rope(seed: int) -> Scenario:
    """The real start (h^v = h* = 0) and the oracle's first pull cycle."""
    from topovla_ms.planning.oracle import make_oracle

    with _sim_env("rope_pulling") as env:
        u = env.unwrapped
        env.reset(seed=seed)
        img, cam = _observe(u)
        hv = _hv(u)
        oracle = make_oracle(env)
        oracle.reset(env)
        cont_ee, cont_goal, arm = _next_subgoal_arrow(env, oracle)
        nxt = oracle.subgoal_names[int(oracle.subgoal_index[0])]
        ep = _roll_out(env, oracle, until="pre_grasp_2", max_steps=300)
    return Scenario(
        "rope_pulling",
        "sim",
        cam,
        img,
        None,
        "Rope Pulling's obstacle loop lies far below the floor, so h^v = h* = 0 always: it has no correction prompts",
        img,
        (cont_ee, cont_goal),
        f"seed {seed} (h^v = {hv} = h*): the {('left', 'right')[arm]} arm's next subgoal `{nxt}`, above the grasp link",
        ep.ee,
        ep.objects,
        ep.gripper,
    )


SIM: dict[str, Callable[[int], Scenario]] = {
    "box_pickup": _sim_box,
    "cable_threading": _sim_cable,
    "rope_pulling": _sim_rope,
}


def build_scenario(task: str, source: str = "auto", seed: int = 0) -> Scenario:
    """A task's gallery scenario from the simulator (``sim``), the synthetic renderer, or the first that
    works (``auto``)."""
    if task not in SYNTHETIC:
        raise ValueError(f"unknown task {task!r}; known: {list(SYNTHETIC)}")
    if source not in ("auto", "sim", "synthetic"):
        raise ValueError(f"source must be auto, sim or synthetic, got {source!r}")
    if source == "synthetic":
        return SYNTHETIC[task]()
    try:
        return SIM[task](seed)
    except Exception as e:
        if source == "sim":
            raise
        sc = SYNTHETIC[task]()
        sc.notes.append(f"simulator scenario failed ({type(e).__name__}: {e}): synthetic scene")
        return sc


# --------------------------------------------------------------------------------------------------
# Panels
# --------------------------------------------------------------------------------------------------


def panel(before: np.ndarray, after: np.ndarray, caption: str, scale: int = 2) -> np.ndarray:
    """``before | after`` side by side, enlarged (nearest neighbour, so the pixels the policy sees stay
    visible), captioned."""
    row = np.concatenate([before, np.full((before.shape[0], 4, 3), 255, np.uint8), after], axis=1)
    row = cv2.resize(row, (row.shape[1] * scale, row.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    bar = np.full((28, row.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, caption, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([bar, row], axis=0)


def render_scenario(sc: Scenario, peek_t: int = 0) -> list[dict]:
    """Prompted panels of one scenario: dicts with name, image (RGB), caption, target text, note."""
    out = []
    if sc.correction_path is not None:
        wp = correction_waypoints(sc.correction_path, sc.camera)
        img = draw_prompt(sc.image, wp, PromptKind.CORRECTION)
        out.append(
            dict(
                name=f"{sc.task}_correction",
                image=panel(sc.image, img, f"{sc.task}: h^v correction (cyan)"),
                target=format_waypoints(wp),
                note=sc.correction_note,
            )
        )
    ee, goal = sc.continuation
    wp = continuation_waypoints(ee, goal, sc.camera)
    img = draw_prompt(sc.continuation_image, wp, PromptKind.CONTINUATION)
    out.append(
        dict(
            name=f"{sc.task}_continuation",
            image=panel(sc.continuation_image, img, f"{sc.task}: task continuation (green)"),
            target=format_waypoints(wp),
            note=sc.continuation_note,
        )
    )
    label = peek_labels(
        sc.peek_ee, sc.peek_objects, sc.camera, t=peek_t, gripper_closed=sc.peek_gripper, cfg=PeekLabelConfig()
    )
    img = draw_peek(sc.image, label, None)
    out.append(
        dict(
            name=f"{sc.task}_peek",
            image=panel(sc.image, img, f"{sc.task}: PEEK (mask + red gradient path)"),
            target=format_peek(label),
            note="PEEK labels: paths of the arms moving in the current sub-trajectory, "
            "mask points on moved objects and grippers",
        )
    )
    return out


def _short(path: Path) -> str:
    """An episode file named by its last three path parts (run / dataset / file), not a machine's paths."""
    return "/".join(path.parts[-3:])


def _first_episode(datasets: list, source: str, task: str, prompted: bool = False):
    """The first stored successful ``source`` episode of ``task`` (with a prompt on frame 0 if ``prompted``),
    in the order of the folders and their manifests: the same panel for the same data on every run."""
    for ds in datasets:
        for rec in ds.stored(success_only=True, sources=(source,)):
            if rec.task != task:
                continue
            ep = ds.read(rec, load_env_states=False)
            if not prompted or int(ep.waypoints_len[0]) > 0:
                return ep, ds.path(rec)
    return None, None


def data_panels(dirs: list[Path], scale: int = 2) -> dict[str, list[dict]]:
    """Per task that has Algorithm 1 episodes in the datasets: its correction and continuation panels (the
    first prompted frame of each kind) and the PEEK panel of its first nominal episode."""
    from topovla_ms.data.format import Dataset
    from topovla_ms.data.loader import peek_gripper_closed

    datasets = [Dataset(d) for d in dirs]  # a folder without a manifest: FileNotFoundError naming it
    tasks = sorted({r.task for ds in datasets for r in ds.stored(sources=("correction", "continuation"))})
    out: dict[str, list[dict]] = {}
    labels = {"correction": "h^v correction (cyan)", "continuation": "task continuation (green)"}
    for task in tasks:
        items = out.setdefault(task, [])
        for source, what in labels.items():
            ep, path = _first_episode(datasets, source, task, prompted=True)
            if ep is None:
                continue
            L = int(ep.waypoints_len[0])
            wp = torch.from_numpy(ep.waypoints[0, :L].copy())
            img = draw_prompt(ep.rgb[0], wp, int(ep.prompt_kind[0]))
            items.append(
                dict(
                    name=f"{task}_{source}",
                    image=panel(ep.rgb[0], img, f"{task}: {what}", scale),
                    target=format_waypoints(wp),
                    note=f"Algorithm 1's {source} episode `{_short(path)}`, frame 0 "
                    f"(h^v = {int(ep.hv[0])}, h* = {ep.h_star}, {ep.length} steps)",
                )
            )
        ep, path = _first_episode(datasets, "nominal", task)
        if ep is None or ep.object_points is None:
            continue
        cam = Camera(ep.camera_intrinsic, ep.camera_extrinsic, *ep.rgb.shape[1:3])
        label = peek_labels(
            torch.from_numpy(ep.ee_pose[..., :3].copy()),
            torch.from_numpy(ep.object_points.copy()),
            cam,
            t=0,
            gripper_closed=torch.from_numpy(peek_gripper_closed(ep.actions)),
            cfg=PeekLabelConfig(),
        )
        peek_img = draw_peek(ep.rgb[0], label, None)
        items.append(
            dict(
                name=f"{task}_peek",
                image=panel(ep.rgb[0], peek_img, f"{task}: PEEK (mask + red gradient path)", scale),
                target=format_peek(label),
                note=f"PEEK's training label of the nominal episode `{_short(path)}`, frame 0",
            )
        )
    return out


@dataclass
class GalleryConfig:
    """`topovla gallery`'s settings (`--config` / `--set`; the flags are shorthands on top)."""

    out: Path = Path("docs/prompts")  # output folder
    tasks: list[str] = field(default_factory=lambda: list(SYNTHETIC))  # keys of SYNTHETIC
    source: Literal["auto", "sim", "synthetic"] = "auto"  # auto: the simulator where available
    seed: int = 0  # first env seed tried for simulator scenes
    scale: int = 2  # panel enlargement factor (nearest neighbour)
    data: list[Path] | None = None  # dataset folders (collect + augment outputs): Algorithm 1's recorded frames

    def __post_init__(self) -> None:
        from topovla_ms.config import check_exists

        unknown = [t for t in self.tasks if t not in SYNTHETIC]
        if unknown:
            raise ValueError(f"tasks: unknown task(s) {unknown}; known: {list(SYNTHETIC)}")
        if self.scale < 1:
            raise ValueError(f"scale must be >= 1, got {self.scale}")
        check_exists(self.data, "data", kind="dataset folder")  # at load, before anything is drawn


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="YAML with GalleryConfig fields; flags override it")
    add_set_argument(parser, "scale=3", what="GalleryConfig field")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default docs/prompts)")
    parser.add_argument("--tasks", nargs="+", default=None, choices=list(SYNTHETIC), help="default: all")
    parser.add_argument(
        "--source",
        choices=("auto", "sim", "synthetic"),
        default=None,
        help="scenes from the simulator, the synthetic renderer, or sim where available (default)",
    )
    parser.add_argument("--seed", type=int, default=None, help="first env seed tried for simulator scenes (default: 0)")
    parser.add_argument(
        "--scale", type=int, default=None, help="panel enlargement factor, nearest neighbour (default: 2)"
    )
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        default=None,
        help="dataset folders (collect + augment outputs): panels from Algorithm 1's recorded frames",
    )


def config_from_args(args: argparse.Namespace) -> GalleryConfig:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given (`config.load_config`)."""
    from topovla_ms.config import load_config, to_dict

    flags = {
        "out": args.out,
        "tasks": args.tasks,
        "source": args.source,
        "seed": args.seed,
        "scale": args.scale,
        "data": args.data,
    }
    cfg = load_config(GalleryConfig, getattr(args, "config", None), list(getattr(args, "overrides", [])))
    given = {k: v for k, v in flags.items() if v is not None}
    return load_config(GalleryConfig, {**to_dict(cfg), **given}) if given else cfg


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    cfg.out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Prompt gallery",
        "",
        "Written by `topovla gallery` (`topovla_ms/gallery.py`); each panel is *observation | prompted observation*",
        "at the policy's resolution, enlarged without smoothing. Conventions: `topovla_ms/prompts.py` (ours: cyan",
        "h^v correction path, green continuation arrow, alpha-blended) and `topovla_ms/peek.py` (PEEK: pixels",
        "outside squares around the masking points blacked out, path drawn opaque with a dark-to-bright red",
        "time gradient). The *target* is the VLM's text target for the panel.",
        "",
    ]
    recorded = data_panels(cfg.data, cfg.scale) if cfg.data else {}
    for task in cfg.tasks:
        if task in recorded:
            items, sc = list(recorded[task]), None
            lines += [f"## {task} (recorded data)", ""]
            have = {item["name"] for item in items}
            missing = [k for k in ("correction", "continuation", "peek") if f"{task}_{k}" not in have]
            if missing:  # e.g. no continuation episode in the data: that panel from the --source scene
                sc = build_scenario(task, cfg.source, cfg.seed)
                extra = [item for item in render_scenario(sc) if item["name"] in {f"{task}_{k}" for k in missing}]
                for item in extra:
                    item["note"] += f" ({sc.source} scene: the data holds no such episode)"
                items += extra
        else:
            sc = build_scenario(task, cfg.source, cfg.seed)
            items = render_scenario(sc)
            lines += [f"## {task} ({sc.source} scene)", ""]
            lines += [f"- note: {n}" for n in sc.notes]
        for item in items:
            path = cfg.out / f"{item['name']}.png"
            if not cv2.imwrite(str(path), np.ascontiguousarray(item["image"][..., ::-1])):
                raise OSError(f"could not write {path}")
            print(f"wrote {path}")
            lines += [f"![{item['name']}]({item['name']}.png)", "", f"{item['note']}. Target: `{item['target']}`", ""]
        if sc is not None and sc.correction_path is None:
            lines += [f"No correction panel: {sc.correction_note}.", ""]
    (cfg.out / "index.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {cfg.out / 'index.md'}")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    sys.exit(run(p.parse_args()))
