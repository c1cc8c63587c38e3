"""A sphere-and-primitive collision model for the Panda that needs neither mplib nor FCL.

Robot links are covered by spheres that we fit ourselves to the link collision meshes of the URDF the
simulator loads (`fit_panda_spheres`; cached in `spheres_panda.json`): every sampled surface point of a
link lies inside one of its spheres (fresh samples: within 2 mm, see tests), so the model is conservative. Obstacles are
primitives (spheres, capsules, oriented boxes) held as stacked tensors, and every check is one batched
torch expression over configurations x spheres x primitives. `verify_path_in_sim` replays a joint path in
the simulator itself and reads PhysX contacts, for when the approximation must be confirmed.
"""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch

from .kinematics import LINK_NAMES, PandaKinematics, panda_urdf_path, quat_to_matrix

SPHERES_JSON = os.path.join(os.path.dirname(__file__), "spheres_panda.json")


# --------------------------------------------------------------------------------------------------
# Primitives
# --------------------------------------------------------------------------------------------------
@dataclass
class Sphere:
    center: Sequence[float]
    radius: float
    name: str = "sphere"


@dataclass
class Capsule:
    """Segment `a`-`b` swept by a ball of `radius` (ring and rope pieces, posts, bars)."""

    a: Sequence[float]
    b: Sequence[float]
    radius: float
    name: str = "capsule"


@dataclass
class Box:
    """Oriented box: `center`, `half_size` along its own axes, orientation `quat` (wxyz)."""

    center: Sequence[float]
    half_size: Sequence[float]
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0)
    name: str = "box"


Primitive = Sphere | Capsule | Box


class CollisionWorld:
    """Static obstacles as stacked tensors, queried by signed distance to points (sphere centers)."""

    def __init__(self, primitives: Sequence[Primitive] = (), dtype: torch.dtype = torch.float32) -> None:
        self.dtype = dtype
        self.primitives = list(primitives)
        sph = [p for p in self.primitives if isinstance(p, Sphere)]
        cap = [p for p in self.primitives if isinstance(p, Capsule)]
        box = [p for p in self.primitives if isinstance(p, Box)]
        unknown = [p for p in self.primitives if not isinstance(p, (Sphere, Capsule, Box))]
        if unknown:
            raise TypeError(f"unsupported primitive types: {sorted({type(p).__name__ for p in unknown})}")
        t = lambda x, n: torch.as_tensor(np.asarray(x, dtype=np.float64).reshape(-1, n), dtype=dtype)
        self.sphere_c = t([p.center for p in sph], 3)
        self.sphere_r = torch.as_tensor([float(p.radius) for p in sph], dtype=dtype)
        self.cap_a = t([p.a for p in cap], 3)
        self.cap_b = t([p.b for p in cap], 3)
        self.cap_r = torch.as_tensor([float(p.radius) for p in cap], dtype=dtype)
        self.box_c = t([p.center for p in box], 3)
        self.box_h = t([p.half_size for p in box], 3)
        self.box_R = quat_to_matrix(t([p.quat for p in box], 4)) if box else torch.zeros(0, 3, 3, dtype=dtype)
        self.names = [p.name for p in sph] + [p.name for p in cap] + [p.name for p in box]
        for name, v in [
            ("sphere", self.sphere_c),
            ("capsule", self.cap_a),
            ("capsule", self.cap_b),
            ("box", self.box_c),
            ("box", self.box_h),
        ]:
            if not torch.isfinite(v).all():
                raise ValueError(f"{name} primitive has NaN or inf coordinates")
        if (self.sphere_r < 0).any() or (self.cap_r < 0).any() or (self.box_h < 0).any():
            raise ValueError("primitive radii and half sizes must be non-negative")

    def __len__(self) -> int:
        return len(self.names)

    def extended(self, primitives: Sequence[Primitive]) -> CollisionWorld:
        return CollisionWorld(self.primitives + list(primitives), self.dtype)

    def signed_distance_all(self, points: torch.Tensor) -> torch.Tensor:
        """`points [..., 3]` -> `[..., M]` signed distance to each primitive (negative inside), order of `names`."""
        out = []
        if self.sphere_c.shape[0]:
            out.append((points[..., None, :] - self.sphere_c).norm(dim=-1) - self.sphere_r)
        if self.cap_a.shape[0]:
            ab = self.cap_b - self.cap_a
            ap = points[..., None, :] - self.cap_a
            t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
            out.append((ap - t[..., None] * ab).norm(dim=-1) - self.cap_r)
        if self.box_c.shape[0]:
            local = torch.einsum("mji,...mj->...mi", self.box_R, points[..., None, :] - self.box_c)
            q = local.abs() - self.box_h
            outside = q.clamp_min(0).norm(dim=-1)
            inside = q.amax(-1).clamp_max(0)
            out.append(outside + inside)
        if not out:
            return points.new_full((*points.shape[:-1], 0), math.inf)
        return torch.cat(out, dim=-1)

    def signed_distance(self, points: torch.Tensor) -> torch.Tensor:
        """`[..., 3]` -> `[...]` distance to the nearest obstacle surface (+inf for an empty world)."""
        d = self.signed_distance_all(points)
        return d.amin(-1) if d.shape[-1] else points.new_full(points.shape[:-1], math.inf)


# --------------------------------------------------------------------------------------------------
# Robot spheres: fitting and loading
# --------------------------------------------------------------------------------------------------
def _link_collision_geometry(urdf_path: str) -> dict[str, list]:
    """Per link: list of ('mesh', path) or ('box', size, origin 4x4) collision entries from the URDF."""
    import trimesh.transformations as tf

    root = ET.parse(urdf_path).getroot()
    base = os.path.dirname(urdf_path)
    out: dict[str, list] = {}
    for link in root.findall("link"):
        name = link.get("name")
        if name not in LINK_NAMES:
            continue
        entries = []
        for col in link.findall("collision"):
            org = col.find("origin")
            xyz = [float(v) for v in (org.get("xyz", "0 0 0").split() if org is not None else [0, 0, 0])]
            rpy = [float(v) for v in (org.get("rpy", "0 0 0").split() if org is not None else [0, 0, 0])]
            M = tf.euler_matrix(*rpy, axes="sxyz")
            M[:3, 3] = xyz
            geom = col.find("geometry")
            mesh = geom.find("mesh")
            box = geom.find("box")
            if mesh is not None:
                entries.append(("mesh", os.path.join(base, mesh.get("filename")), M))
            elif box is not None:
                entries.append(("box", [float(v) for v in box.get("size").split()], M))
            else:
                raise ValueError(f"unsupported collision geometry in link {name}")
        if entries:
            out[name] = entries
    return out


def _link_mesh(entries: list):
    import trimesh

    parts = []
    for kind, arg, M in entries:
        m = trimesh.load(arg, force="mesh") if kind == "mesh" else trimesh.creation.box(extents=arg)
        m = m.copy()
        m.apply_transform(M)
        parts.append(m)
    return trimesh.util.concatenate(parts)


def _fit_link(
    mesh, k: int, rng: np.random.Generator, n_surface: int = 3000, iters: int = 400
) -> tuple[np.ndarray, np.ndarray]:
    """Cover `mesh` with `k` spheres that bulge as little as possible beyond it.

    For a convex hull with face planes (n_f, d_f), a sphere (c, r) sticks out by at most
    `r - depth(c)`, depth(c) = min_f (d_f - n_f . c). We minimize the mean squared protrusion plus a
    penalty on uncovered surface samples (centers and radii by Adam from a k-means start), then make the
    cover exact: every surface sample is inside some sphere, so the model stays conservative.
    """
    import trimesh

    hull = mesh.convex_hull
    surf, _ = trimesh.sample.sample_surface(hull, n_surface, seed=int(rng.integers(1 << 31)))
    surf = np.concatenate([surf, np.asarray(hull.vertices)], 0)
    normals, offsets = hull.face_normals, (hull.face_normals * hull.triangles[:, 0]).sum(-1)
    lo, hi = hull.bounds
    vol = rng.uniform(lo, hi, size=(20000, 3))
    vol = vol[(vol @ normals.T - offsets <= 0).all(1)]
    centers = [vol[0]]
    for _ in range(1, k):  # farthest-point init, then Lloyd
        d = np.min(np.linalg.norm(vol[:, None] - np.asarray(centers)[None], axis=-1), axis=1)
        centers.append(vol[d.argmax()])
    centers = np.asarray(centers)
    for _ in range(20):
        lab = np.linalg.norm(vol[:, None] - centers[None], axis=-1).argmin(1)
        centers = np.stack([vol[lab == j].mean(0) if (lab == j).any() else centers[j] for j in range(k)])

    P = torch.as_tensor(surf, dtype=torch.float64)
    Nf = torch.tensor(np.array(normals), dtype=torch.float64)
    Df = torch.as_tensor(offsets, dtype=torch.float64)
    c = torch.as_tensor(centers, dtype=torch.float64).requires_grad_(True)
    d0 = torch.cdist(P, c.detach()).amin(0)
    r = d0.clone().requires_grad_(True)
    opt = torch.optim.Adam([c, r], lr=2e-3)
    for it in range(iters):
        w = 10.0 * (1 + it / 20)
        depth = (Df - c @ Nf.T).amin(-1)
        protrude = (r - depth).clamp_min(0)
        gap = (torch.cdist(P, c) - r).amin(-1).clamp_min(0)
        loss = (protrude**2).mean() + w * (gap**2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    centers, radii = c.detach().numpy(), r.detach().numpy().clip(min=0)
    # Exact cover: shrink each radius to what the samples only it covers need, then grow to leftovers.
    D = np.linalg.norm(surf[:, None] - centers[None], axis=-1)
    excess = D - radii  # > 0: sample outside that sphere
    need = excess.min(1) > 0
    if need.any():  # grow, per leftover sample, the sphere that needs the least growth
        j_best = excess[need].argmin(1)
        for j in np.unique(j_best):
            radii[j] = max(radii[j], D[need][j_best == j, j].max())
    for j in range(k):
        others = np.delete(np.arange(k), j)
        covered = (D[:, others] <= radii[others]).any(1) if len(others) else np.zeros(len(surf), bool)
        radii[j] = D[~covered, j].max() if (~covered).any() else 0.0
    keep = radii > 1e-6
    return centers[keep], radii[keep]


# Spheres per link: enough for a ~1-2 cm bulge on the arm links while keeping the model near 80 spheres
# (planning cost grows with spheres x obstacles, self-collision with spheres^2).
DEFAULT_BUDGET: dict[str, int] = {
    "panda_link0": 6,
    "panda_link1": 8,
    "panda_link2": 8,
    "panda_link3": 8,
    "panda_link4": 8,
    "panda_link5": 10,
    "panda_link6": 8,
    "panda_link7": 6,
    "panda_hand": 8,
    "panda_leftfinger": 3,
    "panda_rightfinger": 3,
}


def fit_panda_spheres(
    budget: dict[str, int] | None = None,
    safety: float = 0.001,
    seed: int = 0,
    urdf_path: str | None = None,
    out_path: str | None = None,
) -> dict:
    """Fit the sphere cover of every Panda link from its URDF collision geometry (meshes and boxes).

    Per link, `budget[link]` spheres are placed to minimize how far they bulge beyond the link's convex
    hull while covering all of its surface samples; `safety` is added to every radius for the surface between
    samples. Returns (and optionally writes as JSON) `{"links": {name: {"centers": [[x,y,z],...],
    "radii": [...]}}, "meta": {...}}` with centers in link frames.
    """
    budget = {**DEFAULT_BUDGET, **(budget or {})}
    if safety < 0 or any(v < 1 for v in budget.values()):
        raise ValueError("safety must be >= 0 and every budget >= 1")
    urdf_path = urdf_path or panda_urdf_path()
    geo = _link_collision_geometry(urdf_path)
    links, meta = {}, {}
    for name in LINK_NAMES:
        if name not in geo:
            continue
        mesh = _link_mesh(geo[name])
        c, r = _fit_link(mesh, budget[name], np.random.default_rng(seed))
        depth = -(
            c @ mesh.convex_hull.face_normals.T
            - (mesh.convex_hull.face_normals * mesh.convex_hull.triangles[:, 0]).sum(-1)
        ).max(1)
        slack = float((r - depth).max())
        r = r + safety
        links[name] = {"centers": np.round(c, 5).tolist(), "radii": np.round(r + 5e-6, 5).tolist()}
        meta[name] = {
            "hull_volume_m3": float(mesh.convex_hull.volume),
            "num_spheres": int(len(r)),
            "max_bulge_m": round(slack, 4),
        }
    result = {
        "links": links,
        "meta": {
            "urdf": "mani_skill/assets/robots/panda/" + os.path.basename(urdf_path),
            "method": "per-link sphere budget; centers/radii minimize protrusion beyond the convex hull "
            "subject to covering all surface samples (Adam + exact cover fix-up)",
            "safety_m": safety,
            "seed": seed,
            "per_link": meta,
        },
    }
    if out_path:
        with open(out_path, "w") as f:
            json.dump(result, f, indent=1)
    return result


@lru_cache(maxsize=2)
def _load_spheres(path: str) -> dict:
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"sphere model {path} missing; regenerate with `python -m topovla_ms.planning.collision`"
        )
    try:
        with open(path) as f:
            data = json.load(f)
        links = data["links"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"sphere model {path} is corrupt: {e}") from e
    return links


def _srdf_disabled_pairs(urdf_path: str) -> set[frozenset[str]]:
    srdf = os.path.splitext(urdf_path)[0] + ".srdf"
    if not os.path.isfile(srdf):
        raise FileNotFoundError(f"SRDF with disabled collision pairs not found next to the URDF: {srdf}")
    root = ET.parse(srdf).getroot()
    return {frozenset((e.get("link1"), e.get("link2"))) for e in root.findall("disable_collisions")}


class RobotSpheres:
    """The sphere cover of one Panda in its link frames, plus the self-collision sphere pairs."""

    def __init__(self, path: str = SPHERES_JSON, dtype: torch.dtype = torch.float32, urdf_path: str | None = None):
        links = _load_spheres(path)
        centers, radii, link_idx = [], [], []
        for li, name in enumerate(LINK_NAMES):
            if name not in links:
                continue
            c = np.asarray(links[name]["centers"], dtype=np.float64).reshape(-1, 3)
            r = np.asarray(links[name]["radii"], dtype=np.float64).reshape(-1)
            if len(c) != len(r) or not np.isfinite(c).all() or not (r > 0).all():
                raise ValueError(f"sphere model {path}: bad entry for {name}")
            centers.append(c)
            radii.append(r)
            link_idx += [li] * len(r)
        if not centers:
            raise ValueError(f"sphere model {path} has no spheres for the Panda links")
        self.dtype = dtype
        self.centers = torch.as_tensor(np.concatenate(centers), dtype=dtype)  # [S, 3] in link frames
        self.radii = torch.as_tensor(np.concatenate(radii), dtype=dtype)  # [S]
        self.link_index = torch.as_tensor(link_idx, dtype=torch.long)  # [S] into LINK_NAMES
        # Self-collision pairs: links the SRDF does not disable, same link excluded.
        disabled = _srdf_disabled_pairs(urdf_path or panda_urdf_path())
        names = [LINK_NAMES[i] for i in link_idx]
        ii, jj = np.triu_indices(len(names), k=1)
        keep = [
            a != b and frozenset((a, b)) not in disabled and "panda_hand_tcp" not in (a, b)
            for a, b in ((names[i], names[j]) for i, j in zip(ii, jj))
        ]
        keep = np.asarray(keep, dtype=bool)
        self.self_pairs = torch.as_tensor(np.stack([ii[keep], jj[keep]]), dtype=torch.long)  # [2, P]
        S = len(link_idx)
        self.self_mask = torch.zeros(S, S, dtype=torch.bool)  # upper-triangular pair mask for cdist
        self.self_mask[self.self_pairs[0], self.self_pairs[1]] = True
        self._radius_sum = self.radii[:, None] + self.radii[None]
        self._centers_h = torch.cat([self.centers, torch.ones(S, 1, dtype=dtype)], dim=1)  # [S, 4]

    def __len__(self) -> int:
        return int(self.radii.shape[0])

    def world_centers(self, link_poses: torch.Tensor) -> torch.Tensor:
        """`link_poses [..., L, 4, 4]` (from `PandaKinematics.forward`) -> sphere centers `[..., S, 3]`."""
        T = link_poses[..., self.link_index, :3, :]  # [..., S, 3, 4]
        return (T * self._centers_h[:, None, :]).sum(-1)

    def self_clearance(self, centers: torch.Tensor) -> torch.Tensor:
        """`centers [..., S, 3]` -> `[...]` smallest surface gap over the enabled self-collision pairs."""
        if not bool(self.self_mask.any()):
            return centers.new_full(centers.shape[:-2], math.inf)
        flat = centers.reshape(-1, *centers.shape[-2:])
        d = torch.cdist(flat, flat) - self._radius_sum
        return d[:, self.self_mask].amin(-1).reshape(centers.shape[:-2])

    def as_obstacles(
        self, kin: PandaKinematics, q: torch.Tensor, prefix: str = "robot", coarse: bool = True
    ) -> list[Primitive]:
        """Another arm frozen at `q [7]` as static obstacles (bimanual planning treats it as fixed).

        `coarse=True` gives one capsule per link enclosing that link's spheres (about 8x fewer
        primitives, still conservative); `False` gives every sphere."""
        c = self.world_centers(kin.forward(torch.as_tensor(q, dtype=kin.dtype).reshape(7)).link_poses).double()
        r = self.radii.double()
        out: list[Primitive] = []
        for li in self.link_index.unique().tolist():
            sel = self.link_index == li
            name = f"{prefix}/{LINK_NAMES[li]}"
            cl, rl = c[sel], r[sel]
            if not coarse or cl.shape[0] == 1:
                out += [Sphere(cl[i].tolist(), float(rl[i]), name) for i in range(cl.shape[0])]
                continue
            m = cl.mean(0)
            d = torch.linalg.svd(cl - m, full_matrices=False).Vh[0]
            t = (cl - m) @ d
            perp = (cl - m - t[:, None] * d).norm(dim=-1)
            out.append(Capsule((m + t.min() * d).tolist(), (m + t.max() * d).tolist(), float((perp + rl).max()), name))
        return out


# --------------------------------------------------------------------------------------------------
# The checker the planner uses
# --------------------------------------------------------------------------------------------------
@dataclass
class CollisionConfig:
    margin: float = 0.01  # m of clearance demanded between robot spheres and obstacles
    self_margin: float = 0.0  # m between non-adjacent links of the same arm
    self_collision: bool = True
    ignore_world_links: tuple[str, ...] = ("panda_link0",)  # the base sits on the floor / mount
    ignore_obstacles: tuple[str, ...] = ()  # obstacle names skipped (e.g. the object being held)
    edge_resolution: float = 0.04  # rad, max joint step between checked states along an edge


class CollisionChecker:
    """Batched `q -> collides?` for one arm against a `CollisionWorld` and itself."""

    def __init__(
        self,
        kin: PandaKinematics,
        world: CollisionWorld | None = None,
        spheres: RobotSpheres | None = None,
        config: CollisionConfig | None = None,
    ) -> None:
        self.kin = kin
        self.cfg = config or CollisionConfig()
        self.spheres = spheres or RobotSpheres(dtype=kin.dtype)
        w = world or CollisionWorld(dtype=kin.dtype)
        if self.cfg.ignore_obstacles:
            w = CollisionWorld([p for p in w.primitives if p.name not in self.cfg.ignore_obstacles], kin.dtype)
        self.world = w
        unknown = set(self.cfg.ignore_world_links) - set(LINK_NAMES)
        if unknown:
            raise ValueError(f"unknown link names in ignore_world_links: {sorted(unknown)}")
        ignore_idx = [LINK_NAMES.index(n) for n in self.cfg.ignore_world_links]
        self._world_mask = ~torch.isin(self.spheres.link_index, torch.tensor(ignore_idx, dtype=torch.long))

    def clearance(self, q: torch.Tensor, return_fk: bool = False):
        """`q [..., 7]` -> `[...]` smallest (sphere surface to obstacle/self) distance minus the margins;
        negative means collision. Self-collision clearance is included when enabled. With `return_fk`,
        also the `FKResult` computed on the way (the planner reuses it for TCP poses and Jacobians)."""
        fk = self.kin.forward(q)
        c = self.spheres.world_centers(fk.link_poses)  # [..., S, 3]
        r = self.spheres.radii
        out = torch.full(c.shape[:-2], math.inf, dtype=c.dtype)
        if len(self.world):
            cw, rw = c[..., self._world_mask, :], r[self._world_mask]
            out = (self.world.signed_distance(cw) - rw - self.cfg.margin).amin(-1)
        if self.cfg.self_collision:
            out = torch.minimum(out, self.spheres.self_clearance(c) - self.cfg.self_margin)
        return (out, fk) if return_fk else out

    def in_collision(self, q: torch.Tensor) -> torch.Tensor:
        """`q [..., 7]` -> bool `[...]` (joint-limit violations count as collisions)."""
        q = self.kin._check_q(q)
        return (self.clearance(q) < 0) | ~self.kin.within_limits(q)

    def edges_free(self, q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
        """Straight joint-space edges `q0 [N, 7] -> q1 [N, 7]` checked at `edge_resolution`; bool [N]."""
        q0, q1 = self.kin._check_q(q0).reshape(-1, 7), self.kin._check_q(q1).reshape(-1, 7)
        n = int(math.ceil(float((q1 - q0).abs().amax()) / self.cfg.edge_resolution)) if q0.shape[0] else 0
        n = max(n, 1)
        t = torch.linspace(0, 1, n + 1, dtype=q0.dtype)[1:]  # the start states are known to be free
        pts = q0[:, None] + t[None, :, None] * (q1 - q0)[:, None]
        return ~self.in_collision(pts).any(-1)

    def path_free(self, path: torch.Tensor) -> bool:
        """A whole waypoint path `[K, 7]` including its first state."""
        path = self.kin._check_q(path)
        if bool(self.in_collision(path[:1]).any()):
            return False
        return bool(self.edges_free(path[:-1], path[1:]).all()) if path.shape[0] > 1 else True


# --------------------------------------------------------------------------------------------------
# Verification in the simulator
# --------------------------------------------------------------------------------------------------
@dataclass
class SimVerification:
    ok: bool
    first_contact_index: int | None  # index into the path of the first state with a contact
    contacts: list[tuple[str, str, float]] = field(default_factory=list)  # (robot link, other body, separation)


def verify_path_in_sim(
    env,
    agent_index: int,
    path: torch.Tensor,
    penetration_tol: float = 1e-3,
    ignore_bodies: Sequence[str] = (),
    env_index: int = 0,
) -> SimVerification:
    """Teleport one arm along `path [K, 7]` in a CPU-simulated ManiSkill env and read PhysX contacts.

    After each teleport one physics step runs with the arm's velocities zeroed, so contacts are those of
    the teleported pose; the full env state is restored afterwards, so the check leaves no trace. A
    contact counts when a link of this arm touches any other body (the other arm included) not named in
    `ignore_bodies` with separation below `-penetration_tol`. Stops at the first offending state.
    """
    base = env.unwrapped
    if base.scene.gpu_sim_enabled:
        raise NotImplementedError("verify_path_in_sim reads CPU PhysX contacts; create the env with sim_backend='cpu'")
    agents = getattr(base.agent, "agents", [base.agent])
    if not 0 <= agent_index < len(agents):
        raise ValueError(f"agent_index {agent_index} out of range for {len(agents)} agents")
    robot = agents[agent_index].robot
    path = torch.as_tensor(path, dtype=torch.float32).reshape(-1, 7)
    if not torch.isfinite(path).all():
        raise ValueError("path contains NaN or inf")
    own = {id(c) for link in robot.get_links() for c in link._objs}
    ignore = set(ignore_bodies)
    state = base.get_state_dict()
    px = base.scene.px
    contacts: list[tuple[str, str, float]] = []
    first = None
    try:
        qfull = robot.get_qpos().clone()
        for k in range(path.shape[0]):
            qfull[env_index, :7] = path[k].to(qfull.device)
            robot.set_qpos(qfull)
            robot.set_qvel(torch.zeros_like(qfull))
            px.step()
            for c in px.get_contacts():
                mine = [id(b) in own for b in c.bodies]
                if mine[0] == mine[1]:  # not ours, or our own links touching (PhysX skips self-collision)
                    continue
                link, other = (c.bodies[0], c.bodies[1]) if mine[0] else (c.bodies[1], c.bodies[0])
                other_name = other.entity.name if other.entity is not None else ""
                if other_name in ignore or any(other_name.endswith("_" + n) for n in ignore):
                    continue
                sep = min((p.separation for p in c.points), default=0.0)
                if sep < -penetration_tol:
                    contacts.append((link.entity.name, other_name, float(sep)))
            if contacts:
                first = k
                break
    finally:
        base.set_state_dict(state)
    return SimVerification(ok=first is None, first_contact_index=first, contacts=contacts)


if __name__ == "__main__":  # regenerate the cached fit
    res = fit_panda_spheres(out_path=SPHERES_JSON)
    for n, m in res["meta"]["per_link"].items():
        print(f"{n:20s} spheres={m['num_spheres']:2d} max bulge={m['max_bulge_m'] * 1000:.1f} mm")
