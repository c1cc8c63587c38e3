"""Collision worlds (primitives) of the task scenes, for the sphere collision model and the JT-RRT.

Two ways in: parametric builders (`box_pickup_primitives`, `ring_primitives`) that need no simulator --
tests and benchmarks use them -- and `box_pickup_world_from_env` / `scene_world_from_env`, which read the
drawn geometry of one env of a live task and the current pose of the other arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .collision import Box, Capsule, CollisionWorld, Primitive, RobotSpheres
from .kinematics import PandaKinematics


@dataclass
class BimanualLayout:
    """Where the scene base class puts the table, robots and pedestals (`tasks/scene.py`)."""

    robot_base_x: float = -0.18
    robot_base_y: float = 0.35
    robot_base_z: float = -0.5
    table_center_x: float = 0.5
    table_half_size: tuple[float, float, float] = (0.55, 0.8, 0.025)
    table_height: float = 0.76

    @classmethod
    def from_env_class(cls, env_cls) -> BimanualLayout:
        return cls(
            robot_base_x=float(env_cls.robot_base_x),
            robot_base_y=float(env_cls.robot_base_y),
            robot_base_z=float(env_cls.robot_base_z),
            table_center_x=float(env_cls.table_center_x),
            table_half_size=tuple(float(v) for v in env_cls.table_half_size),
            table_height=float(env_cls.table_height),
        )

    def base_pose(self, agent_index: int) -> torch.Tensor:
        """`[7]` root pose of agent 0 (left, +y) or 1 (right, -y); robots face +x, unrotated."""
        if agent_index not in (0, 1):
            raise ValueError(f"agent_index must be 0 (left) or 1 (right), got {agent_index}")
        y = self.robot_base_y if agent_index == 0 else -self.robot_base_y
        return torch.tensor([self.robot_base_x, y, self.robot_base_z, 1.0, 0.0, 0.0, 0.0])

    def primitives(self) -> list[Primitive]:
        hx, hy, hz = self.table_half_size
        prims: list[Primitive] = [Box((self.table_center_x, 0.0, -hz), (hx, hy, hz), name="table")]
        if self.robot_base_z < -0.05:
            h = (self.robot_base_z + self.table_height) / 2
            for i, y in enumerate((self.robot_base_y, -self.robot_base_y)):
                prims.append(Box((self.robot_base_x, y, self.robot_base_z - h), (0.1, 0.1, h), name=f"pedestal{i}"))
        return prims


def box_pickup_primitives(
    gate_x: float,
    rack_half_width: float,
    rack_height: float,
    box_xy_yaw: tuple[float, float, float] | None = None,
    post_half: float = 0.01,
    box_half_size: tuple[float, float, float] = (0.06, 0.11, 0.10),
    handle_outer_y: float = 0.32,
    handle_bottom_z: float = -0.01,
    handle_top_z: float = 0.09,
    bar_half: float = 0.01,
    bar_half_depth: float = 0.015,
) -> list[Primitive]:
    """Rack (two posts + crossbar at x = `gate_x`) and, if given, the box with its two handles.
    Defaults mirror `TopoBoxPickupEnv`'s class attributes; `box_pickup_world_from_env` reads them."""
    h, p, zc = post_half, rack_half_width, rack_height
    prims: list[Primitive] = [
        Box((gate_x, p, zc / 2), (h, h, zc / 2), name="rack_post_left"),
        Box((gate_x, -p, zc / 2), (h, h, zc / 2), name="rack_post_right"),
        Box((gate_x, 0.0, zc), (h, p + h, h), name="rack_crossbar"),
    ]
    if box_xy_yaw is not None:
        bx, by, yaw = box_xy_yaw
        hx, hy, hz = box_half_size
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        c, s = math.cos(yaw), math.sin(yaw)
        to_world = lambda x, y, z: (bx + c * x - s * y, by + s * x + c * y, hz + z)
        prims.append(Box((bx, by, hz), (hx, hy, hz), q, name="box"))
        d, t = bar_half_depth, bar_half
        for sign, side in ((1.0, "left"), (-1.0, "right")):
            y_in, y_out = hy, handle_outer_y + t
            yc, ylen = sign * (y_in + y_out) / 2, (y_out - y_in) / 2
            prims += [
                Box(to_world(0, yc, handle_top_z), (d, ylen, t), q, name=f"handle_{side}_top"),
                Box(to_world(0, yc, handle_bottom_z), (d, ylen, t), q, name=f"handle_{side}_bottom"),
                Box(
                    to_world(0, sign * handle_outer_y, (handle_top_z + handle_bottom_z) / 2),
                    (d, t, (handle_top_z - handle_bottom_z) / 2 + t),
                    q,
                    name=f"handle_{side}_outer",
                ),
            ]
    return prims


def ring_primitives(
    center, normal, radius: float, tube_radius: float, segments: int = 16, name: str = "ring"
) -> list[Capsule]:
    """A torus-like ring (as the cable-threading target loop) approximated by `segments` capsules."""
    c = torch.as_tensor(center, dtype=torch.float64).reshape(3)
    n = torch.as_tensor(normal, dtype=torch.float64).reshape(3)
    if n.norm() < 1e-9 or radius <= 0 or tube_radius < 0 or segments < 3:
        raise ValueError("ring needs a non-zero normal, radius > 0, tube_radius >= 0 and >= 3 segments")
    n = n / n.norm()
    a = (
        torch.tensor([1.0, 0, 0], dtype=torch.float64)
        if abs(float(n[0])) < 0.9
        else torch.tensor([0, 1.0, 0], dtype=torch.float64)
    )
    u = torch.linalg.cross(n, a)
    u = u / u.norm()
    v = torch.linalg.cross(n, u)
    ang = torch.linspace(0, 2 * math.pi, segments + 1, dtype=torch.float64)
    pts = c + radius * (torch.cos(ang)[:, None] * u + torch.sin(ang)[:, None] * v)
    return [Capsule(pts[i].tolist(), pts[i + 1].tolist(), tube_radius, f"{name}{i}") for i in range(segments)]


def other_arm_obstacles(
    layout: BimanualLayout, other_index: int, q_other, spheres: RobotSpheres | None = None, coarse: bool = True
) -> list[Primitive]:
    """The non-planning arm at `q_other [7]` as static obstacles (one capsule per link when `coarse`)."""
    kin = PandaKinematics(layout.base_pose(other_index))
    return (spheres or RobotSpheres()).as_obstacles(kin, q_other, prefix=f"arm{other_index}", coarse=coarse)


# ---------------------------------------------------------------------------------------------- from a live env
def _layout_of(env) -> BimanualLayout:
    return BimanualLayout.from_env_class(type(env.unwrapped))


def box_pickup_world_from_env(
    env, env_index: int = 0, planning_agent: int = 1, include_box: bool = True
) -> tuple[CollisionWorld, PandaKinematics]:
    """World and kinematics for planning `planning_agent`'s arm in one env of `TopoBoxPickup-v1`."""
    u = env.unwrapped
    layout = _layout_of(env)
    box_xy_yaw = None
    if include_box:
        bp = u.box.pose.raw_pose[env_index].detach().cpu()
        yaw = 2 * math.atan2(float(bp[6]), float(bp[3]))
        box_xy_yaw = (float(bp[0]), float(bp[1]), yaw)
    prims = layout.primitives() + box_pickup_primitives(
        float(u.gate_x[env_index]),
        float(u.rack_half_width[env_index]),
        float(u.rack_height[env_index]),
        box_xy_yaw,
        post_half=u.post_half,
        box_half_size=tuple(u.box_half_size),
        handle_outer_y=u.handle_outer_y,
        handle_bottom_z=u.handle_bottom_z,
        handle_top_z=u.handle_top_z,
        bar_half=u.bar_half,
        bar_half_depth=u.bar_half_depth,
    )
    return _finish(u, layout, env_index, planning_agent, prims)


def scene_world_from_env(
    env, extra: list[Primitive], env_index: int = 0, planning_agent: int = 1
) -> tuple[CollisionWorld, PandaKinematics]:
    """Generic: table, pedestals, the other arm, plus task primitives `extra` the caller extracted."""
    u = env.unwrapped
    layout = _layout_of(env)
    return _finish(u, layout, env_index, planning_agent, layout.primitives() + list(extra))


def _finish(u, layout: BimanualLayout, env_index: int, planning_agent: int, prims: list[Primitive]):
    if planning_agent not in (0, 1):
        raise ValueError(f"planning_agent must be 0 or 1, got {planning_agent}")
    other = 1 - planning_agent
    q_other = u.agent.agents[other].robot.get_qpos()[env_index, :7].detach().cpu()
    prims = prims + other_arm_obstacles(layout, other, q_other)
    robot = u.agent.agents[planning_agent].robot
    base = robot.pose.raw_pose[env_index].detach().cpu()
    # model the fingers as they are now: a gripper closed on a cable is much narrower than an open one
    width = float(robot.get_qpos()[env_index, 7:9].mean().clamp(0.0, 0.04))
    return CollisionWorld(prims), PandaKinematics(base, finger_width=width)
