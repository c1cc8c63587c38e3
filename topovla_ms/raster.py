"""Array and pixel helpers shared by the two prompt renderers (`topovla_ms.prompts`, `topovla_ms.peek`).

The bottom of the prompt layer: it imports neither renderer, so the dependency goes one way
(``raster`` <- ``prompts`` <- ``peek``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["SUBPIXEL_SHIFT", "SUBPIXEL", "as_tensor", "to_pixels", "fixed", "image_to_numpy", "like"]

SUBPIXEL_SHIFT = 4  # cv2 fixed-point bits: vertices are placed at 1/16 px, not snapped to the grid
SUBPIXEL = 1 << SUBPIXEL_SHIFT


def as_tensor(x: Any, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``x`` as a tensor (array-likes converted; anything else a TypeError naming ``name``), cast to ``dtype``."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be array-like, got {type(x).__name__}") from e
    if dtype is not None:
        t = t.to(dtype)
    return t


def to_pixels(xy: np.ndarray, height: int, width: int) -> np.ndarray:
    """Normalised image coordinates in [0, 1] -> pixel coordinates (pixel centres at integer + 0.5)."""
    return xy * np.array([width, height], dtype=np.float64) - 0.5


def fixed(points_px: np.ndarray) -> np.ndarray:
    """Pixel coordinates as cv2 fixed-point vertices ``[N, 1, 2]`` (``shift=SUBPIXEL_SHIFT``)."""
    return np.round(points_px * SUBPIXEL).astype(np.int32).reshape(-1, 1, 2)


def image_to_numpy(image: Any, name: str = "image", batched: bool = False) -> tuple[np.ndarray, torch.Tensor | None]:
    """uint8 ``[(B,) H, W, 3]`` numpy or torch -> (numpy view/copy, the torch tensor to mirror or None)."""
    is_torch = isinstance(image, torch.Tensor)
    arr = image.detach().cpu().numpy() if is_torch else np.asarray(image)
    nd = 4 if batched else 3
    if arr.ndim != nd or arr.shape[-1] != 3:
        want = "[B, H, W, 3]" if batched else "[H, W, 3]"
        raise ValueError(f"{name} must be uint8 {want}, got shape {tuple(arr.shape)}")
    if arr.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {arr.dtype}")
    return arr, (image if is_torch else None)


def like(arr: np.ndarray, ref: torch.Tensor | None) -> Any:
    """``arr`` back in the caller's type: numpy when ``ref`` is None, else a tensor on ``ref``'s device."""
    if ref is None:
        return arr
    return torch.from_numpy(np.ascontiguousarray(arr)).to(ref.device)
