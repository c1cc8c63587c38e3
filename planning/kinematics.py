"""Batched forward kinematics and TCP Jacobian for the Panda, read from the URDF the simulator loads.

The chain (joint origins, axes, limits) is parsed once with pytorch-kinematics from
`mani_skill/assets/robots/panda/panda_v2.urdf` -- the file ManiSkill's `panda` agent uses -- so the planner
and the simulator cannot silently disagree. Evaluation is our own: a short loop of batched 4x4 products
that returns *every* link frame at once (the sphere collision model needs them all) and the geometric
Jacobian from the same pass, which is several times cheaper than calling pytorch-kinematics per query.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from functools import lru_cache

import torch

# Links whose frames `PandaKinematics.forward` returns, in this order. Fingers are included because the
# collision model covers them; their opening is a parameter (the planner assumes a fixed width).
LINK_NAMES: tuple[str, ...] = (
    "panda_link0",
    "panda_link1",
    "panda_link2",
    "panda_link3",
    "panda_link4",
    "panda_link5",
    "panda_link6",
    "panda_link7",
    "panda_hand",
    "panda_hand_tcp",
    "panda_leftfinger",
    "panda_rightfinger",
)
TCP_INDEX = LINK_NAMES.index("panda_hand_tcp")
HAND_INDEX = LINK_NAMES.index("panda_hand")
NUM_ARM_JOINTS = 7


def panda_rest_qpos() -> tuple[float, ...]:
    """ManiSkill's `rest` keyframe of the `panda` agent, arm joints only (read from the agent class, the
    one definition the tasks' resets use too: `topovla_ms.tasks.scene.PANDA_REST_QPOS`)."""
    from mani_skill.agents.robots.panda.panda import Panda

    return tuple(float(x) for x in Panda.keyframes["rest"].qpos[:NUM_ARM_JOINTS])


def panda_urdf_path() -> str:
    """Path of the URDF ManiSkill's `panda` agent loads (read from the agent class, not hard-coded)."""
    from mani_skill.agents.robots.panda.panda import Panda

    path = Panda.urdf_path
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Panda URDF not found at {path}; is mani-skill installed correctly?")
    return path


def _quiet_parse(fn, *args):
    """urdf_parser_py prints one warning per unknown <dynamics> attribute; keep logs readable."""
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        return fn(*args)


@lru_cache(maxsize=4)
def _parse_chain(urdf_path: str) -> dict:
    import pytorch_kinematics as pk

    with open(urdf_path, "rb") as f:
        data = f.read()
    serial = _quiet_parse(pk.build_serial_chain_from_urdf, data, "panda_hand_tcp")
    full = _quiet_parse(pk.build_chain_from_urdf, data)

    offsets, axes, kinds, names = [], [], [], []
    for frame in serial._serial_frames:
        off = frame.joint.offset
        offsets.append(torch.eye(4, dtype=torch.float64) if off is None else off.get_matrix()[0].double())
        axes.append(frame.joint.axis.double())
        kinds.append(frame.joint.joint_type)
        names.append(frame.name)
    lower, upper = serial.get_joint_limits()

    fingers = {}
    for fname in ("panda_leftfinger", "panda_rightfinger"):
        fr = full.find_frame(fname)
        fingers[fname] = (fr.joint.offset.get_matrix()[0].double(), fr.joint.axis.double())
    vel = serial.get_joint_velocity_limits()
    return dict(
        offsets=offsets,
        axes=axes,
        kinds=kinds,
        names=names,
        lower=torch.tensor(lower, dtype=torch.float64),
        upper=torch.tensor(upper, dtype=torch.float64),
        velocity=torch.tensor(vel[1] if isinstance(vel, tuple) else vel, dtype=torch.float64),
        fingers=fingers,
    )


def _axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 4, 4] about a fixed unit `axis` [3] by `angle` [...]."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y, z = (float(v) for v in axis)
    C = 1 - c
    out = torch.zeros(*angle.shape, 4, 4, dtype=angle.dtype, device=angle.device)
    out[..., 0, 0] = c + x * x * C
    out[..., 0, 1] = x * y * C - z * s
    out[..., 0, 2] = x * z * C + y * s
    out[..., 1, 0] = y * x * C + z * s
    out[..., 1, 1] = c + y * y * C
    out[..., 1, 2] = y * z * C - x * s
    out[..., 2, 0] = z * x * C - y * s
    out[..., 2, 1] = z * y * C + x * s
    out[..., 2, 2] = c + z * z * C
    out[..., 3, 3] = 1.0
    return out


def pose7_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """`[..., 7]` (xyz + wxyz quaternion, the sim's convention) -> homogeneous `[..., 4, 4]`."""
    pose = torch.as_tensor(pose)
    if pose.shape[-1] != 7:
        raise ValueError(f"pose must end in 7 (xyz + wxyz), got {tuple(pose.shape)}")
    out = torch.zeros(*pose.shape[:-1], 4, 4, dtype=pose.dtype, device=pose.device)
    out[..., :3, :3] = quat_to_matrix(pose[..., 3:])
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose7(mat: torch.Tensor) -> torch.Tensor:
    """Homogeneous `[..., 4, 4]` -> `[..., 7]` (xyz + wxyz with w >= 0)."""
    return torch.cat([mat[..., :3, 3], matrix_to_quat(mat[..., :3, :3])], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit wxyz quaternions `[..., 4]` -> rotation matrices `[..., 3, 3]` (normalizes first)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices `[..., 3, 3]` -> wxyz quaternions `[..., 4]`, w >= 0 (numerically safe branch)."""
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = torch.stack(
        [
            torch.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            torch.stack(
                [
                    m[:, 2, 1] - m[:, 1, 2],
                    1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 0, 1] + m[:, 1, 0],
                    1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                    m[:, 1, 2] + m[:, 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 1, 0] - m[:, 0, 1],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
                ],
                -1,
            ),
        ],
        dim=1,
    )  # [N, 4, 4]: row k is 4 * q * q_k for the k-th largest-component choice
    diag = torch.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    best = diag.argmax(-1)
    q = cand[torch.arange(m.shape[0]), best]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def rotation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vector `[..., 3]` (world frame) of the rotation taking `R` to `R_target`."""
    R_err = R_target @ R.transpose(-1, -2)
    q = matrix_to_quat(R_err)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    return torch.where(s > 1e-9, v / s.clamp_min(1e-12) * angle, 2 * v)


def _rotate_about_local(T: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """`T @ Rot(axis, angle)`; the Panda's joints all turn about local z, so that case mixes two columns."""
    if axis[0] == 0 and axis[1] == 0 and abs(float(axis[2])) == 1:
        c = torch.cos(angle).unsqueeze(-1)
        s = torch.sin(angle).unsqueeze(-1) * float(axis[2])
        x, y = T[..., :, 0], T[..., :, 1]
        return torch.stack([c * x + s * y, c * y - s * x, T[..., :, 2], T[..., :, 3]], dim=-1)
    return T @ _axis_angle_matrix(axis, angle)


@dataclass
class FKResult:
    """All link frames of a batch of configurations."""

    link_poses: torch.Tensor  # [..., L, 4, 4] world frames of LINK_NAMES
    joint_axes: torch.Tensor  # [..., 7, 3] world-frame rotation axes of the arm joints
    joint_origins: torch.Tensor  # [..., 7, 3] world-frame points on those axes

    @property
    def tcp(self) -> torch.Tensor:
        """`[..., 4, 4]` pose of `panda_hand_tcp`, the link ManiSkill's EE controllers drive."""
        return self.link_poses[..., TCP_INDEX, :, :]


class PandaKinematics:
    """The Panda arm of one robot, optionally mounted at a world `base_pose` (the agent's root pose).

    Shapes: `q` is `[..., 7]` (arm joints; gripper joints are not part of planning). All outputs are in
    the world frame when a base pose is set, otherwise in the robot's root frame.
    """

    def __init__(
        self,
        base_pose: torch.Tensor | None = None,
        finger_width: float = 0.04,
        dtype: torch.dtype = torch.float32,
        urdf_path: str | None = None,
    ) -> None:
        chain = _parse_chain(urdf_path or panda_urdf_path())
        self.dtype = dtype
        self.joint_names = [n for n, k in zip(chain["names"], chain["kinds"]) if k == "revolute"]
        if len(self.joint_names) != NUM_ARM_JOINTS:
            raise ValueError(f"expected 7 revolute joints in the Panda chain, found {self.joint_names}")
        self.lower = chain["lower"].to(dtype)
        self.upper = chain["upper"].to(dtype)
        self.velocity_limits = chain["velocity"].to(dtype)
        self._frames = [
            (off.to(dtype), ax.to(dtype), kind, name)
            for off, ax, kind, name in zip(chain["offsets"], chain["axes"], chain["kinds"], chain["names"])
        ]
        if not 0.0 <= finger_width <= 0.04:
            raise ValueError(f"finger_width must be in [0, 0.04] m, got {finger_width}")
        self.finger_width = finger_width
        self._finger_tf = []
        for fname in ("panda_leftfinger", "panda_rightfinger"):
            off, ax = chain["fingers"][fname]
            tf = off.clone()
            tf[:3, 3] += ax * finger_width
            self._finger_tf.append(tf.to(dtype))
        self.set_base_pose(base_pose)

    def set_base_pose(self, base_pose: torch.Tensor | None) -> None:
        """Mount the arm at `base_pose` (`[7]` xyz+wxyz or `[4, 4]`); `None` = robot root frame."""
        if base_pose is None:
            self.base = torch.eye(4, dtype=self.dtype)
            return
        base_pose = torch.as_tensor(base_pose, dtype=self.dtype)
        if base_pose.shape == (7,):
            self.base = pose7_to_matrix(base_pose)
        elif base_pose.shape == (4, 4):
            self.base = base_pose.clone()
        else:
            raise ValueError(f"base_pose must be [7] (xyz + wxyz) or [4, 4], got {tuple(base_pose.shape)}")
        if not torch.isfinite(self.base).all():
            raise ValueError("base pose contains NaN or inf")

    @property
    def rest_qpos(self) -> torch.Tensor:
        return torch.tensor(panda_rest_qpos(), dtype=self.dtype)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Project onto the URDF joint limits (the sim's PD targets are clamped the same way)."""
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    def within_limits(self, q: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
        return ((q >= self.lower - tol) & (q <= self.upper + tol)).all(-1)

    def _check_q(self, q: torch.Tensor) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=self.dtype)
        if q.shape[-1] != NUM_ARM_JOINTS:
            raise ValueError(f"q must be [..., 7] arm joint positions, got {tuple(q.shape)}")
        if not torch.isfinite(q).all():
            raise ValueError("q contains NaN or inf")
        return q

    def forward(self, q: torch.Tensor) -> FKResult:
        """Batched FK: every frame of LINK_NAMES plus the joint axes for the Jacobian."""
        q = self._check_q(q)
        batch = q.shape[:-1]
        T = self.base.expand(*batch, 4, 4)
        poses = []
        axes, origins = [], []
        j = 0
        for off, ax, kind, name in self._frames:
            T = T @ off
            if kind == "revolute":
                axes.append(T[..., :3, :3] @ ax)
                origins.append(T[..., :3, 3])
                T = _rotate_about_local(T, ax, q[..., j])
                j += 1
            if name in LINK_NAMES:
                poses.append(T)
            if name == "panda_hand":
                hand = T
        poses.extend(hand @ tf for tf in self._finger_tf)
        return FKResult(torch.stack(poses, -3), torch.stack(axes, -2), torch.stack(origins, -2))

    def tcp_pose(self, q: torch.Tensor) -> torch.Tensor:
        """`[..., 4, 4]` TCP pose."""
        return self.forward(q).tcp

    def jacobian(self, q: torch.Tensor, fk: FKResult | None = None) -> torch.Tensor:
        """Geometric TCP Jacobian `[..., 6, 7]` (rows: linear xyz, angular xyz; world frame)."""
        fk = fk if fk is not None else self.forward(q)
        p = fk.tcp[..., :3, 3].unsqueeze(-2)  # [..., 1, 3]
        lin = torch.cross(fk.joint_axes, p - fk.joint_origins, dim=-1)  # [..., 7, 3]
        return torch.cat([lin, fk.joint_axes], dim=-1).transpose(-1, -2)
