"""Render detail of the robots: the Panda's full visual meshes, or a low-poly copy for the CPU render path.

On a CPU renderer (Mesa lavapipe) the scene camera's cost is geometry: ManiSkill's Panda visual meshes are
~135k triangles per arm, most of them smaller than a pixel at 128 px, and with two arms they were ~85 % of
a frame. ``render_detail="low"`` swaps in quadric-decimated copies of those meshes (built once by
:func:`build_low_poly_panda`, shipped in ``topovla_ms/assets/panda_low/``), with the same materials, the
same glTF node transforms and the same URDF visual origins, so the arms stand where they stood and keep
their colours. Only visual geometry changes: the URDF the low-poly agent loads is ManiSkill's own
``panda_v2.urdf`` with the visual file names rewritten, its collision meshes (and their cached convex
decompositions) and its SRDF are ManiSkill's files, so the physics is identical (tests/test_render_detail.py).

``"auto"`` (the tasks' default) resolves to ``"low"`` on the ``physx_cpu`` sim backend and ``"full"``
otherwise: it follows the recorded config, not the machine, so data collected and policies evaluated with
the same config see the same meshes. Pin it with ``env_kwargs.render_detail`` in the collect / evaluate
configs (docs/rendering.md).
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from functools import cache
from pathlib import Path

import numpy as np

__all__ = [
    "RENDER_DETAILS",
    "LOW_POLY_DIR",
    "LOW_POLY_RATIOS",
    "LOW_POLY_TOLERANCE",
    "resolve_render_detail",
    "panda_agent_cls",
    "build_low_poly_panda",
    "low_poly_urdf",
    "ground_width",
]

RENDER_DETAILS = ("auto", "full", "low")


def _asset_dir() -> Path:
    # installed, this module is topovla_ms/tasks/render_detail.py; in the repository tasks/ sits beside topovla_ms/
    here = Path(__file__).resolve().parent
    installed = here.parent / "assets" / "panda_low"
    return installed if installed.is_dir() else here.parent / "topovla_ms" / "assets" / "panda_low"


LOW_POLY_DIR = _asset_dir()
"""Where the shipped low-poly Panda visual meshes live (package data of ``topovla_ms``)."""
LOW_POLY_RATIOS = (0.04, 0.06, 0.09, 0.13, 0.2, 0.3, 0.5)
"""Fractions of a primitive's triangles :func:`build_low_poly_panda` tries, smallest first; it keeps the
first within ``LOW_POLY_TOLERANCE`` of the full surface (primitives below ``LOW_POLY_MIN_FACES`` stay whole)."""
LOW_POLY_TOLERANCE = (3e-3, 12e-3)
"""Allowed distance (m, sampled both ways) between a decimated primitive and the full one: 99th percentile
and maximum. A 128 px scene-camera pixel spans ~1 cm at the arms' distance (1.2-1.6 m): the surface moves
by well under a pixel almost everywhere and by about one pixel at worst (small ridges and bolts)."""
LOW_POLY_AGGRESSIVENESS = (7, 3)
"""``fast_simplification``'s ``agg`` values tried per ratio (7 is its default; 3 keeps some shapes better)."""
LOW_POLY_MIN_FACES = 200
CREASE_ANGLE_DEG = 35.0
"""Normals are smoothed across edges flatter than this and split at sharper ones (the full meshes' look)."""


def resolve_render_detail(render_detail: str, sim_backend: str) -> str:
    """``"full"`` or ``"low"`` for a requested detail and the env's resolved sim backend."""
    if render_detail not in RENDER_DETAILS:
        raise ValueError(f"render_detail must be one of {RENDER_DETAILS}, got {render_detail!r}")
    if render_detail == "auto":
        return "low" if sim_backend == "physx_cpu" else "full"
    return render_detail


def _maniskill_panda_dir() -> Path:
    from mani_skill import PACKAGE_ASSET_DIR

    return Path(PACKAGE_ASSET_DIR) / "robots" / "panda"


def _deviation(a, b, n: int = 60000) -> tuple[float, float]:
    """Sampled symmetric surface distance (m) between two meshes, ``(99th percentile, max)`` over 4k points
    of each to 60k points of the other (the sampling floor is well below a millimetre on a Panda part)."""
    import trimesh
    from scipy.spatial import cKDTree

    d = np.concatenate(
        [
            cKDTree(trimesh.sample.sample_surface(y, n, seed=1)[0]).query(
                trimesh.sample.sample_surface(x, 4000, seed=0)[0]
            )[0]
            for x, y in ((a, b), (b, a))
        ]
    )
    return float(np.quantile(d, 0.99)), float(d.max())


def build_low_poly_panda(
    out_dir: str | os.PathLike | None = None,
    ratios: tuple[float, ...] = LOW_POLY_RATIOS,
    tolerance: tuple[float, float] = LOW_POLY_TOLERANCE,
    min_faces: int = LOW_POLY_MIN_FACES,
    files: tuple[str, ...] | None = None,
) -> dict[str, tuple[int, int]]:
    """Decimate ManiSkill's Panda visual meshes (``franka_description/meshes/visual/*.glb``) into ``out_dir``.

    Per glTF primitive (one material each): weld the vertices by position first (the files store an
    unconnected triangle soup, three vertices per face, and a decimator run on that collapses every
    triangle on its own: scattered points), quadric-decimate with ``fast_simplification`` to the smallest
    of ``ratios`` (trying each ``LOW_POLY_AGGRESSIVENESS``) whose result stays within ``tolerance`` of the
    full surface, then recompute normals smooth
    within ``CREASE_ANGLE_DEG`` and split at sharper edges. The material object and the scene graph (node
    names and transforms) are kept, so the meshes sit in the same link frames. ``files`` limits it to some
    file names (e.g. ``("link0.glb",)``). Returns ``{file: (faces before, faces after)}``. The shipped
    meshes came from ``python -c "from topovla_ms.tasks.render_detail import build_low_poly_panda as b; print(b())"``.
    """
    import fast_simplification
    import trimesh

    out = Path(out_dir) if out_dir is not None else LOW_POLY_DIR
    out.mkdir(parents=True, exist_ok=True)
    src_dir = _maniskill_panda_dir() / "franka_description" / "meshes" / "visual"
    counts = {}
    for src in sorted(src_dir.glob("*.glb")):
        if files is not None and src.name not in files:
            continue
        scene = trimesh.load(src, force="scene", process=False)
        before = after = 0
        for name, geom in list(scene.geometry.items()):
            full = trimesh.Trimesh(geom.vertices, geom.faces, process=False)
            full.merge_vertices(merge_tex=True, merge_norm=True)
            before += len(geom.faces)
            mesh = full
            for ratio in ratios:
                target = max(min_faces, int(round(len(full.faces) * ratio)))
                if target >= len(full.faces):
                    mesh = full
                    break
                for agg in LOW_POLY_AGGRESSIVENESS:
                    v, f = fast_simplification.simplify(
                        np.asarray(full.vertices, dtype=np.float64),
                        np.asarray(full.faces, dtype=np.int64),
                        target_reduction=1.0 - target / len(full.faces),
                        agg=agg,
                    )
                    mesh = trimesh.Trimesh(v, f, process=True)
                    q99, dmax = _deviation(full, mesh)
                    if q99 <= tolerance[0] and dmax <= tolerance[1]:
                        break
                else:
                    continue
                break
            else:
                mesh = full
            mesh = trimesh.graph.smooth_shade(mesh, angle=np.radians(CREASE_ANGLE_DEG))
            mesh.visual = trimesh.visual.TextureVisuals(material=geom.visual.material)
            after += len(mesh.faces)
            scene.geometry[name] = mesh
        scene.export(out / src.name)
        counts[src.name] = (before, after)
    return counts


def _cache_dir() -> Path:
    root = os.environ.get("TOPOVLA_MS_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "topovla_ms"
    )
    return Path(root) / "render_detail"


@cache
def low_poly_urdf() -> str:
    """Path of a copy of ManiSkill's ``panda_v2.urdf`` whose visual meshes are the low-poly ones.

    Everything else is ManiSkill's: collision meshes by absolute path (the same files, so the same cached
    convex decompositions) and the SRDF copied beside it (the same collision filtering). Written once per
    content into a cache folder (``$TOPOVLA_MS_CACHE`` or ``~/.cache/topovla_ms``), atomically.
    """
    panda = _maniskill_panda_dir()
    low = LOW_POLY_DIR
    text = (panda / "panda_v2.urdf").read_text()
    missing = []

    def visual(m: re.Match) -> str:
        f = low / m.group(1)
        if not f.is_file():
            missing.append(str(f))
        return f'filename="{f}"'

    text = re.sub(r'filename="franka_description/meshes/visual/([^"]+)"', visual, text)
    text = re.sub(r'filename="(franka_description/[^"]+)"', lambda m: f'filename="{panda / m.group(1)}"', text)
    if missing:
        raise FileNotFoundError(f"low-poly Panda meshes missing (run build_low_poly_panda()): {missing}")
    srdf = (panda / "panda_v2.srdf").read_text()
    key = hashlib.sha1((text + srdf).encode()).hexdigest()[:12]
    out = _cache_dir() / key
    urdf = out / "panda_v2_low.urdf"
    if not urdf.is_file():
        out.mkdir(parents=True, exist_ok=True)
        for name, content in (("panda_v2_low.srdf", srdf), ("panda_v2_low.urdf", text)):  # urdf last: marks done
            fd, tmp = tempfile.mkstemp(dir=out, suffix=".tmp")
            with os.fdopen(fd, "w") as f:
                f.write(content)
            os.replace(tmp, out / name)
    return str(urdf)


@cache
def panda_agent_cls(detail: str):
    """ManiSkill's ``Panda`` (``"full"``) or a subclass of it loading :func:`low_poly_urdf` (``"low"``).

    The subclass keeps ``uid = "panda"``, the controllers, keyframes and kinematics; it is not registered,
    so ``"panda"`` everywhere else still means ManiSkill's own agent.
    """
    from mani_skill.agents.robots.panda.panda import Panda

    if detail == "full":
        return Panda
    if detail != "low":
        raise ValueError(f"detail must be 'full' or 'low', got {detail!r}")
    return type("PandaLowPoly", (Panda,), {"urdf_path": low_poly_urdf(), "__module__": __name__})


def ground_width(detail: str) -> int:
    """Side (m) of ManiSkill's checkered floor mesh: its default 100 m (20k triangles, ~10 % of a low-poly
    frame) or 30 m on the low path. The grid texture's phase does not depend on the width and the
    cameras see the floor out to ~7 m, so the pixels are the same; the collision plane is infinite either way."""
    return 100 if detail == "full" else 30
