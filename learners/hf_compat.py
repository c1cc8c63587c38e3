"""The one place that deals with Hugging Face ``transformers`` 5.x on a torch without torchvision.

Why this module exists: our main environment pins torch 2.13 CPU, and PyPI's torchvision does not import
beside it, so ``transformers`` runs without torchvision. Three snags follow, all handled here:

1. ``Qwen3VLProcessor(...)`` / ``AutoProcessor.from_pretrained`` fail: ``ProcessorMixin`` looks the video
   processor class up in ``VIDEO_PROCESSOR_MAPPING``, a lazy placeholder without torchvision
   (``AttributeError: ... '_extra_content'``, or ``ImportError: Qwen2VLVideoProcessor requires the
   Torchvision library``). We never build the processor: :func:`load_image_processor` plus a tokenizer
   and :func:`expand_image_tokens` do what it does for still images (we have no videos).
2. Checkpoints name ``Qwen2VLImageProcessorFast`` (torchvision-backed). ``AutoImageProcessor`` falls back
   to the PIL backend when torchvision is absent; where even that fails we construct
   ``Qwen2VLImageProcessorPil`` from ``preprocessor_config.json`` ourselves. Both backends compute the
   same ``smart_resize`` + patchify, so a model trained with one runs with the other.
3. ``transformers`` / ``peft`` are optional: a missing one is an ImportError that says what to install.

Nothing else in the project imports ``transformers`` at module import time.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import torch

INSTALL_HINT = "pip install -e '.[qwen]'  (transformers>=5,<6, peft, accelerate)"
IMAGE_PROCESSOR_FILE = "preprocessor_config.json"


def require(*modules: str) -> None:
    """Import-check optional packages; raise one ImportError naming every missing one and the fix."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise ImportError(f"missing optional package(s) {', '.join(missing)}: {INSTALL_HINT}")
    if "transformers" in modules:
        import transformers

        major = int(transformers.__version__.split(".")[0])
        if major < 5:
            raise ImportError(
                f"transformers {transformers.__version__} is too old (Qwen3-VL needs >= 5): {INSTALL_HINT}"
            )


def _pil_image_processor_from_json(path: Path) -> Any:
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    f = path / IMAGE_PROCESSOR_FILE
    try:
        cfg = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt {f}: {e}") from e
    keep = {
        "size",
        "min_pixels",
        "max_pixels",
        "patch_size",
        "temporal_patch_size",
        "merge_size",
        "image_mean",
        "image_std",
        "do_resize",
        "do_rescale",
        "rescale_factor",
        "do_normalize",
        "do_convert_rgb",
        "resample",
    }
    return Qwen2VLImageProcessorPil(**{k: v for k, v in cfg.items() if k in keep})


def load_image_processor(path: str | Path, max_pixels: int | None = None, min_pixels: int | None = None) -> Any:
    """The Qwen2-VL-style image processor of a local model folder, capped at ``max_pixels``.

    Uses ``AutoImageProcessor`` (which picks the PIL backend without torchvision) and falls back to a
    PIL processor built from ``preprocessor_config.json`` when the auto class cannot be constructed.
    """
    require("transformers")
    path = Path(path)
    if not (path / IMAGE_PROCESSOR_FILE).is_file():
        raise FileNotFoundError(f"{path} has no {IMAGE_PROCESSOR_FILE}: not a Qwen-VL model folder")
    try:
        from transformers import AutoImageProcessor

        proc = AutoImageProcessor.from_pretrained(str(path), local_files_only=True)
    except (ImportError, AttributeError, ValueError, OSError):
        proc = _pil_image_processor_from_json(path)
    for attr in ("patch_size", "merge_size", "temporal_patch_size"):
        if not hasattr(proc, attr):
            raise ValueError(f"{path}/{IMAGE_PROCESSOR_FILE} is not a Qwen-VL image processor (no {attr})")
    set_pixel_bounds(proc, max_pixels=max_pixels, min_pixels=min_pixels)
    return proc


def set_pixel_bounds(proc: Any, max_pixels: int | None = None, min_pixels: int | None = None) -> None:
    """Cap (or floor) the pixel count the processor resizes to: it lives in ``size`` as
    ``longest_edge`` (max pixels) / ``shortest_edge`` (min pixels), a naming inherited from Qwen2-VL."""
    size = {k: v for k, v in dict(proc.size).items() if v is not None}  # SizeDict iterates non-None pairs
    if max_pixels is not None:
        size["longest_edge"] = int(max_pixels)
    if min_pixels is not None:
        size["shortest_edge"] = int(min_pixels)
    lo, hi = size.get("shortest_edge"), size.get("longest_edge")
    if lo is None or hi is None:
        raise ValueError(f"image processor size needs shortest_edge and longest_edge, got {size}")
    factor = proc.patch_size * proc.merge_size
    if hi < factor * factor:
        raise ValueError(f"max_pixels={hi} is below one merged patch ({factor}x{factor})")
    if lo > hi:
        size["shortest_edge"] = hi  # a checkpoint's floor above our cap: the cap wins
    from transformers.image_utils import SizeDict

    proc.size = SizeDict(**size)


def image_token_counts(image_grid_thw: torch.Tensor, merge_size: int) -> list[int]:
    """Number of ``<|image_pad|>`` tokens each image occupies in the language model's sequence."""
    return [int(n) for n in (image_grid_thw.prod(-1) // (merge_size**2)).tolist()]


def expand_image_tokens(text: str, image_token: str, counts: list[int]) -> str:
    """Replace each single image placeholder by as many copies as its image has merged patches (what
    ``Qwen3VLProcessor`` does for images)."""
    parts = text.split(image_token)
    if len(parts) - 1 != len(counts):
        raise ValueError(f"text has {len(parts) - 1} '{image_token}' placeholders for {len(counts)} images")
    out = [parts[0]]
    for n, rest in zip(counts, parts[1:]):
        out.append(image_token * n)
        out.append(rest)
    return "".join(out)


def load_tokenizer(path: str | Path) -> Any:
    """The tokenizer of a local model folder (no hub access); left padding for batched generation."""
    require("transformers")
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    tok.padding_side = "left"
    if tok.pad_token_id is None:
        tok.pad_token = tok.eos_token
    return tok


def resolve_dtype(name: str, device: torch.device | str) -> torch.dtype:
    """``auto``: bf16 on a CUDA device that supports it, else fp16 on CUDA, fp32 on CPU (fp16 matmuls on
    CPU are slow and fp16 LoRA training without a GradScaler underflows)."""
    device = torch.device(device)
    table = {
        "fp32": torch.float32,
        "float32": torch.float32,
        "fp16": torch.float16,
        "float16": torch.float16,
        "bf16": torch.bfloat16,
        "bfloat16": torch.bfloat16,
    }
    if name == "auto":
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.float32
    if name not in table:
        raise ValueError(f"unknown dtype {name!r}: use auto, fp32, fp16 or bf16")
    return table[name]


def load_lora_adapter(model: Any, adapter_dir: str | Path) -> Any:
    """A trainable peft adapter saved by `save_pretrained(adapter_only=True)` on top of `model`; an
    incomplete folder is a clear error rather than peft's KeyError deep inside."""
    from peft import PeftModel

    adapter_dir = Path(adapter_dir)
    if not (adapter_dir / "adapter_config.json").is_file():
        raise FileNotFoundError(f"{adapter_dir} has no adapter_config.json: incomplete adapter checkpoint")
    return PeftModel.from_pretrained(model, str(adapter_dir), is_trainable=True)
