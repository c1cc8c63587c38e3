"""Shared scene for the bimanual topology tasks: two Pandas on a table, cameras, visual DR, robot helpers.

A task subclasses :class:`TopoBimanualEnv` and declares only what is specific to it:

- ``_load_task(options)``: build its actors (:meth:`register_dr_actor` / :meth:`register_dr_materials` put
  them under visual DR: colours, materials, procedural textures),
- ``_initialize_task(env_idx, options)``: randomize them (and, if it wants, the robots' joints),
- ``_hv_loops()``: the virtual loop ``L_t`` and obstacle loop ``O`` as closed polylines ``[B, N, 3]``,
- ``_evaluate_task(hv)``: the task's success terms (``success`` required),
- class attributes ``h_star`` and ``instruction``.

The base class owns the life cycle (robot placement, reset quirks of ``MultiAgent``, domain randomization,
``hv`` bookkeeping in ``info``) so that every task gets the same observation, camera and info contract
(docs/CONTRACTS.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.agents.multi_agent import MultiAgent
from mani_skill.agents.robots.panda.panda import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import GPUMemoryConfig, SimConfig

from ..ik import damped_least_squares_ik, small_angle_rotation_error
from .appearance import TEXTURE_KINDS, MaterialGroup, attach_solid_textures, paint_group
from .render_detail import RENDER_DETAILS, ground_width, panda_agent_cls, resolve_render_detail

__all__ = [
    "DomainRandomizationConfig",
    "PandaIK",
    "TopoBimanualEnv",
    "ARM_CHAIN_LINKS",
    "look_at_pose",
    "forward_gripper_rot",
]

# Link origins that trace each Panda's kinematic chain from its base to the TCP. Coincident origins
# (link1/link2, link5/link6) are listed once so the polyline has no zero-length segments.
ARM_CHAIN_LINKS: tuple[str, ...] = (
    "panda_link0",
    "panda_link1",
    "panda_link3",
    "panda_link4",
    "panda_link5",
    "panda_link7",
    "panda_hand",
    "panda_hand_tcp",
)

# ManiSkill's Panda rest pose (gripper pointing down, fingers open), the default start of every task: read
# from the agent's `rest` keyframe, the one definition (planning's `panda_rest_qpos` reads it too).
PANDA_REST_QPOS = np.asarray(Panda.keyframes["rest"].qpos, dtype=np.float32)
# IK seed for a gripper pointing forward (+x) with the fingers opening vertically; joint 1 is turned
# toward the target per solve. Found by a grid search: the planar family with joint 6 below its limit.
PANDA_FORWARD_SEED = np.array([0.0, -0.2, 0.0, -2.225, 0.0, 3.596, 2.356], dtype=np.float32)


@dataclass
class DomainRandomizationConfig:
    """Visual domain randomization, re-drawn per env every episode without rebuilding the scene.

    Only appearance changes: the physics state after a reset is identical with DR on or off.
    """

    enabled: bool = False
    color_jitter: float = 0.25
    """Uniform jitter of each RGB channel of registered actors (absolute, colours clipped to [0, 1])."""
    table_colors: bool = True
    """Draw the table colour uniformly from the RGB cube (strong variation, the largest image area);
    False jitters it around its own colour like every other object."""
    roughness_range: tuple[float, float] = (0.2, 0.9)
    metallic_range: tuple[float, float] = (0.0, 0.4)
    camera_pos_noise: float = 0.04
    """Half-width (m) of the uniform cube the scene camera's eye is drawn from."""
    camera_target_noise: float = 0.03
    """Half-width (m) of the uniform cube the scene camera's look-at target is drawn from."""
    camera_roll_noise: float = 0.05
    """Half-width (rad) of the roll about the viewing axis."""
    fov_range: tuple[float, float] = (-0.08, 0.08)
    """Additive range (rad) on the scene camera's vertical field of view."""
    light_intensity_range: tuple[float, float] = (0.5, 1.4)
    light_tint: float = 0.15
    """Per-channel multiplicative tint half-width of the directional lights."""
    ambient_range: tuple[float, float] = (0.15, 0.45)
    texture_prob: float = 0.5
    """Per-episode probability that a material group (table, an object, the rope) gets a procedural texture
    instead of a flat colour; 0 turns texture DR off (materials then keep no texture at all)."""
    texture_size: int = 64
    texture_kinds: tuple[str, ...] = TEXTURE_KINDS
    texture_contrast: tuple[float, float] = (0.3, 0.8)
    """Range of the blend weight between the drawn colour and the pattern's second colour."""

    def __post_init__(self):
        if not 0.0 <= self.texture_prob <= 1.0:
            raise ValueError(f"texture_prob must be in [0, 1], got {self.texture_prob}")
        unknown = set(self.texture_kinds) - set(TEXTURE_KINDS)
        if unknown or not self.texture_kinds:
            raise ValueError(f"texture_kinds must be a non-empty subset of {TEXTURE_KINDS}, got {self.texture_kinds}")
        if self.texture_size < 2:
            raise ValueError(f"texture_size must be >= 2, got {self.texture_size}")


def look_at_pose(eye: torch.Tensor, target: torch.Tensor, roll: torch.Tensor | None = None) -> Pose:
    """Batched camera pose (ManiSkill/SAPIEN convention: x forward, z up) looking from ``eye`` to ``target``."""
    pose = sapien_utils.look_at(eye=eye, target=target, device=eye.device)
    if roll is None:
        return pose
    from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_quaternion, quaternion_multiply

    axis = target - eye
    axis = axis / torch.linalg.norm(axis, dim=-1, keepdim=True)
    dq = axis_angle_to_quaternion(axis * roll[:, None])
    return Pose.create_from_pq(pose.p, quaternion_multiply(dq, pose.q))


@contextlib.contextmanager
def _urdf_attribute_noise_dropped():
    """pytorch_kinematics' URDF parser writes one ``Unknown attribute "D"/"K"/"mu_coulomb"`` line per
    ``<dynamics>`` extension of ManiSkill's Panda URDF to stderr: known noise. Other parser messages
    (unknown tags, duplicated elements) still go to stderr."""
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    previous = core.on_error

    def on_error(message: str) -> None:
        if not message.startswith("Unknown attribute"):
            previous(message)

    core.on_error = on_error
    try:
        yield
    finally:
        core.on_error = previous


_CUDA_RENDER_DEVICE: bool | None = None


def _default_render_backend(requested: str) -> str:
    """ManiSkill's default render backend ("gpu") on a machine without a CUDA render device: ask for the
    CPU renderer directly, which is what ManiSkill falls back to anyway after a warning per env."""
    global _CUDA_RENDER_DEVICE
    if requested not in ("gpu", "sapien_cuda", "cuda"):
        return requested
    if _CUDA_RENDER_DEVICE is None:
        try:
            sapien.Device("cuda")
            _CUDA_RENDER_DEVICE = True
        except RuntimeError as e:
            if str(e) != 'failed to find device "cuda"':
                raise
            _CUDA_RENDER_DEVICE = False
    return requested if _CUDA_RENDER_DEVICE else "sapien_cpu"


class PandaIK:
    """The reset placer: one Panda's TCP in its base frame, one seed per env, joint limits enforced.

    Used to place arms at task-specific start poses (e.g. a mismatched start through the rack); it runs
    once per reset, so a fixed number of iterations over the whole batch is cheap and deterministic. It is
    the project's one IK loop (:func:`topovla_ms.ik.damped_least_squares_ik`, shared with the planner's
    multi-seed search) configured as a *placer*, not a search: the seed's null-space posture pull chooses
    the elbow, no step cap, the small-angle rotation error. The chain is evaluated by pytorch-kinematics
    (the planner has a faster all-links pass of the same URDF); every committed reset state was made with
    these exact numbers, and the planner's pass differs from it by float rounding (~2e-7 rad in the
    solution), which already changed 1 of 12 Rope Pulling oracle trials in a probe. ``tasks/`` does not
    import ``planning/``.
    """

    def __init__(self, urdf_path: str, ee_link: str = "panda_hand_tcp", device: str | torch.device = "cpu"):
        import pytorch_kinematics as pk

        with open(urdf_path, "rb") as f:
            data = f.read()
        with _urdf_attribute_noise_dropped():
            self.chain = pk.build_serial_chain_from_urdf(data, ee_link).to(dtype=torch.float32, device=device)
        low, high = self.chain.get_joint_limits()
        self.low = torch.as_tensor(low, dtype=torch.float32, device=device)
        self.high = torch.as_tensor(high, dtype=torch.float32, device=device)
        self.device = torch.device(device)

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        """TCP homogeneous transforms ``[B, 4, 4]`` in the base frame for arm joints ``q [B, 7]``."""
        return self.chain.forward_kinematics(q).get_matrix()

    def solve(
        self,
        target_pos: torch.Tensor,
        target_rot: torch.Tensor,
        q0: torch.Tensor,
        iterations: int = 60,
        damping: float = 0.05,
        rot_weight: float = 0.5,
        posture_gain: float = 0.1,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve for ``q [B, 7]`` reaching ``target_pos [B, 3]``/``target_rot [B, 3, 3]`` (base frame).

        Redundancy is resolved toward ``q0`` (null-space posture task), so the seed picks the elbow.
        Returns ``(q, pos_error [B])``; callers decide what error is acceptable.
        """
        # Resets run under ManiSkill's ``torch.device`` mode, whose per-op dispatch costs more than the
        # tiny IK ops themselves; every tensor here is created on an explicit device, so bypass it.
        with torch._C.DisableTorchFunction():
            q = damped_least_squares_ik(
                lambda q: (self.fk(q), None),
                lambda q, _: self.chain.jacobian(q),
                q0.clone().to(torch.float32),
                self.low,
                self.high,
                target_pos,
                target_rot,
                small_angle_rotation_error,
                iterations=iterations,
                damping=damping,
                rot_weight=rot_weight,
                pos_tol=5e-4,
                rot_tol=5e-3,
                posture_gain=posture_gain,
            )
            return q, torch.linalg.norm(target_pos - self.fk(q)[:, :3, 3], dim=-1)


class TopoBimanualEnv(BaseEnv):
    """Base of the topology task pack: two Pandas side by side on a table facing +x.

    Agent 0 is the **left** arm at ``(robot_base_x, +robot_base_y, 0)``, agent 1 the **right** arm at
    ``(robot_base_x, -robot_base_y, 0)``. The table top is the plane ``z = 0``. Default control mode is
    ``pd_ee_delta_pose`` (flattened action ``[left(7), right(7)]``).
    """

    SUPPORTED_ROBOTS = [("panda", "panda")]
    SUPPORTED_REWARD_MODES = ["normalized_dense", "dense", "sparse", "none"]
    agent: MultiAgent

    # Subclasses set these.
    h_star: int = 0
    instruction: str = ""
    task_name: str = ""

    robot_base_x = 0.0
    robot_base_y = 0.35
    robot_base_z = 0.0
    table_half_size = (0.65, 0.8, 0.025)
    table_center_x = 0.3
    table_height = 0.76
    scene_camera_eye = (1.05, -0.55, 0.85)
    scene_camera_target = (0.35, 0.0, 0.1)
    scene_camera_fov = 0.95
    human_camera_eye = (1.3, -0.9, 1.0)
    human_camera_target = (0.3, 0.0, 0.1)
    table_rgba = (0.82, 0.74, 0.62, 1.0)

    def __init__(
        self,
        *args,
        robot_uids=("panda", "panda"),
        control_mode: str | None = "pd_ee_delta_pose",
        robot_init_qpos_noise: float = 0.02,
        camera_width: int = 224,
        camera_height: int = 224,
        domain_randomization: bool | DomainRandomizationConfig = False,
        render_detail: str = "auto",
        reconfiguration_freq: int | None = None,
        **kwargs,
    ):
        """``render_detail``: the arms' visual meshes, ``"full"`` (ManiSkill's), ``"low"`` (decimated, ~13x
        fewer triangles: the CPU render path, tasks/render_detail.py) or ``"auto"`` (low on the
        ``physx_cpu`` sim backend, full otherwise). Only visual geometry differs; the resolved value is
        ``self.render_detail``.

        ``reconfiguration_freq``: ManiSkill's; ``None`` means 1 (a fresh scene every reset) for a single env
        and 0 for batched envs. PhysX keeps solver and contact-cache state across a reset (persistent
        contact manifolds, friction anchors) that no SAPIEN call clears and ManiSkill's get/set_state does
        not hold, so with a gripper on a rope or cable an episode depended on the one its env ran before,
        although every pose, velocity, joint position and drive target after the reset was identical
        (tests/test_conformance.py; docs/evaluation.md, "Parallelism and reproducibility"). A fresh scene
        makes a trial a function of its seed alone. Batched envs reset partially, which cannot
        reconfigure, and keep ManiSkill's default of 0."""
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if kwargs.get("num_envs", 1) == 1 else 0
        if tuple(robot_uids) != ("panda", "panda"):
            raise ValueError(f"{type(self).__name__} supports robot_uids=('panda', 'panda'), got {robot_uids!r}")
        if camera_width <= 0 or camera_height <= 0:
            raise ValueError(f"camera size must be positive, got {camera_width}x{camera_height}")
        _check_env_kwargs(robot_init_qpos_noise, kwargs)
        if isinstance(domain_randomization, bool):
            domain_randomization = DomainRandomizationConfig(enabled=domain_randomization)
        self.dr = domain_randomization
        if render_detail not in RENDER_DETAILS:
            raise ValueError(f"render_detail must be one of {RENDER_DETAILS}, got {render_detail!r}")
        self._render_detail_arg = render_detail
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.camera_width, self.camera_height = int(camera_width), int(camera_height)
        self._dr_groups: list[MaterialGroup] = []
        self._dr_lights: dict[int, list[tuple[Any, np.ndarray]]] = {}  # sub-scene -> (light, base colour)
        self._ik: PandaIK | None = None
        # None is what ManiSkill's tools pass for "the default": ours, not the Panda's pd_joint_delta_pos
        control_mode = "pd_ee_delta_pose" if control_mode is None else control_mode
        kwargs["render_backend"] = _default_render_backend(kwargs.get("render_backend", "gpu"))
        super().__init__(
            *args,
            robot_uids=robot_uids,
            control_mode=control_mode,
            reconfiguration_freq=reconfiguration_freq,
            **kwargs,
        )

    # ------------------------------------------------------------------ configs
    @property
    def _default_sim_config(self):
        """100 Hz physics / 20 Hz control; rope tasks override with 200 Hz (30-link chains go NaN at 100)."""
        return SimConfig(
            sim_freq=100,
            control_freq=20,
            gpu_memory_config=GPUMemoryConfig(
                found_lost_pairs_capacity=2**25, max_rigid_patch_count=2**19, max_rigid_contact_count=2**21
            ),
        )

    @property
    def _default_sensor_configs(self):
        # Mounted on a kinematic actor so DR can move the camera per env without rebuilding sensors.
        return [
            CameraConfig(
                "scene_camera",
                pose=sapien.Pose(),
                width=self.camera_width,
                height=self.camera_height,
                fov=self.scene_camera_fov,
                near=0.01,
                far=10.0,
                mount=self.camera_mount,
            )
        ]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(self.human_camera_eye, self.human_camera_target)
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 10.0)

    # ------------------------------------------------------------------ loading
    def _load_agent(self, options: dict):
        # The agents are ManiSkill's Panda or its low-poly-visual twin (same uid, kinematics, collisions);
        # robot_uids stays ("panda", "panda") for everything that reads it.
        self.render_detail = resolve_render_detail(self._render_detail_arg, self.backend.sim_backend)
        agent_cls = panda_agent_cls(self.render_detail)
        uids, self.robot_uids = self.robot_uids, (agent_cls, agent_cls)
        try:
            super()._load_agent(options, [sapien.Pose(p=p) for p in self.robot_base_positions()])
        finally:
            self.robot_uids = uids

    def robot_base_positions(self) -> list[list[float]]:
        x, y, z = self.robot_base_x, self.robot_base_y, self.robot_base_z
        return [[x, y, z], [x, -y, z]]

    def _load_scene(self, options: dict):
        self._dr_groups = []
        hx, hy, hz = self.table_half_size
        tables = []
        for i in range(self.num_envs):  # one builder per env: each env owns its material (per-env DR colours)
            b = self.scene.create_actor_builder()
            b.add_box_collision(half_size=[hx, hy, hz])
            b.add_box_visual(half_size=[hx, hy, hz], material=sapien.render.RenderMaterial(base_color=self.table_rgba))
            b.initial_pose = sapien.Pose(p=[self.table_center_x, 0, -hz])
            b.set_scene_idxs([i])
            tables.append(b.build_static(name=f"table_{i}"))
        self.table = Actor.merge(tables, name="table")
        self._dr_groups.append(
            MaterialGroup.of([_materials_of(t) for t in self.table._objs], free_color=self.dr.table_colors)
        )
        self.ground = build_ground(
            self.scene, floor_width=ground_width(self.render_detail), altitude=-self.table_height
        )
        if self.robot_base_z < -0.05:  # robots stand on pedestals beside the table
            pb = self.scene.create_actor_builder()
            h = (self.robot_base_z + self.table_height) / 2
            for p in self.robot_base_positions():
                pose = sapien.Pose([p[0], p[1], self.robot_base_z - h])
                pb.add_box_collision(pose, half_size=[0.1, 0.1, h])
                pb.add_box_visual(
                    pose, half_size=[0.1, 0.1, h], material=sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.32, 1])
                )
            pb.initial_pose = sapien.Pose()
            self.pedestals = pb.build_static(name="pedestals")
        mb = self.scene.create_actor_builder()
        mb.initial_pose = sapien.Pose()
        self.camera_mount = mb.build_kinematic(name="scene_camera_mount")
        self._load_task(options)
        if self.dr.enabled and self.dr.texture_prob > 0:
            attach_solid_textures(self._dr_groups)  # before the first render, or swaps are ignored

    def _load_lighting(self, options: dict):
        """Default ManiSkill lighting, but keeping handles on the lights so DR can re-draw them."""
        self.scene.set_ambient_light([0.3, 0.3, 0.3])
        self._dr_lights = {}
        specs = [([1, 1, -1], [1.0, 1.0, 1.0], self.enable_shadow), ([0, 0, -1], [1.0, 1.0, 1.0], False)]
        for sub, sub_scene in enumerate(self.scene.sub_scenes):
            for direction, color, shadow in specs:
                entity = sapien.Entity()
                entity.name = "directional_light"
                light = sapien.render.RenderDirectionalLightComponent()
                entity.add_component(light)
                light.color = color
                light.shadow = shadow
                light.shadow_near, light.shadow_far, light.shadow_map_size = -10.0, 10.0, 2048
                light.shadow_half_size = 5.0
                light.pose = sapien.Pose([0, 0, 0], sapien.math.shortest_rotation([1, 0, 0], direction))
                sub_scene.add_entity(entity)
                self._dr_lights.setdefault(sub, []).append((light, np.asarray(color, dtype=np.float32)))

    def register_dr_actor(self, actor: Actor, rgba: Sequence[float] | None = None) -> None:
        """Let DR re-draw ``actor``'s look each episode: one colour offset for all its materials (each
        around its own colour at registration), roughness, metallic and maybe a texture. ``rgba`` is kept
        for callers' readability. Build the actor per env (``set_scene_idxs``) for per-env looks."""
        self.register_dr_materials([_materials_of(obj) for obj in actor._objs])

    def register_dr_materials(self, per_env_materials: Sequence[Sequence]) -> None:
        """As :meth:`register_dr_actor` for materials that are not one actor's (a rope's links):
        ``per_env_materials[e]`` lists env ``e``'s materials, or one list shared by all envs."""
        self._dr_groups.append(MaterialGroup.of(per_env_materials))

    # ------------------------------------------------------------------ task hooks
    def _load_task(self, options: dict) -> None:
        raise NotImplementedError

    def _initialize_task(self, env_idx: torch.Tensor, options: dict) -> None:
        raise NotImplementedError

    def _hv_loops(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(loop [B, N, 3], obstacle [B, M, 3])`` closed polylines for h^v."""
        raise NotImplementedError

    def _evaluate_task(self, hv) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    # ------------------------------------------------------------------ episode init
    @property
    def left_agent(self):
        return self.agent.agents[0]

    @property
    def right_agent(self):
        return self.agent.agents[1]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            if not hasattr(self, "_ever_hv_correct"):
                self._ever_hv_correct = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            self._ever_hv_correct[env_idx] = False
            base = torch.as_tensor(PANDA_REST_QPOS, device=self.device)
            for agent, p in zip(self.agent.agents, self.robot_base_positions()):
                # MultiAgent.reset(qpos) forwards the wrong argument in 3.0.1: reset each agent directly.
                q = base[None].repeat(b, 1) + torch.randn((b, 9)) * self.robot_init_qpos_noise
                q[:, 7:] = 0.04
                # setters get [b] rows: on the GPU sim ManiSkill's reset mask maps them onto env_idx
                agent.reset(q)
                agent.robot.set_pose(Pose.create_from_pq(torch.tensor([p], device=self.device).repeat(b, 1)))
            self._initialize_task(env_idx, options)
            # Appearance last, with its own generator: DR on/off must not change the physics draw.
            self._randomize_visuals(env_idx)

    def _set_arm_tcp(
        self,
        agent_index: int,
        env_idx: torch.Tensor,
        pos_world: torch.Tensor,
        rot_world: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        qpos_noise: float | None = None,
    ) -> torch.Tensor:
        """Place an arm so its TCP is at ``pos_world [b, 3]`` (gripper forward by default) via IK.

        The IK starts from the rest pose for top-down grasps, else from :data:`PANDA_FORWARD_SEED` turned
        toward the target; ``qpos_noise`` (default ``robot_init_qpos_noise``; 0 for exact placement) is
        added to the solution. ``mask [b]`` moves only
        those rows (the others keep their joints). Writes ``[b]`` rows, so call it inside
        ``_initialize_episode`` (GPU sim: the reset mask selects ``env_idx``) or with every env.
        Returns the per-env TCP position error of the IK (before the noise).
        """
        agent = self.agent.agents[agent_index]
        if self._ik is None:
            self._ik = PandaIK(agent.urdf_path, device=self.device)
        rel = pos_world - agent.robot.pose.p[env_idx]  # robots are not rotated: base frame = world axes
        if rot_world is None:
            rot_world = forward_gripper_rot(len(env_idx), self.device, right_arm=agent_index == 1)
        # Seed from the family matching the requested approach: pointing down -> rest pose, else forward.
        down = rot_world[:, 2, 2] < -0.5
        seed = torch.where(
            down[:, None],
            torch.as_tensor(PANDA_REST_QPOS[:7], device=self.device),
            torch.as_tensor(PANDA_FORWARD_SEED, device=self.device),
        ).clone()
        seed[:, 0] = torch.where(down, seed[:, 0], torch.atan2(rel[:, 1], rel[:, 0]))
        # turn joint 7 so the seed's hand already matches the target's roll about the approach axis
        m = self._ik.fk(seed)[:, :3, :3]
        d = m.transpose(1, 2) @ rot_world
        seed[:, 6] = _wrap(seed[:, 6] + torch.atan2(d[:, 1, 0], d[:, 0, 0]), self._ik.low[6], self._ik.high[6])
        q, err = self._ik.solve(rel, rot_world, seed)
        noise = self.robot_init_qpos_noise if qpos_noise is None else float(qpos_noise)
        if noise > 0:
            q = q + torch.randn_like(q) * noise
        q = torch.clamp(q, self._ik.low, self._ik.high)
        qfull = agent.robot.get_qpos()[env_idx].clone()
        qfull[:, :7] = q if mask is None else torch.where(mask[:, None], q, qfull[:, :7])
        agent.reset(qfull)
        return err

    # ------------------------------------------------------------------ DR
    def _randomize_visuals(self, env_idx: torch.Tensor) -> None:
        eye0 = torch.tensor(self.scene_camera_eye, dtype=torch.float32, device=self.device)[None].repeat(
            len(env_idx), 1
        )
        tgt0 = torch.tensor(self.scene_camera_target, dtype=torch.float32, device=self.device)[None].repeat(
            len(env_idx), 1
        )
        if not self.dr.enabled:
            self.camera_mount.set_pose(look_at_pose(eye0, tgt0))
            return
        cfg = self.dr
        # Each env's generator is seeded by one draw from ManiSkill's per-env episode RNG: a seeded reset
        # rebuilds that RNG from the seed (the same look again), an unseeded one (ManiSkillVectorEnv's
        # auto-resets) lets it advance (a new look every episode). It is a numpy stream, not torch's
        # global one, so the physics initial state is identical whether DR is on or off.
        idx = env_idx.cpu().numpy()
        rngs = [np.random.default_rng([self._dr_episode_draw(int(i)), int(i), 7919]) for i in idx]
        u = lambda n: np.stack([r.uniform(-1.0, 1.0, n) for r in rngs]).astype(np.float32)
        eye = eye0 + torch.from_numpy(u(3)).to(self.device) * cfg.camera_pos_noise
        tgt = tgt0 + torch.from_numpy(u(3)).to(self.device) * cfg.camera_target_noise
        roll = torch.from_numpy(u(1)[:, 0]).to(self.device) * cfg.camera_roll_noise
        self.camera_mount.set_pose(look_at_pose(eye, tgt, roll))
        lo, hi = cfg.fov_range
        fovs = self.scene_camera_fov + lo + (hi - lo) * (u(1)[:, 0] + 1) / 2
        cam = self.scene.sensors.get("scene_camera") if hasattr(self.scene, "sensors") else None
        if cam is not None:
            render_cams = cam.camera._render_cameras
            for k, i in enumerate(idx):
                render_cams[i if len(render_cams) > 1 else 0].set_fovy(float(fovs[k]), compute_x=True)
        n_sub = len(self.scene.sub_scenes)
        for k, i in enumerate(idx):
            for group in self._dr_groups:
                paint_group(group, int(i), rngs[k], cfg)
            # Lights live per sub-scene: one per env on the CPU and on the GPU sim (not in GUI single-scene mode).
            for light, color in self._dr_lights.get(i if n_sub > 1 else 0, []):
                scale = rngs[k].uniform(*cfg.light_intensity_range) * (
                    1 + rngs[k].uniform(-cfg.light_tint, cfg.light_tint, 3)
                )
                light.color = (color * scale).tolist()
            amb = rngs[k].uniform(*cfg.ambient_range)
            self.scene.sub_scenes[i if n_sub > 1 else 0].render_system.ambient_light = [amb, amb, amb]

    def _dr_episode_draw(self, env: int) -> int:
        """This episode's DR seed for ``env``, drawn from ManiSkill's episode RNG (advances per reset)."""
        rng = self._batched_episode_rng
        if rng is None:  # only before ManiSkill's first reset
            return 0
        return int(rng[env].randint(2**31))

    def reset(self, seed=None, options=None):
        # cleared here too, not only in _initialize_episode: reset_to_env_states skips that hook
        if hasattr(self, "_ever_hv_correct"):
            idx = (options or {}).get("env_idx")
            if idx is None:
                self._ever_hv_correct[:] = False
            else:
                self._ever_hv_correct[torch.as_tensor(idx, device=self.device).long()] = False
        return super().reset(seed=seed, options=options)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict[str, torch.Tensor]:
        from topovla_ms.topology import hv_signature

        loop, obstacle = self._hv_loops()
        hv = hv_signature(loop, obstacle)
        info = self._evaluate_task(hv)
        if "success" not in info:
            raise KeyError(f"{type(self).__name__}._evaluate_task must return a 'success' entry")
        hv_correct = (hv.hv == self.h_star) & hv.valid
        if not hasattr(self, "_ever_hv_correct"):
            self._ever_hv_correct = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self._ever_hv_correct |= hv_correct
        info.update(
            hv=hv.hv.long(),
            hv_value=hv.value.float(),
            hv_valid=hv.valid,
            hv_min_distance=hv.min_distance.float(),
            hv_correct=hv_correct,
            ever_hv_correct=self._ever_hv_correct.clone(),
        )
        return info

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return info["success"].float()

    # ------------------------------------------------------------------ observation helpers
    def arm_chain_points(self, agent_index: int) -> torch.Tensor:
        """Link origins ``[B, K, 3]`` (base -> TCP) of one arm, the physical path of the virtual loop."""
        if self.gpu_sim_enabled:
            links = self.agent.agents[agent_index].robot.links_map
            return torch.stack([links[n].pose.p for n in ARM_CHAIN_LINKS], dim=1)
        return self._cpu_chain_points([self._chain_objects()[agent_index]])[0]

    def arm_chains(self) -> torch.Tensor:
        """Both arms' link origins ``[A, B, K, 3]`` (agent order, base -> TCP) in one read per step."""
        if self.gpu_sim_enabled:
            return torch.stack([self.arm_chain_points(i) for i in range(len(self.agent.agents))], 0)
        return self._cpu_chain_points(self._chain_objects())

    def _chain_objects(self) -> list[list[list]]:
        """Per agent, per chain link: the per-env SAPIEN link objects; looked up once per loaded scene
        (keyed by the agent object, which a reconfiguring reset replaces)."""
        cache = getattr(self, "_chain_objs_cache", None)
        if cache is None or cache[0] is not self.agent:
            objs = [[a.robot.links_map[n]._objs for n in ARM_CHAIN_LINKS] for a in self.agent.agents]
            cache = self._chain_objs_cache = (self.agent, objs)
        return cache[1]

    def _cpu_chain_points(self, agents: list[list[list]]) -> torch.Tensor:
        # CPU sim: read the entity poses directly (one numpy array), ~8x cheaper than Link.pose per link
        pts = np.array([[[o.entity_pose.p for o in objs] for objs in links] for links in agents], dtype=np.float32)
        return torch.from_numpy(pts).transpose(1, 2).to(self.device)  # [A, K, B, 3] -> [A, B, K, 3]

    # PEEK's masking-point labels: loop points outside this z band (m, table top = 0) are virtual closures
    # "through the air" (e.g. Cable Threading's lifted closure), not points on an object.
    peek_workspace_z: tuple[float, float] = (-0.05, 1.0)
    peek_min_points: int = 16  # object runs with fewer points are subdivided to at least this many

    def peek_object_points(self) -> torch.Tensor:
        """Points ``[B, K, 3]`` (world) on the objects the task moves, for PEEK's masking-point labels.

        Generic default from the task's virtual loop ``L_t`` (its ``_hv_loops()``), which already traces
        the manipulated objects (Box Pickup: left handle -> box centre -> right handle; rope tasks: the
        centreline): loop points that are arm-chain link origins and points outside
        ``peek_workspace_z`` are dropped (the same columns in every env, so ``K`` is fixed), and the
        remaining contiguous runs are linearly subdivided until there are ``peek_min_points``. Which
        points *move* is decided by the labeller, so static parts (a clamped cable root) are harmless.
        Tasks with richer object geometry may override this.
        """
        loop = self._hv_loops()[0].float()  # [B, N, 3]
        arms = torch.cat([self.arm_chain_points(i) for i in range(len(self.agent.agents))], 1).to(loop)
        is_arm = (torch.cdist(loop, arms) < 1e-5).any(-1)  # [B, N]
        lo, hi = self.peek_workspace_z
        outside = (loop[..., 2] < lo) | (loop[..., 2] > hi)
        keep = ~(is_arm | outside).any(0)  # [N], a column dropped in any env is dropped in all
        if not bool(keep.any()):
            raise RuntimeError(
                f"{type(self).__name__}: no virtual-loop point lies on an object; override peek_object_points"
            )
        idx = torch.nonzero(keep).reshape(-1).tolist()
        runs: list[list[int]] = [[idx[0]]]
        for i in idx[1:]:  # contiguous loop indices form one object path
            if i == runs[-1][-1] + 1:
                runs[-1].append(i)
            else:
                runs.append([i])
        segments = sum(len(r) - 1 for r in runs)
        parts = max(1, -(-(self.peek_min_points - len(runs)) // segments)) if segments else 1  # ceil
        out = []
        for r in runs:
            pts = loop[:, r]  # [B, k, 3]
            if parts > 1 and len(r) > 1:
                w = torch.arange(parts, dtype=loop.dtype, device=loop.device) / parts  # [parts]
                seg = pts[:, :-1, None] + w[None, None, :, None] * (pts[:, 1:, None] - pts[:, :-1, None])
                pts = torch.cat([seg.flatten(1, 2), pts[:, -1:]], 1)
            out.append(pts)
        return torch.cat(out, 1)

    def ee_poses(self) -> torch.Tensor:
        """TCP poses ``[B, 2, 7]`` (xyz + wxyz, world frame), left then right."""
        return torch.stack([a.tcp.pose.raw_pose for a in self.agent.agents], dim=1)

    def robot_state(self) -> torch.Tensor:
        """``[B, 32]``: left qpos (9), right qpos (9), left TCP pose (7), right TCP pose (7)."""
        qs = [a.robot.get_qpos() for a in self.agent.agents]
        return torch.cat(qs + [a.tcp.pose.raw_pose for a in self.agent.agents], dim=-1).float()

    def scene_camera_params(self) -> dict[str, torch.Tensor]:
        """``intrinsic_cv [B, 3, 3]`` and ``extrinsic_cv [B, 3, 4]`` (world -> camera, OpenCV) of the scene camera."""
        self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        params = self.scene.sensors["scene_camera"].get_params()
        return dict(intrinsic_cv=params["intrinsic_cv"].float(), extrinsic_cv=params["extrinsic_cv"].float())

    # ------------------------------------------------------------------ state and contacts (Algorithm 1)
    def snapshot_state(self) -> tuple[dict, torch.Tensor]:
        """``(state dict, elapsed steps [B])``: what :meth:`restore_state` needs to return to this state."""
        return self.get_state_dict(), self._elapsed_steps.clone()

    def restore_state(self, state: dict, elapsed_steps: torch.Tensor) -> dict:
        """Set the sim state and the step counter back; returns the restored state's ``info`` (h^v etc.)."""
        self.set_state_dict(state)
        self._elapsed_steps[...] = elapsed_steps
        return self.evaluate()

    def _component_ids(self, names: Sequence[str]) -> set[int]:
        """ids of the PhysX bodies of the actors / articulations named (env attributes; absent names skipped)."""
        ids: set[int] = set()
        for n in names:
            obj = getattr(self, n, None)
            if obj is None:
                continue
            obj = getattr(obj, "articulation", obj)
            links = obj.get_links() if hasattr(obj, "get_links") else [obj]
            for link in links:
                ids |= {id(c) for c in getattr(link, "_objs", [])}
        return ids

    def arm_contacts(
        self, arm: int, touch_ok: Sequence[str] = (), penetration_tol: float = 2e-3
    ) -> list[tuple[str, str, float]]:
        """``(body, body, separation)`` of contacts of ``arm``'s links with anything but the actors named in
        ``touch_ok`` (env attributes), penetrating deeper than ``penetration_tol`` m, in the current CPU-sim
        state (after a step)."""
        own = {id(c) for link in self.agent.agents[arm].robot.get_links() for c in link._objs}
        ok = self._component_ids(touch_ok)
        out = []
        for c in self.scene.px.get_contacts():
            mine = [id(b) in own for b in c.bodies]
            if mine[0] == mine[1]:
                continue
            other = c.bodies[1] if mine[0] else c.bodies[0]
            if id(other) in ok:
                continue
            sep = min((p.separation for p in c.points), default=0.0)
            if sep < -penetration_tol:
                out.append((str(c.bodies[0].entity.name), str(c.bodies[1].entity.name), float(sep)))
        return out

    def render_scene_rgb(self) -> torch.Tensor:
        """Render only the scene camera now: ``uint8 [B, H, W, 3]``."""
        cam = self.scene.sensors["scene_camera"]
        self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        cam.capture()
        return cam.get_obs(rgb=True, depth=False, segmentation=False, position=False)["rgb"][..., :3]

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.ee_poses().flatten(1))

    def _step_action(self, action):
        """Also accept the flattened ``[B, 14]`` action (``[left(7), right(7)]``) besides ManiSkill's dict."""
        if isinstance(action, (np.ndarray, torch.Tensor)):
            sizes = [int(np.prod(sp.shape[-1:])) for sp in self.agent.single_action_space.values()]
            if action.shape[-1] == sum(sizes):
                action = torch.as_tensor(action, device=self.device, dtype=torch.float32)
                if not torch.isfinite(action).all():
                    raise ValueError("action contains NaN or inf")
                parts = torch.split(action, sizes, dim=-1)
                action = dict(zip(self.agent.single_action_space.keys(), parts))
            else:
                raise ValueError(f"flat action must have last dim {sum(sizes)}, got shape {tuple(action.shape)}")
        return super()._step_action(action)


def forward_gripper_rot(
    n: int, device, yaw: torch.Tensor | None = None, pitch: float | torch.Tensor = 0.0, right_arm: bool = False
) -> torch.Tensor:
    """TCP rotation ``[n, 3, 3]``: approach axis (TCP z) along +x with the fingers opening vertically,
    tilted down by ``pitch`` (rad, about world y) and then turned by ``yaw`` (rad, about world z).

    ``right_arm`` turns the hand 180 deg about its approach axis: the mirror image of the left arm's
    grasp, so the right arm's IK solution mirrors the left's (elbow out) instead of crossing inward.
    """
    r = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], device=device)
    if right_arm:
        r = r * torch.tensor([-1.0, -1.0, 1.0], device=device)
    r = r[None].repeat(n, 1, 1)
    pitch = torch.as_tensor(pitch, dtype=torch.float32, device=device).expand(n)
    yaw = torch.zeros(n, device=device) if yaw is None else yaw.to(device=device, dtype=torch.float32)
    z, o = torch.zeros(n, device=device), torch.ones(n, device=device)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    ry = torch.stack([torch.stack([cp, z, sp], -1), torch.stack([z, o, z], -1), torch.stack([-sp, z, cp], -1)], -2)
    c, s = torch.cos(yaw), torch.sin(yaw)
    rz = torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)
    return rz @ ry @ r


def _wrap(a: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Shift angles by multiples of 2 pi into [low, high] where possible (else clamp)."""
    a = torch.remainder(a - low, 2 * np.pi) + low
    return torch.clamp(a, low, high)


def _materials_of(entity) -> list:
    comp = entity.find_component_by_type(sapien.render.RenderBodyComponent)
    return [] if comp is None else [s.material for s in comp.render_shapes]


def _check_env_kwargs(qpos_noise: Any, kwargs: dict) -> None:
    """One clear line for settings ManiSkill would take silently or fail on deep inside."""
    import math

    from mani_skill.envs.utils.system.backend import parse_backend_device_id, sim_backend_name_mapping

    if (
        isinstance(qpos_noise, bool)
        or not isinstance(qpos_noise, (int, float))
        or not math.isfinite(qpos_noise)
        or qpos_noise < 0
    ):
        raise ValueError(f"robot_init_qpos_noise must be a finite number >= 0 (radians), got {qpos_noise!r}")
    num_envs = kwargs.get("num_envs", 1)
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    backend = kwargs.get("sim_backend", "auto")
    if backend != "auto":
        name = parse_backend_device_id(backend)[0] if isinstance(backend, str) else backend
        if name not in sim_backend_name_mapping:
            raise ValueError(
                f"unknown sim_backend {backend!r}; use 'auto' or one of {sorted(sim_backend_name_mapping)}"
            )
