"""Qwen3-VL as the paper's VLM: LoRA fine-tuning and the two deployment calls f_hv and f_way.

One model answers two chat-formatted questions about the scene image (Sec. V-C):

* the h^v call: ``(o_t, instruction) -> "<hv>k</hv>"``;
* the waypoint call: ``(o_t, instruction, h^v, h*) -> "<wp>(x,y),...</wp>"`` (``"<wp></wp>"`` = no prompt),

in the text formats of :mod:`topovla_ms.prompts`, whose never-raising parsers turn any malformed generation
into "no prompt" instead of a crash. Fine-tuning follows the paper: LoRA rank 8 / alpha 16 on the language
model's linear layers, vision tower frozen, images capped at 262,144 pixels, 4,096-token examples.

Why the processing is done here and not by ``Qwen3VLProcessor``: see :mod:`topovla_ms.learners.hf_compat`
(without torchvision the processor cannot be built). We apply the tokenizer's own chat template, expand the
image placeholder to the image's merged-patch count, and mark image tokens in ``mm_token_type_ids`` for
M-RoPE, which is exactly what the processor does for still images.

Sequences are *left*-padded for training as well as generation: the supervised answer then sits at the
tail of every row, so the LM head runs only on the last ``max answer length + 1`` positions
(``logits_to_keep``) instead of on the ~300 image and prompt tokens (151k-way logits are the largest
activation of the model).

Checkpoint layout (``save_pretrained``), readable by ``learners.checkpoint.resolve_checkpoint``::

    config.json    config.to_dict(QwenVLMConfig), with "type": "qwen3_vl"
    adapter/       peft LoRA weights + tokenizer + preprocessor_config.json      (save_pretrained(dir))
    model/         the merged model, a self-contained HF Qwen3-VL folder          (adapter_only=False)

An adapter checkpoint needs its base model (``model_path``) at load time; a full one does not.
``QwenVLM.from_pretrained`` also accepts a plain HF Qwen3-VL folder (a fresh LoRA is attached).
"""

from __future__ import annotations

import copy
import json
import logging
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from topovla_ms import prompts
from topovla_ms.config import build, to_dict
from topovla_ms.learners import hf_compat
from topovla_ms.learners.vlm.configuration_qwen import QwenVLMConfig

log = logging.getLogger(__name__)

MODEL_TYPE = "qwen3_vl"  # our checkpoint "type" (the factory name) and the HF config's model_type
CONFIG_FILE = "config.json"
ADAPTER_DIR = "adapter"
FULL_DIR = "model"
IM_START, IM_END = "<|im_start|>", "<|im_end|>"
VISION_START, VISION_END, IMAGE_PAD = "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"
IGNORE_INDEX = -100

# ---------------------------------------------------------------------------------------------------------
# Question texts of the two calls live in topovla_ms.prompts (one source of truth, shared with the
# LLaMA-Factory export so training and deployment prompts cannot drift); re-exported here for callers.

hv_question = prompts.hv_question
waypoint_question = prompts.waypoint_question


def questions() -> tuple[Any, Any]:
    """The (h^v, waypoint) question functions of :mod:`topovla_ms.prompts`."""
    return prompts.hv_question, prompts.waypoint_question


def chatml(question: str) -> str:
    """Qwen's ChatML for one user turn of (image, text) and the assistant's opening, as Qwen3-VL-Instruct's
    chat template renders it; used when a tokenizer carries no template."""
    return f"{IM_START}user\n{VISION_START}{IMAGE_PAD}{VISION_END}{question}{IM_END}\n{IM_START}assistant\n"


# ---------------------------------------------------------------------------------------------------------


@dataclass
class Example:
    """One supervised (or query) example: which image of the batch, the question, the target text."""

    image: int
    question: str
    answer: str | None = None
    call: str = "hv"


def _as_uint8_images(rgb: Any) -> list[np.ndarray]:
    if isinstance(rgb, torch.Tensor):
        rgb = rgb.detach().cpu().numpy()
    arr = np.asarray(rgb)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"rgb must be [B, H, W, 3], got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8, got {arr.dtype}")
    if arr.shape[0] == 0:
        raise ValueError("empty batch")
    return [arr[i] for i in range(arr.shape[0])]


def _as_long(x: Any, n: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.dtype.is_floating_point:
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} contains NaN or inf")
        if not torch.equal(t, t.round()):
            raise ValueError(f"{name} must hold integers, got {t.tolist()}")
    t = t.long().reshape(-1)
    if t.numel() != n:
        raise ValueError(f"{name} must have {n} entries, got {t.numel()}")
    return t


def _strings(x: Any, n: int, name: str) -> list[str]:
    if hasattr(x, "tolist") and not isinstance(x, str):
        x = x.tolist()
    if isinstance(x, str) or not isinstance(x, Sequence) or len(x) != n or not all(isinstance(s, str) for s in x):
        raise ValueError(f"{name} must be {n} strings, got {x!r:.200}")
    return list(x)


class QwenVLM(nn.Module):
    """Qwen3-VL + LoRA implementing :class:`topovla_ms.policies.VLMPolicy` and the shared training loop's
    model protocol (``forward(batch) -> dict(loss=...)``, ``save_pretrained``, ``load_pretrained_weights``).

    ``QwenVLM(config)`` loads the base model at ``config.model_path`` and attaches a fresh LoRA;
    :meth:`from_pretrained` also reads our checkpoints.
    """

    def __init__(
        self,
        config: QwenVLMConfig,
        device: str | torch.device = "cpu",
        *,
        adapter_dir: str | Path | None = None,
        processor_dir: str | Path | None = None,
    ) -> None:
        super().__init__()
        hf_compat.require("transformers", "peft")
        from transformers import Qwen3VLForConditionalGeneration

        if not config.model_path:
            raise ValueError("QwenVLMConfig.model_path is empty: point it at a local Qwen3-VL folder")
        base = Path(config.model_path)
        _check_hf_folder(base, what="base model")
        dtype = hf_compat.resolve_dtype(config.dtype, device)
        model = Qwen3VLForConditionalGeneration.from_pretrained(str(base), dtype=dtype, local_files_only=True)
        model.to(device)
        if adapter_dir is not None:
            model = hf_compat.load_lora_adapter(model, adapter_dir)
        else:
            model = _attach_lora(model, config)
        _freeze(model, config)
        proc_dir = Path(processor_dir) if processor_dir is not None else base
        self.model = model  # a peft PeftModel around Qwen3VLForConditionalGeneration
        self.tokenizer = hf_compat.load_tokenizer(proc_dir)
        self.image_processor = hf_compat.load_image_processor(
            proc_dir, max_pixels=config.max_pixels, min_pixels=config.min_pixels
        )
        self.config = config
        vocab = self.tokenizer.get_vocab()
        missing = [t for t in (IM_START, IM_END, IMAGE_PAD) if t not in vocab]
        if missing:
            raise ValueError(f"tokenizer in {proc_dir} lacks Qwen's chat tokens {missing}")
        self.im_end_id, self.image_token_id = int(vocab[IM_END]), int(vocab[IMAGE_PAD])
        if int(self.base_model.config.image_token_id) != self.image_token_id:
            raise ValueError(
                f"model config image_token_id={self.base_model.config.image_token_id} but the tokenizer's "
                f"{IMAGE_PAD} is {self.image_token_id}: tokenizer and model come from different checkpoints"
            )
        pad = self.tokenizer.pad_token_id
        self.pad_id = int(pad if pad is not None else self.im_end_id)
        self.parse_failures = {"hv": 0, "waypoints": 0}  # malformed generations since construction
        self.last_generations: list[str] = []

    # ----------------------------------------------------------------------------------------- loading
    @property
    def base_model(self) -> nn.Module:
        """The underlying ``Qwen3VLForConditionalGeneration`` (LoRA layers inside)."""
        return self.model.get_base_model()

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        config: QwenVLMConfig | None = None,
        device: str | torch.device = "cpu",
        base_model_path: str | Path | None = None,
        **overrides: Any,
    ) -> QwenVLM:
        """A base Qwen3-VL folder (a fresh LoRA is attached) or one of our checkpoints / run folders
        (adapter or full). ``overrides`` replace config fields; ``base_model_path`` relocates an
        adapter checkpoint's base model."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"Qwen3-VL path does not exist: {path}")
        ckpt, saved = _read_our_config(path)
        if saved is None:  # a plain HF model folder
            cfg = _replace(config or QwenVLMConfig(), overrides, model_path=str(path))
            return cls(cfg, device)
        cfg = config or build(QwenVLMConfig, saved)
        if (ckpt / ADAPTER_DIR).is_dir():
            base = Path(base_model_path) if base_model_path else Path(saved["model_path"])
            cfg = _replace(cfg, overrides, model_path=str(base))
            return cls(cfg, device, adapter_dir=ckpt / ADAPTER_DIR, processor_dir=ckpt / ADAPTER_DIR)
        if (ckpt / FULL_DIR).is_dir():
            cfg = _replace(cfg, overrides, model_path=str(ckpt / FULL_DIR))
            return cls(cfg, device)
        raise FileNotFoundError(f"checkpoint {ckpt} holds neither {ADAPTER_DIR}/ nor {FULL_DIR}/")

    def save_pretrained(self, path: str | Path, adapter_only: bool = True) -> Path:
        """Write a checkpoint: the LoRA adapter only (small; needs the base model to load) or the merged
        full model (a self-contained HF folder under ``model/``, usable by any Qwen3-VL runtime)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for stale in (ADAPTER_DIR, FULL_DIR):
            shutil.rmtree(path / stale, ignore_errors=True)
        if adapter_only:
            out = path / ADAPTER_DIR
            self.model.save_pretrained(str(out))
        else:
            out = path / FULL_DIR
            merged = copy.deepcopy(self.model).merge_and_unload()  # our own LoRA layers stay trainable
            merged.save_pretrained(str(out))
            del merged
        self.tokenizer.save_pretrained(str(out))
        self.image_processor.save_pretrained(str(out))
        tmp = path / (CONFIG_FILE + ".tmp")
        tmp.write_text(json.dumps(to_dict(self.config), indent=1))
        tmp.replace(path / CONFIG_FILE)
        return path

    def load_pretrained_weights(self, path: str | Path) -> None:
        """Load an adapter checkpoint's LoRA weights into this model (the training loop's resume and
        ``init_from``); a LoRA of another shape is a clear error."""
        from peft import set_peft_model_state_dict
        from safetensors.torch import load_file

        ckpt, saved = _read_our_config(Path(path))
        if saved is None:
            raise ValueError(f"{path} is not a {MODEL_TYPE} checkpoint")
        f = ckpt / ADAPTER_DIR / "adapter_model.safetensors"
        if not f.is_file():
            if (ckpt / FULL_DIR).is_dir():
                raise ValueError(f"{ckpt} is a merged full checkpoint: start from it with QwenVLM.from_pretrained")
            raise FileNotFoundError(f"{f} is missing")
        state = load_file(str(f))
        own = {k for k in self.model.state_dict() if "lora_" in k}
        result = set_peft_model_state_dict(self.model, state)
        unexpected = list(getattr(result, "unexpected_keys", []) or [])
        missing = [k for k in getattr(result, "missing_keys", []) or [] if k in own]
        if unexpected or missing:
            raise ValueError(
                f"adapter {f} does not fit this model: {len(missing)} missing, {len(unexpected)} "
                f"unexpected LoRA tensors (e.g. {(missing + unexpected)[:3]})"
            )

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    # ----------------------------------------------------------------------------------------- encoding
    def prompt_text(self, question: str) -> str:
        """Chat-formatted prompt of one (image, question) user turn, ready for the assistant's answer."""
        if getattr(self.tokenizer, "chat_template", None):
            messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": question}]}]
            return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return chatml(question)

    def encode(self, images: list[np.ndarray], examples: Sequence[Example]) -> dict[str, torch.Tensor]:
        """Tokenize examples (left-padded) with their images -> model inputs; ``labels`` when every example
        has an answer (prompt and padding masked with -100, the answer and its ``<|im_end|>`` supervised)."""
        if not examples:
            raise ValueError("no examples to encode")
        used = [images[e.image] for e in examples]
        vis = self.image_processor(images=used, return_tensors="pt")
        counts = hf_compat.image_token_counts(vis["image_grid_thw"], self.image_processor.merge_size)
        rows, answer_lens = [], []
        for e, n in zip(examples, counts):
            prompt = hf_compat.expand_image_tokens(self.prompt_text(e.question), IMAGE_PAD, [n])
            ids = self.tokenizer(prompt, add_special_tokens=False)["input_ids"]
            ans: list[int] = []
            if e.answer is not None:
                ans = self.tokenizer(e.answer, add_special_tokens=False)["input_ids"] + [self.im_end_id]
            if len(ids) + len(ans) > self.config.cutoff_len:
                raise ValueError(
                    f"example of {len(ids) + len(ans)} tokens ({n} image tokens) exceeds cutoff_len="
                    f"{self.config.cutoff_len}: lower max_pixels or raise cutoff_len"
                )
            rows.append(ids + ans)
            answer_lens.append(len(ans))
        width = max(len(r) for r in rows)
        input_ids = torch.full((len(rows), width), self.pad_id, dtype=torch.long)
        attention = torch.zeros((len(rows), width), dtype=torch.long)
        labels = torch.full((len(rows), width), IGNORE_INDEX, dtype=torch.long)
        for i, (r, a) in enumerate(zip(rows, answer_lens)):
            input_ids[i, width - len(r) :] = torch.tensor(r)
            attention[i, width - len(r) :] = 1
            if a:
                labels[i, width - a :] = torch.tensor(r[-a:])
        out = {
            "input_ids": input_ids,
            "attention_mask": attention,
            "mm_token_type_ids": (input_ids == self.image_token_id).int(),
            "pixel_values": vis["pixel_values"],
            "image_grid_thw": vis["image_grid_thw"],
        }
        if all(e.answer is not None for e in examples):
            out["labels"] = labels
            out["answer_lens"] = torch.tensor(answer_lens)
        return out

    def examples_from_batch(self, batch: Mapping[str, Any]) -> tuple[list[np.ndarray], list[Example]]:
        """A training batch (docs/CONTRACTS.md "Training batches") -> one example per frame and call."""
        if "rgb" not in batch:
            raise KeyError("batch needs 'rgb' (uint8 [B, H, W, 3])")
        images = _as_uint8_images(batch["rgb"])
        n = len(images)
        instructions = self._instructions(batch, n)
        need = {"hv"} | ({"h_star", "waypoints", "waypoints_len"} if "waypoints" in self.config.calls else set())
        missing = sorted(k for k in need if k not in batch)
        if missing:
            raise KeyError(f"batch lacks {missing} needed for calls {self.config.calls}")
        hv = _as_long(batch["hv"], n, "hv")
        examples: list[Example] = []
        if "hv" in self.config.calls:
            # frames whose h^v is ill-defined (a loop passing too close to the obstacle) teach no h^v answer
            valid = (
                torch.as_tensor(batch["hv_valid"]).bool().reshape(-1)
                if "hv_valid" in batch
                else torch.ones(n, dtype=torch.bool)
            )
            if valid.numel() != n:
                raise ValueError(f"hv_valid must have {n} entries, got {valid.numel()}")
            hv_q = questions()[0]
            examples += [
                Example(i, hv_q(instructions[i]), prompts.format_hv(int(hv[i])), "hv") for i in range(n) if valid[i]
            ]
        if "waypoints" in self.config.calls:
            h_star = _as_long(batch["h_star"], n, "h_star")
            wps = torch.as_tensor(batch["waypoints"])
            lens = _as_long(batch["waypoints_len"], n, "waypoints_len")
            if wps.ndim != 3 or wps.shape[0] != n or wps.shape[-1] != 2:
                raise ValueError(f"waypoints must be [B, P, 2], got {tuple(wps.shape)}")
            if (lens < 0).any() or (lens > wps.shape[1]).any():
                raise ValueError(f"waypoints_len must be in [0, {wps.shape[1]}], got {lens.tolist()}")
            for i in range(n):
                text = prompts.format_waypoints(wps[i, : int(lens[i])].float())
                examples.append(
                    Example(i, questions()[1](instructions[i], int(hv[i]), int(h_star[i])), text, "waypoints")
                )
        return images, examples

    def _instructions(self, batch: Mapping[str, Any], n: int) -> list[str]:
        if "instruction" in batch:
            return _strings(batch["instruction"], n, "instruction")
        if "task_index" in batch and self.config.instructions:
            idx = _as_long(batch["task_index"], n, "task_index")
            if (idx < 0).any() or (idx >= len(self.config.instructions)).any():
                raise ValueError(
                    f"task_index {idx.tolist()} outside the {len(self.config.instructions)} known instructions"
                )
            return [self.config.instructions[int(i)] for i in idx]
        raise KeyError("batch needs 'instruction' strings, or 'task_index' with config.instructions set")

    # ----------------------------------------------------------------------------------------- training
    def forward(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Token-mean cross-entropy over the answers of every example the batch yields; per-call losses
        (detached) for logging."""
        images, examples = self.examples_from_batch(batch)
        if not examples:  # e.g. an h^v-only model and a batch of ill-defined labels: a zero step, not a crash
            zero = sum(p.sum() for p in self.trainable_parameters()) * 0.0
            return {"loss": zero}
        enc = self.encode(images, examples)
        return self.loss_on(enc, [e.call for e in examples])

    def loss_on(self, enc: Mapping[str, torch.Tensor], calls: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        dev = self.device
        labels = enc["labels"].to(dev)
        keep = int(enc["answer_lens"].max()) + 1  # logits only where the answer is predicted (left padding)
        keep = min(keep, labels.shape[1])
        inputs = {k: v.to(dev) for k, v in enc.items() if k not in ("labels", "answer_lens")}
        inputs["pixel_values"] = inputs["pixel_values"].to(next(self.base_model.model.visual.parameters()).dtype)
        out = self.model(**inputs, logits_to_keep=keep, use_cache=False)
        logits = out.logits[:, :-1].float()  # position t predicts token t+1
        target = labels[:, labels.shape[1] - keep + 1 :]
        tok_loss = nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), target.reshape(-1), ignore_index=IGNORE_INDEX, reduction="none"
        ).view(target.shape)
        mask = target != IGNORE_INDEX
        loss = (tok_loss * mask).sum() / mask.sum().clamp(min=1)
        result = {"loss": loss}
        if calls is not None:
            for call in set(calls):
                rows = torch.tensor([c == call for c in calls], device=dev)
                m = mask & rows[:, None]
                result[f"loss_{call}"] = ((tok_loss * m).sum() / m.sum().clamp(min=1)).detach()
        return result

    # ----------------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def generate_text(self, rgb: Any, questions: Sequence[str], max_new_tokens: int) -> list[str]:
        """Greedy answers (special tokens stripped) to one question per image."""
        from transformers import GenerationConfig

        images = _as_uint8_images(rgb)
        questions = _strings(list(questions), len(images), "questions")
        enc = self.encode(images, [Example(i, q) for i, q in enumerate(questions)])
        dev = self.device
        inputs = {k: v.to(dev) for k, v in enc.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(next(self.base_model.model.visual.parameters()).dtype)
        gen = GenerationConfig(
            max_new_tokens=int(max_new_tokens), do_sample=False, eos_token_id=self.im_end_id, pad_token_id=self.pad_id
        )
        was_training = self.model.training
        self.model.eval()
        try:
            out = self.model.generate(**inputs, generation_config=gen)
        finally:
            self.model.train(was_training)
        new = out[:, inputs["input_ids"].shape[1] :]
        texts = self.tokenizer.batch_decode(new, skip_special_tokens=True)
        self.last_generations = list(texts)
        return texts

    def predict_hv(self, rgb: torch.Tensor, instruction: Sequence[str]) -> torch.Tensor:
        """f_hv(o): LongTensor [B]; an unparsable answer gives ``config.hv_fallback`` (and is counted)."""
        n = len(_as_uint8_images(rgb))
        instruction = _strings(instruction, n, "instruction")
        texts = self.generate_text(rgb, [questions()[0](s) for s in instruction], self.config.max_new_tokens_hv)
        out, bad = [], []
        for t in texts:
            v, reason = prompts.parse_hv(t, max_abs=self.config.hv_max_abs)
            if v is None:
                bad.append((t, reason))
                v = self.config.hv_fallback
            out.append(v)
        self._note_failures("hv", bad, len(texts), f"using h^v = {self.config.hv_fallback}")
        return torch.tensor(out, dtype=torch.long)

    def _note_failures(self, call: str, bad: list[tuple[str, str | None]], n: int, consequence: str) -> None:
        """Count malformed generations; one log line per call, not per sample."""
        if bad:
            self.parse_failures[call] += len(bad)
            t, reason = bad[0]
            log.warning(
                "%d/%d %s generations malformed (%s): %s; first: %r", len(bad), n, call, reason, consequence, t[:60]
            )

    def predict_waypoints(
        self, rgb: torch.Tensor, instruction: Sequence[str], hv: torch.Tensor, h_star: torch.Tensor
    ) -> list[torch.Tensor]:
        """f_way(o, l, h^v, h*): B tensors [P_i, 2] normalized; a malformed answer is an empty prompt."""
        n = len(_as_uint8_images(rgb))
        instruction = _strings(instruction, n, "instruction")
        hv, h_star = _as_long(hv, n, "hv"), _as_long(h_star, n, "h_star")
        wp_q = questions()[1]
        qs = [wp_q(instruction[i], int(hv[i]), int(h_star[i])) for i in range(n)]
        texts = self.generate_text(rgb, qs, self.config.max_new_tokens_waypoints)
        out, bad = [], []
        for t in texts:
            wp, reason = prompts.parse_waypoints(t, max_points=self.config.max_points)
            if reason is not None:
                bad.append((t, reason))
            out.append(wp)
        self._note_failures("waypoints", bad, len(texts), "no prompt drawn")
        return out


# ---------------------------------------------------------------------------------------------------------
# helpers


def _read_our_config(path: Path) -> tuple[Path, dict[str, Any] | None]:
    """(checkpoint folder, our config) for one of our checkpoints or run folders; (path, None) for a
    plain HF model folder."""
    from topovla_ms.learners.checkpoint import resolve_checkpoint

    try:
        ckpt = resolve_checkpoint(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path} is neither a Qwen3-VL model folder nor a checkpoint: {e}") from e
    f = ckpt / CONFIG_FILE
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt {f}: {e}") from e
    if not isinstance(d, dict):
        raise ValueError(f"corrupt {f}: not a JSON object")
    if d.get("type") == MODEL_TYPE:
        return ckpt, d
    if "type" in d:
        raise ValueError(f"{f} is a {d['type']!r} checkpoint, not {MODEL_TYPE!r}")
    return ckpt, None


def _check_hf_folder(path: Path, what: str) -> None:
    f = path / CONFIG_FILE
    if not f.is_file():
        raise FileNotFoundError(f"{what} folder {path} has no {CONFIG_FILE} (set model_path / base_model_path)")
    try:
        mt = json.loads(f.read_text()).get("model_type")
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt {f}: {e}") from e
    if mt != MODEL_TYPE:
        raise ValueError(f"{path} holds a {mt!r} model; this adapter needs a {MODEL_TYPE!r} (Qwen3-VL) checkpoint")


def _replace(cfg: QwenVLMConfig, overrides: Mapping[str, Any], **fixed: Any) -> QwenVLMConfig:
    d = to_dict(cfg)
    d.update(overrides)
    d.update(fixed)
    return build(QwenVLMConfig, d)


def _attach_lora(model: nn.Module, cfg: QwenVLMConfig) -> nn.Module:
    from peft import LoraConfig, get_peft_model

    # A regex over full module names, so only the language model's projections get adapters (the vision
    # tower has its own q/k/v-like linears named qkv/proj, and must stay frozen).
    target = r".*language_model.*\.(" + "|".join(cfg.lora_target_modules) + r")$"
    lora = LoraConfig(
        r=cfg.lora_r,
        lora_alpha=cfg.lora_alpha,
        lora_dropout=cfg.lora_dropout,
        target_modules=target,
        bias="none",
        task_type="CAUSAL_LM",
    )
    return get_peft_model(model, lora)


def _freeze(model: nn.Module, cfg: QwenVLMConfig) -> None:
    """Only LoRA weights train; the vision tower (and merger) is frozen as in the paper."""
    for name, p in model.named_parameters():
        p.requires_grad = "lora_" in name and not (cfg.freeze_vision and ".visual." in name)


# ---------------------------------------------------------------------------------------------------------
# A tiny random-weight Qwen3-VL built in code: offline tests, benchmarks and smoke runs without downloads.

TINY_SPECIAL_TOKENS = ("<|endoftext|>", IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, "<|video_pad|>")
TINY_CHAT_TEMPLATE = (
    "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' }}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}{% for c in message['content'] %}"
    "{% if c['type'] == 'image' %}{{ '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}{{ '<|im_end|>\n' }}"
    "{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)


def build_tiny_tokenizer(chat_template: bool = True) -> Any:
    """A byte-level ``Qwen2Tokenizer`` (256 byte tokens, no merges) with Qwen's chat special tokens."""
    hf_compat.require("transformers")
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers import Qwen2Tokenizer

    vocab = {c: i for i, c in enumerate(sorted(ByteLevel.alphabet(), key=ord))}
    tok = Qwen2Tokenizer(
        vocab=vocab,
        merges=[],
        eos_token=IM_END,
        pad_token="<|endoftext|>",
        additional_special_tokens=list(TINY_SPECIAL_TOKENS[1:]),
    )
    if chat_template:
        tok.chat_template = TINY_CHAT_TEMPLATE
    return tok


def build_tiny_qwen3vl(
    out_dir: str | Path,
    seed: int = 0,
    hidden_size: int = 64,
    num_layers: int = 2,
    vision_depth: int = 2,
    chat_template: bool = True,
) -> Path:
    """Write a random-weight Qwen3-VL folder (config, weights, tokenizer, preprocessor) to ``out_dir``.

    Shapes follow Qwen3-VL (patch 16, merge 2, M-RoPE, deepstack) at toy width: text hidden 64 with
    head_dim 16 so that ``mrope_section`` sums to head_dim / 2, two layers, vision depth 2.
    """
    hf_compat.require("transformers")
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = build_tiny_tokenizer(chat_template=chat_template)
    sid = dict(zip(TINY_SPECIAL_TOKENS, tok.convert_tokens_to_ids(list(TINY_SPECIAL_TOKENS))))
    head_dim = 16
    cfg = Qwen3VLConfig(
        text_config=dict(
            vocab_size=len(tok),
            hidden_size=hidden_size,
            intermediate_size=2 * hidden_size,
            num_hidden_layers=num_layers,
            num_attention_heads=hidden_size // head_dim,
            num_key_value_heads=max(1, hidden_size // head_dim // 2),
            head_dim=head_dim,
            rope_parameters=dict(
                rope_type="default", rope_theta=10000.0, mrope_section=[4, 2, 2], mrope_interleaved=True
            ),
            max_position_embeddings=4096,
            pad_token_id=sid["<|endoftext|>"],
        ),
        vision_config=dict(
            depth=vision_depth,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            patch_size=16,
            spatial_merge_size=2,
            temporal_patch_size=2,
            out_hidden_size=hidden_size,
            num_position_embeddings=256,
            deepstack_visual_indexes=[vision_depth - 1],
        ),
        image_token_id=sid[IMAGE_PAD],
        video_token_id=sid["<|video_pad|>"],
        vision_start_token_id=sid[VISION_START],
        vision_end_token_id=sid[VISION_END],
        eos_token_id=sid[IM_END],
        pad_token_id=sid["<|endoftext|>"],
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3VLForConditionalGeneration(cfg)
    model.save_pretrained(str(out))
    tok.save_pretrained(str(out))
    Qwen2VLImageProcessorPil(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        min_pixels=32 * 32,
        max_pixels=262_144,
        image_mean=[0.5] * 3,
        image_std=[0.5] * 3,
    ).save_pretrained(str(out))
    return out
