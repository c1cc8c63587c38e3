"""Visual domain randomization of materials: per-episode colours and procedural image textures.

Why procedural textures: a sim-to-real policy should not key on flat colours, and no texture images ship
with the package (nor can they be downloaded here), so patterns are drawn from the episode's generator:
checkerboards, stripes at any angle, smooth value noise and wood-like grain, each blended between the
material's colour and a second random colour.

SAPIEN quirk this module is built around (checked on SAPIEN 3.0.3 with lavapipe): a material's texture can
be swapped at any time **only if the material had a texture before its first render**; a texture first
attached after that is ignored. And once a material has a texture its ``base_color`` no longer tints it.
So when texture DR is on, :func:`attach_solid_textures` gives every randomized material a texture at load
time, and every episode paints either a pattern or a solid texture of the drawn colour.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import sapien

TEXTURE_KINDS: tuple[str, ...] = ("checker", "stripes", "noise", "grain")


@dataclass
class MaterialGroup:
    """Materials that share one draw per episode (a rope's links, a box's body and handles).

    ``materials[e]`` lists env ``e``'s materials (one entry for all envs when the actor is shared);
    ``bases[e][k]`` is the colour material ``k`` had when registered, the centre of its jitter.
    ``free_color``: draw the colour uniformly (the table) instead of jittering around the base.
    """

    materials: list[list]
    bases: list[list[np.ndarray]]
    free_color: bool = False

    @classmethod
    def of(cls, per_env_materials: Sequence[Sequence], free_color: bool = False) -> MaterialGroup:
        mats = [list({id(m): m for m in ms}.values()) for ms in per_env_materials]  # dedupe shared materials
        bases = [[np.asarray(m.base_color, dtype=np.float32) for m in ms] for ms in mats]
        return cls(mats, bases, free_color)

    def for_env(self, env: int) -> list[tuple]:
        e = env if len(self.materials) > 1 else 0
        return list(zip(self.materials[e], self.bases[e]))


def pattern(rng: np.random.Generator, size: int, kind: str) -> np.ndarray:
    """A ``[size, size]`` float pattern in [0, 1] of the given kind, with randomized scale and angle."""
    if kind not in TEXTURE_KINDS:
        raise ValueError(f"unknown texture kind {kind!r}; known: {TEXTURE_KINDS}")
    yy, xx = (np.mgrid[0:size, 0:size].astype(np.float32) + 0.5) / size
    if kind == "checker":
        n = int(rng.integers(2, 9))
        return ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
    if kind == "stripes":
        theta, n = rng.uniform(0, np.pi), rng.uniform(3, 12)
        u = xx * np.cos(theta) + yy * np.sin(theta)
        return (0.5 + 0.5 * np.sin(2 * np.pi * n * u)).astype(np.float32)
    if kind == "noise":
        cells = int(rng.integers(3, 9))
        low = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
        return cv2.resize(low, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1)
    # grain: rings around an off-texture centre, warped by low-frequency noise
    cx, cy = rng.uniform(-1.0, 2.0, 2)
    warp = cv2.resize(rng.uniform(-1, 1, (4, 4)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    r = np.hypot(xx - cx, (yy - cy) * 0.3) * rng.uniform(8, 20) + 0.8 * warp
    return (0.5 + 0.5 * np.sin(2 * np.pi * r)).astype(np.float32)


def textured_rgba(
    rng: np.random.Generator, rgba: np.ndarray, size: int, kinds: Sequence[str], contrast: tuple[float, float]
) -> np.ndarray:
    """``[size, size, 4]`` uint8 image: ``rgba`` blended with a random second colour along a random pattern."""
    p = pattern(rng, size, kinds[int(rng.integers(len(kinds)))])
    other = rng.uniform(0, 1, 3).astype(np.float32)
    k = rng.uniform(*contrast)
    rgb = rgba[None, None, :3] * (1 - k * p[..., None]) + other[None, None] * (k * p[..., None])
    alpha = np.full(p.shape + (1,), rgba[3], dtype=np.float32)
    return (np.concatenate([rgb, alpha], -1).clip(0, 1) * 255).astype(np.uint8)


def solid_rgba(rgba: np.ndarray) -> np.ndarray:
    return np.broadcast_to((np.clip(rgba, 0, 1) * 255).astype(np.uint8), (2, 2, 4)).copy()


def to_texture(image: np.ndarray) -> sapien.render.RenderTexture2D:
    # srgb=False: texel values are read as linear, like base_color, so a solid texture looks as the colour
    return sapien.render.RenderTexture2D(np.ascontiguousarray(image), "R8G8B8A8Unorm", srgb=False)


def attach_solid_textures(groups: Sequence[MaterialGroup]) -> None:
    """Give every material a texture of its own colour, so later episodes may swap it (see module doc)."""
    for g in groups:
        for mats, bases in zip(g.materials, g.bases):
            for m, base in zip(mats, bases):
                m.base_color_texture = to_texture(solid_rgba(base))


def paint_group(group: MaterialGroup, env: int, rng: np.random.Generator, cfg) -> None:
    """Draw this episode's look of ``group`` in env ``env``: colour, roughness, metallic and (maybe) texture.

    ``cfg`` is a :class:`~topovla_ms.tasks.scene.DomainRandomizationConfig`. One colour offset and one
    texture decision per group, so a multi-material object keeps its internal contrast.
    """
    if group.free_color:
        offset, free = None, np.concatenate([rng.uniform(0.15, 0.95, 3), [1.0]]).astype(np.float32)
    else:
        offset, free = rng.uniform(-cfg.color_jitter, cfg.color_jitter, 3).astype(np.float32), None
    roughness = float(rng.uniform(*cfg.roughness_range))
    metallic = 0.0 if group.free_color else float(rng.uniform(*cfg.metallic_range))
    textured = cfg.texture_prob > 0 and rng.uniform() < cfg.texture_prob
    tex_seed = int(rng.integers(2**31))
    for mat, base in group.for_env(env):
        color = free.copy() if free is not None else base.copy()
        if offset is not None:
            color[:3] = np.clip(color[:3] + offset, 0, 1)
        mat.base_color = color.tolist()
        mat.roughness, mat.metallic = roughness, metallic
        if cfg.texture_prob > 0:  # materials carry textures (attach_solid_textures); base_color alone is ignored
            image = (
                textured_rgba(
                    np.random.default_rng(tex_seed), color, cfg.texture_size, cfg.texture_kinds, cfg.texture_contrast
                )
                if textured
                else solid_rgba(color)
            )
            mat.base_color_texture = to_texture(image)
