"""The native VLM: one compact multitask model for the paper's two calls (Section V-C).

- ``f_hv(o, l)``: a learned query token attends over conv image tokens and instruction tokens; its
  output is classified over the task's admissible ``hv_values``.
- ``f_way(o, l, h^v, h*)``: the same shared encoder sees the image and instruction plus one embedding
  each for h^v and h*; ``max_waypoints`` point queries cross-attend to it and each regresses an (x, y)
  in normalised image coordinates and a validity flag. The predicted list is the leading run of valid
  slots, so a nominal state (no prompt) is "slot 0 invalid" and yields an empty list.

Training uses ground-truth h^v for the waypoint call (the paper); deployment chains the calls
(`NativeVLMPolicy`). Examples without waypoint supervision (human-labelled real h^v images) carry
``has_waypoints = False`` and only train the h^v call; frames with ``hv_valid = False`` (an ill-defined
label) are left out of the h^v loss.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Self

import torch
import torch.nn.functional as F
from torch import nn

from topovla_ms.learners.checkpoint import resolve_checkpoint
from topovla_ms.learners.layers import (
    ConvImageEncoder,
    NativeCheckpointMixin,
    image_text_tokens,
    transformer_decoder,
    transformer_encoder,
)
from topovla_ms.learners.text import InstructionEncoder
from topovla_ms.learners.vla.processor import Processor
from topovla_ms.learners.vlm.configuration_native import (
    NativePeekVLMConfig,
    NativeVLMConfig,
)
from topovla_ms.peek import PEEK_KEYS


def _per_example(x: torch.Tensor | int, b: int, device: torch.device, name: str) -> torch.Tensor:
    """A scalar or ``[B]`` label -> ``long [B]`` (a scalar h* is shared by the whole batch)."""
    x = torch.as_tensor(x, device=device).long().reshape(-1)
    if x.numel() == 1:
        return x.expand(b)
    if x.shape[0] != b:
        raise ValueError(f"need 1 or {b} {name} values, got {x.shape[0]}")
    return x


class NativeVLM(NativeCheckpointMixin, nn.Module):
    config_class = NativeVLMConfig

    def __init__(self, config: NativeVLMConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.image_encoder = ConvImageEncoder(c.image_size, c.encoder_channels, c.dim, c.stem_stride)
        self.text_encoder = InstructionEncoder(c.text_vocab_size, c.text_max_len, c.dim)
        self.type_embed = nn.Parameter(torch.randn(4, c.dim) * 0.02)  # image / text / h^v / h*
        self.hv_query = nn.Parameter(torch.randn(1, 1, c.dim) * 0.02)
        self.hv_embed = nn.Embedding(len(c.hv_values), c.dim)
        self.encoder = transformer_encoder(c.dim, c.depth, c.heads, c.mlp_ratio, c.dropout)
        self.norm = nn.LayerNorm(c.dim)
        self.hv_head = nn.Linear(c.dim, len(c.hv_values))
        self.point_queries = nn.Parameter(torch.randn(1, c.max_waypoints, c.dim) * 0.02)
        self.waypoint_decoder = transformer_decoder(c.dim, c.waypoint_depth, c.heads, c.mlp_ratio, c.dropout)
        self.point_head = nn.Sequential(nn.LayerNorm(c.dim), nn.Linear(c.dim, 3))  # x, y, valid logit
        self.register_buffer("_hv_table", torch.tensor(c.hv_values, dtype=torch.long), persistent=False)

    # ----------------------------------------------------------------------------------- helpers
    def hv_to_class(self, hv: torch.Tensor, name: str = "hv") -> torch.Tensor:
        """Integer h^v values -> class indices; a value outside ``hv_values`` is a ValueError."""
        hv = hv.long().reshape(-1)
        match = hv[:, None] == self._hv_table[None]
        if not match.any(1).all():
            bad = hv[~match.any(1)].unique().tolist()
            raise ValueError(f"{name} values {bad} are not in the model's hv_values {list(self.config.hv_values)}")
        return match.float().argmax(1)

    def class_to_hv(self, cls: torch.Tensor) -> torch.Tensor:
        return self._hv_table[cls]

    def _tokens(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return image_text_tokens(self.image_encoder, self.text_encoder, batch, self.type_embed[0], self.type_embed[1])

    def _hv_logits(self, image: torch.Tensor, text: torch.Tensor, text_pad: torch.Tensor) -> torch.Tensor:
        b = image.shape[0]
        tokens = torch.cat([self.hv_query.expand(b, -1, -1), image, text], 1)
        pad = torch.cat([torch.zeros(b, 1 + image.shape[1], dtype=torch.bool, device=image.device), text_pad], 1)
        return self.hv_head(self.norm(self.encoder(tokens, src_key_padding_mask=pad))[:, 0])

    def _points(
        self,
        image: torch.Tensor,
        text: torch.Tensor,
        text_pad: torch.Tensor,
        hv_cls: torch.Tensor,
        h_star_cls: torch.Tensor,
    ) -> torch.Tensor:
        b = image.shape[0]
        labels = torch.stack(
            [self.hv_embed(hv_cls) + self.type_embed[2], self.hv_embed(h_star_cls) + self.type_embed[3]], 1
        )
        tokens = torch.cat([image, text, labels], 1)
        pad = torch.cat(
            [
                torch.zeros(b, image.shape[1], dtype=torch.bool, device=image.device),
                text_pad,
                torch.zeros(b, 2, dtype=torch.bool, device=image.device),
            ],
            1,
        )
        ctx = self.norm(self.encoder(tokens, src_key_padding_mask=pad))
        out = self.waypoint_decoder(self.point_queries.expand(b, -1, -1), ctx, memory_key_padding_mask=pad)
        return self.point_head(out).float()  # [B, P_max, 3]

    def _targets(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-truth points padded/truncated to ``max_waypoints`` and the slot validity ``[B, P_max]``."""
        wp, n = batch["waypoints"].float(), batch["waypoints_len"].long()
        b, p_in = wp.shape[:2]
        p = self.config.max_waypoints
        if wp.ndim != 3 or wp.shape[-1] != 2:
            raise ValueError(f"waypoints must be [B, P, 2], got {tuple(wp.shape)}")
        if (n < 0).any() or (n > p_in).any():
            raise ValueError(f"waypoints_len must lie in [0, {p_in}], got {n.tolist()}")
        if (n > p).any():
            raise ValueError(f"an example has {int(n.max())} waypoints but max_waypoints is {p}")
        out = wp.new_zeros(b, p, 2)
        k = min(p, p_in)
        out[:, :k] = wp[:, :k]
        valid = torch.arange(p, device=wp.device)[None] < n[:, None]
        if not torch.isfinite(out[valid]).all():
            raise ValueError("waypoints contain NaN or inf")
        return out, valid

    # -------------------------------------------------------------------------------------- train
    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        c = self.config
        image, text, text_pad = self._tokens(batch)
        hv_cls = self.hv_to_class(batch["hv"], "hv")
        h_star_cls = self.hv_to_class(batch["h_star"], "h_star")
        logits = self._hv_logits(image, text, text_pad)
        # frames whose h^v is ill-defined (loops too close, non-integer linking value) teach no class
        hv_ok = batch["hv_valid"].bool() if "hv_valid" in batch else torch.ones_like(hv_cls, dtype=torch.bool)
        hv_ce = F.cross_entropy(logits.float(), hv_cls, reduction="none")
        hv_loss = (hv_ce * hv_ok).sum() / hv_ok.sum().clamp_min(1)

        b = image.shape[0]
        has_wp = (
            batch["has_waypoints"].bool()
            if "has_waypoints" in batch
            else torch.ones(b, dtype=torch.bool, device=image.device)
        )
        if has_wp.any():
            pts = self._points(image[has_wp], text[has_wp], text_pad[has_wp], hv_cls[has_wp], h_star_cls[has_wp])
            target, valid = self._targets({k: batch[k][has_wp] for k in ("waypoints", "waypoints_len")})
            xy = torch.sigmoid(pts[..., :2])
            per_point = (xy - target).abs().sum(-1)
            wp_loss = (per_point * valid).sum() / valid.sum().clamp_min(1)
            valid_loss = F.binary_cross_entropy_with_logits(pts[..., 2], valid.float())
        else:
            wp_loss = valid_loss = logits.new_zeros(())
        loss = c.hv_loss_weight * hv_loss + c.waypoint_loss_weight * wp_loss + c.valid_loss_weight * valid_loss
        hv_acc = ((logits.argmax(1) == hv_cls) & hv_ok).float().sum() / hv_ok.sum().clamp_min(1)
        return {
            "loss": loss,
            "hv_loss": hv_loss.detach(),
            "waypoint_l1": wp_loss.detach(),
            "valid_bce": valid_loss.detach(),
            "hv_acc": hv_acc.detach(),
        }

    # ---------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_hv(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (h^v values ``long [B]``, class probabilities ``[B, len(hv_values)]``)."""
        image, text, text_pad = self._tokens(batch)
        probs = self._hv_logits(image, text, text_pad).float().softmax(-1)
        return self.class_to_hv(probs.argmax(-1)), probs

    @torch.no_grad()
    def predict_waypoints(
        self, batch: Mapping[str, torch.Tensor], hv: torch.Tensor, h_star: torch.Tensor, threshold: float = 0.5
    ) -> list[torch.Tensor]:
        """-> B tensors ``[P_i, 2]`` in [0, 1]: the leading run of slots whose validity exceeds ``threshold``."""
        image, text, text_pad = self._tokens(batch)
        b = image.shape[0]
        hv, h_star = _per_example(hv, b, image.device, "hv"), _per_example(h_star, b, image.device, "h_star")
        pts = self._points(image, text, text_pad, self.hv_to_class(hv, "hv"), self.hv_to_class(h_star, "h_star"))
        xy = torch.sigmoid(pts[..., :2]).cpu()
        ok = (torch.sigmoid(pts[..., 2]) > threshold).cpu()
        count = torch.cumprod(ok.long(), dim=1).sum(1)  # leading run of valid slots
        return [xy[i, : int(count[i])].clone() for i in range(b)]


class _NativeImagePolicy:
    """A native model + its `Processor` on one device, asked about (uint8 images, instructions); no state."""

    model_class: type[NativeCheckpointMixin]

    def __init__(self, model: nn.Module, processor: Processor, device: str | torch.device = "cpu") -> None:
        if processor.image_size != model.config.image_size:
            raise ValueError(f"processor image size {processor.image_size} != model's {model.config.image_size}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.processor = processor

    def _inputs(self, rgb: torch.Tensor, instruction: Sequence[str]) -> dict[str, torch.Tensor]:
        if len(instruction) != rgb.shape[0]:
            raise ValueError(f"need {rgb.shape[0]} instructions, got {len(instruction)}")
        return self.processor.preprocess_observation(rgb, None, instruction, self.device)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> Self:
        path = resolve_checkpoint(path)
        return cls(cls.model_class.from_pretrained(path), Processor.from_pretrained(path), device)


class NativeVLMPolicy(_NativeImagePolicy):
    """`VLMPolicy` over a `NativeVLM` + its `Processor` (uint8 images in, h^v and waypoint lists out)."""

    model_class = NativeVLM
    model: NativeVLM

    def predict_hv(self, rgb: torch.Tensor, instruction: Sequence[str]) -> torch.Tensor:
        return self.model.predict_hv(self._inputs(rgb, instruction))[0].cpu()

    def predict_waypoints(
        self, rgb: torch.Tensor, instruction: Sequence[str], hv: torch.Tensor, h_star: torch.Tensor
    ) -> list[torch.Tensor]:
        return self.model.predict_waypoints(self._inputs(rgb, instruction), hv, h_star)


def _slot_targets(
    points: torch.Tensor, lengths: torch.Tensor, slots: int, name: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, P, 2]`` points with ``[B]`` lengths -> zero-padded ``[B, slots, 2]`` and validity ``[B, slots]``."""
    if points.ndim != 3 or points.shape[-1] != 2:
        raise ValueError(f"{name} must be [B, P, 2], got {tuple(points.shape)}")
    if (lengths < 0).any() or (lengths > points.shape[1]).any():
        raise ValueError(f"{name} lengths must lie in [0, {points.shape[1]}]")
    if (lengths > slots).any():
        raise ValueError(f"an example has {int(lengths.max())} {name} points but the model has {slots} slots")
    out = points.new_zeros(points.shape[0], slots, 2)
    k = min(slots, points.shape[1])
    out[:, :k] = points[:, :k].float()
    valid = torch.arange(slots, device=points.device)[None] < lengths[:, None]
    if not torch.isfinite(out[valid]).all():
        raise ValueError(f"{name} contain NaN or inf")
    return out, valid


def _leading(xy: torch.Tensor, ok: torch.Tensor) -> list[torch.Tensor]:
    count = torch.cumprod(ok.long(), dim=-1).sum(-1)
    return [xy[i, : int(count[i])].clone() for i in range(xy.shape[0])]


class NativePeekVLM(NativeCheckpointMixin, nn.Module):
    """PEEK's VLM call ``(o, l) -> (paths, masking points)`` on the native encoder: point queries for
    ``max_paths x max_path_points`` path slots and ``max_mask_points`` mask slots, each with (x, y) and a
    validity flag; a path / the mask set is the leading run of valid slots."""

    config_class = NativePeekVLMConfig

    def __init__(self, config: NativePeekVLMConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.image_encoder = ConvImageEncoder(c.image_size, c.encoder_channels, c.dim, c.stem_stride)
        self.text_encoder = InstructionEncoder(c.text_vocab_size, c.text_max_len, c.dim)
        self.type_embed = nn.Parameter(torch.randn(2, c.dim) * 0.02)
        self.encoder = transformer_encoder(c.dim, c.depth, c.heads, c.mlp_ratio, c.dropout)
        self.norm = nn.LayerNorm(c.dim)
        self.n_path = c.max_paths * c.max_path_points
        self.queries = nn.Parameter(torch.randn(1, self.n_path + c.max_mask_points, c.dim) * 0.02)
        self.decoder = transformer_decoder(c.dim, c.waypoint_depth, c.heads, c.mlp_ratio, c.dropout)
        self.head = nn.Sequential(nn.LayerNorm(c.dim), nn.Linear(c.dim, 3))

    def _predict(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> raw outputs of the path slots ``[B, max_paths, max_path_points, 3]`` and mask slots ``[B, K, 3]``."""
        c = self.config
        image, text, text_pad = image_text_tokens(
            self.image_encoder, self.text_encoder, batch, self.type_embed[0], self.type_embed[1]
        )
        tokens = torch.cat([image, text], 1)
        b = tokens.shape[0]
        pad = torch.cat([torch.zeros(b, image.shape[1], dtype=torch.bool, device=tokens.device), text_pad], 1)
        ctx = self.norm(self.encoder(tokens, src_key_padding_mask=pad))
        out = self.head(self.decoder(self.queries.expand(b, -1, -1), ctx, memory_key_padding_mask=pad)).float()
        return out[:, : self.n_path].reshape(b, c.max_paths, c.max_path_points, 3), out[:, self.n_path :]

    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        c = self.config
        missing = [k for k in PEEK_KEYS if k not in batch]
        if missing:
            raise KeyError(f"PEEK training batches need {list(PEEK_KEYS)}; missing {missing}")
        paths_out, mask_out = self._predict(batch)
        b = paths_out.shape[0]
        paths, plen = batch["peek_paths"], batch["peek_paths_len"].long()
        if paths.ndim != 4 or paths.shape[1] > c.max_paths:
            raise ValueError(f"peek_paths must be [B, <= {c.max_paths}, P, 2], got {tuple(paths.shape)}")
        n_paths = paths.shape[1]
        p_target, p_valid = _slot_targets(
            paths.reshape(b * n_paths, -1, 2), plen.reshape(-1), c.max_path_points, "path"
        )
        p_target = torch.cat(
            [p_target.reshape(b, n_paths, -1, 2), p_target.new_zeros(b, c.max_paths - n_paths, c.max_path_points, 2)], 1
        )
        p_valid = torch.cat(
            [p_valid.reshape(b, n_paths, -1), p_valid.new_zeros(b, c.max_paths - n_paths, c.max_path_points)], 1
        )
        m_target, m_valid = _slot_targets(batch["peek_mask"], batch["peek_mask_len"].long(), c.max_mask_points, "mask")

        def l1(out, target, valid):
            err = (torch.sigmoid(out[..., :2]) - target).abs().sum(-1)
            return (err * valid).sum() / valid.sum().clamp_min(1)

        path_l1, mask_l1 = l1(paths_out, p_target, p_valid), l1(mask_out, m_target, m_valid)
        valid_bce = 0.5 * (
            F.binary_cross_entropy_with_logits(paths_out[..., 2], p_valid.float())
            + F.binary_cross_entropy_with_logits(mask_out[..., 2], m_valid.float())
        )
        loss = c.waypoint_loss_weight * path_l1 + c.mask_loss_weight * mask_l1 + c.valid_loss_weight * valid_bce
        return {"loss": loss, "path_l1": path_l1.detach(), "mask_l1": mask_l1.detach(), "valid_bce": valid_bce.detach()}

    @torch.no_grad()
    def predict_peek(
        self, batch: Mapping[str, torch.Tensor], threshold: float = 0.5
    ) -> tuple[list[list[torch.Tensor]], list[torch.Tensor]]:
        """-> per example: its non-empty paths (each ``[P, 2]``) and its masking points ``[K, 2]``."""
        paths_out, mask_out = self._predict(batch)
        b = paths_out.shape[0]
        pxy, pok = torch.sigmoid(paths_out[..., :2]).cpu(), (torch.sigmoid(paths_out[..., 2]) > threshold).cpu()
        flat = _leading(pxy.reshape(b * self.config.max_paths, -1, 2), pok.reshape(b * self.config.max_paths, -1))
        paths = [
            [p for p in flat[i * self.config.max_paths : (i + 1) * self.config.max_paths] if p.shape[0] > 0]
            for i in range(b)
        ]
        masks = _leading(torch.sigmoid(mask_out[..., :2]).cpu(), (torch.sigmoid(mask_out[..., 2]) > threshold).cpu())
        return paths, masks


class NativePeekVLMPolicy(_NativeImagePolicy):
    """The evaluator's PEEK VLM: ``predict_peek(rgb, instruction) -> (paths per env, mask points per env)``."""

    model_class = NativePeekVLM
    model: NativePeekVLM

    def predict_peek(
        self, rgb: torch.Tensor, instruction: Sequence[str]
    ) -> tuple[list[list[torch.Tensor]], list[torch.Tensor]]:
        return self.model.predict_peek(self._inputs(rgb, instruction))
