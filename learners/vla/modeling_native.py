"""The native VLA: a compact pi0-style action-chunk policy that trains from scratch on a CPU.

Structure (pi0 in miniature):
- a *context encoder*: conv image tokens + one state token + hashed-instruction tokens, mixed by a few
  transformer layers;
- an *action expert*: a transformer decoder over the ``H_a`` action tokens that cross-attends to the
  context. With ``objective="flow"`` it predicts the flow-matching velocity ``u = noise - actions`` at
  time ``t ~ Beta(1.5, 1)`` (t = 1 is noise, LeRobot's convention) and inference integrates
  ``num_inference_steps`` Euler steps from noise; with ``objective="regression"`` learned queries
  regress the normalised chunk in one pass.
The context is encoded once per call, so the 10 Euler steps only re-run the (small) expert.

`NativeVLAPolicy` wraps model + processor into the `topovla_ms.policies.VLAPolicy` interface.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from topovla_ms.learners.checkpoint import resolve_checkpoint
from topovla_ms.learners.layers import (
    ConvImageEncoder,
    NativeCheckpointMixin,
    image_text_tokens,
    random_shift,
    sinusoidal_embedding,
    transformer_decoder,
    transformer_encoder,
)
from topovla_ms.learners.text import InstructionEncoder
from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
from topovla_ms.learners.vla.processor import Processor
from topovla_ms.policies import PolicyObservation


class NativeVLA(NativeCheckpointMixin, nn.Module):
    """``forward(batch) -> dict(loss, ...)`` on processed batches; ``sample_actions`` for inference."""

    config_class = NativeVLAConfig

    def __init__(self, config: NativeVLAConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.image_encoder = ConvImageEncoder(c.image_size, c.encoder_channels, c.dim, c.stem_stride)
        self.state_proj = nn.Sequential(nn.Linear(c.state_dim, c.dim), nn.GELU(), nn.Linear(c.dim, c.dim))
        self.text_encoder = InstructionEncoder(c.text_vocab_size, c.text_max_len, c.dim)
        self.type_embed = nn.Parameter(torch.randn(3, c.dim) * 0.02)  # image / state / text
        self.context = transformer_encoder(c.dim, c.context_depth, c.heads, c.mlp_ratio, c.dropout)
        self.context_norm = nn.LayerNorm(c.dim)

        self.action_pos = nn.Parameter(torch.randn(1, c.chunk_size, c.dim) * 0.02)
        if c.objective == "flow":
            self.action_in = nn.Linear(c.action_dim, c.dim)
            # pi0: concat(action embedding, time features) -> MLP
            self.action_time_mlp = nn.Sequential(nn.Linear(2 * c.dim, c.dim), nn.SiLU(), nn.Linear(c.dim, c.dim))
        self.expert = transformer_decoder(c.dim, c.expert_depth, c.heads, c.mlp_ratio, c.dropout)
        self.action_out = nn.Sequential(nn.LayerNorm(c.dim), nn.Linear(c.dim, c.action_dim))
        flow = None
        if c.gripper_dims:
            flow = torch.ones(c.action_dim)
            flow[list(c.gripper_dims)] = 0.0
        self.register_buffer("flow_dims", flow, persistent=False)  # 1 where the flow models the dim; None: all
        if c.gripper_dims:  # open/closed logits of every chunk step, from the pooled context
            self.gripper_head = nn.Sequential(
                nn.LayerNorm(c.dim), nn.Linear(c.dim, c.dim), nn.GELU(),
                nn.Linear(c.dim, c.chunk_size * len(c.gripper_dims)),
            )  # fmt: skip

    # ------------------------------------------------------------------------------------- pieces
    def encode_context(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.training and self.config.image_shift > 0:  # augmentation: training only, never at inference
            batch = {**batch, "image": random_shift(batch["image"], self.config.image_shift)}
        image, text, text_pad = image_text_tokens(
            self.image_encoder, self.text_encoder, batch, self.type_embed[0], self.type_embed[2]
        )
        state = batch["state"]
        if state.ndim != 2 or state.shape[1] != self.config.state_dim:
            raise ValueError(f"state must be [B, {self.config.state_dim}], got {tuple(state.shape)}")
        state_tok = (self.state_proj(state) + self.type_embed[1])[:, None]
        tokens = torch.cat([image, state_tok, text], dim=1)
        b = tokens.shape[0]
        pad = torch.cat([torch.zeros(b, image.shape[1] + 1, dtype=torch.bool, device=tokens.device), text_pad], 1)
        return self.context_norm(self.context(tokens, src_key_padding_mask=pad)), pad

    def predict_velocity(
        self, x_t: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, pad: torch.Tensor
    ) -> torch.Tensor:
        time = sinusoidal_embedding(t, self.config.dim).to(x_t.dtype)[:, None].expand(-1, x_t.shape[1], -1)
        tokens = self.action_time_mlp(torch.cat([self.action_in(x_t), time], -1)) + self.action_pos
        return self.action_out(self.expert(tokens, ctx, memory_key_padding_mask=pad))

    def gripper_logits(self, ctx: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        """``[B, H_a, G]`` logits of "open" (raw command > 0) for the ``gripper_dims``, from the mean of the
        unpadded context tokens."""
        keep = (~pad).float()[..., None]
        pooled = (ctx * keep).sum(1) / keep.sum(1).clamp_min(1.0)
        return self.gripper_head(pooled).reshape(ctx.shape[0], self.config.chunk_size, -1)

    def _regress(self, ctx: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        queries = self.action_pos.expand(ctx.shape[0], -1, -1)
        return self.action_out(self.expert(queries, ctx, memory_key_padding_mask=pad))

    def sample_time(self, n: int, device: torch.device) -> torch.Tensor:
        c = self.config
        beta = torch.distributions.Beta(
            torch.tensor(c.time_beta_alpha, device=device), torch.tensor(c.time_beta_beta, device=device)
        )
        return beta.sample((n,)) * (1.0 - c.time_min) + c.time_min

    # -------------------------------------------------------------------------------------- train
    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Loss on a processed batch (`Processor.preprocess`): ``action [B, H_a, A]`` normalised."""
        actions = batch["action"]
        b, h, a = actions.shape
        if (h, a) != (self.config.chunk_size, self.config.action_dim):
            raise ValueError(
                f"action chunk must be [B, {self.config.chunk_size}, {self.config.action_dim}], "
                f"got {tuple(actions.shape)}"
            )
        valid = (
            ~batch["action_is_pad"].bool()
            if "action_is_pad" in batch
            else torch.ones(b, h, dtype=torch.bool, device=actions.device)
        )
        ctx, pad = self.encode_context(batch)
        flow_dims = self.flow_dims
        if flow_dims is not None:  # the gripper dims are a constant 0 channel of the flow
            actions = actions * flow_dims
        if self.config.objective == "flow":
            noise = torch.randn_like(actions)
            if flow_dims is not None:
                noise = noise * flow_dims
            t = self.sample_time(b, actions.device)
            x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
            target = noise - actions
            pred = self.predict_velocity(x_t, t, ctx, pad)
        else:
            target = actions
            pred = self._regress(ctx, pad)
        sq = (pred.float() - target.float()).pow(2)
        if flow_dims is None:
            err = sq.mean(-1)  # [B, H_a]
        else:
            err = (sq * flow_dims).sum(-1) / flow_dims.sum()
        w = valid.float()
        loss = (err * w).sum() / w.sum().clamp_min(1.0)
        out = {"loss": loss, "mse": loss.detach()}
        if self.config.loss_balance == "prompt_kind":
            out["loss"] = balanced_by_kind(err, w, batch.get("prompt_kind"), self.config.loss_balance_power)
        if flow_dims is not None:
            if "action_raw" not in batch:
                raise KeyError(
                    "gripper_dims needs the raw action chunk ('action_raw') in the batch (Processor.preprocess)"
                )
            label = (batch["action_raw"][..., list(self.config.gripper_dims)] > 0).float()
            bce = nn.functional.binary_cross_entropy_with_logits(
                self.gripper_logits(ctx, pad).float(), label, reduction="none"
            ).mean(-1)
            bce = (bce * w).sum() / w.sum().clamp_min(1.0)
            out["loss"] = out["loss"] + self.config.gripper_loss_weight * bce
            out["gripper_bce"] = bce.detach()
        return out

    # ---------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def sample_actions(
        self,
        batch: Mapping[str, torch.Tensor],
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """Normalised action chunk ``[B, H_a, A]`` (flow: Euler from t=1 noise to t=0); with
        ``gripper_dims`` those dims are 0 here: `sample` also returns their logits."""
        return self.sample(batch, noise, generator, num_steps)[0]

    @torch.no_grad()
    def sample(
        self,
        batch: Mapping[str, torch.Tensor],
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(normalised chunk [B, H_a, A], gripper "open" logits [B, H_a, G] or None)``."""
        ctx, pad = self.encode_context(batch)
        logits = self.gripper_logits(ctx, pad).float() if self.config.gripper_dims else None
        flow_dims = self.flow_dims
        if self.config.objective == "regression":
            x = self._regress(ctx, pad).float()
            return (x if flow_dims is None else x * flow_dims), logits
        b = ctx.shape[0]
        shape = (b, self.config.chunk_size, self.config.action_dim)
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=generator.device if generator else ctx.device)
            noise = noise.to(ctx.device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(noise.shape)}")
        steps = int(num_steps or self.config.num_inference_steps)
        x = noise.to(ctx.dtype)
        if flow_dims is not None:
            x = x * flow_dims
        dt = -1.0 / steps
        for i in range(steps):
            t = torch.full((b,), 1.0 + i * dt, device=ctx.device)
            v = self.predict_velocity(x, t, ctx, pad)
            x = x + dt * (v if flow_dims is None else v * flow_dims)
        return x.float(), logits


class NativeVLAPolicy:
    """`VLAPolicy` over a `NativeVLA` + its `Processor`: uint8 images and raw state in, env actions out."""

    def __init__(self, model: NativeVLA, processor: Processor, device: str | torch.device = "cpu") -> None:
        if processor.state_stats is None or processor.action_stats is None:
            raise ValueError("VLA processor needs state and action statistics")
        if processor.image_size != model.config.image_size:
            raise ValueError(f"processor image size {processor.image_size} != model's {model.config.image_size}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.processor = processor
        self.chunk_size = model.config.chunk_size
        self._generator = torch.Generator(device="cpu")
        self.reset()

    def reset(self) -> None:
        """Re-seed the flow noise so that a rollout is reproducible from its start."""
        self._generator.manual_seed(self.model.config.seed)

    def act(self, obs: PolicyObservation) -> torch.Tensor:
        if obs.state.shape[1] != self.model.config.state_dim:
            raise ValueError(f"state must have {self.model.config.state_dim} dims, got {obs.state.shape[1]}")
        inputs = self.processor.preprocess_observation(obs.rgb, obs.state, obs.instruction, self.device)
        noise = torch.randn((obs.batch_size, self.chunk_size, self.model.config.action_dim), generator=self._generator)
        chunk, logits = self.model.sample(inputs, noise=noise.to(self.device))
        actions = self.processor.unnormalize_actions(chunk)
        if logits is not None:  # the binary commands: +1 open, -1 closed
            dims = list(self.model.config.gripper_dims)
            actions[..., dims] = torch.where(logits > 0, 1.0, -1.0).to(actions.dtype)
        return actions.cpu()

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> NativeVLAPolicy:
        path = resolve_checkpoint(path)
        return cls(NativeVLA.from_pretrained(path), Processor.from_pretrained(path), device)


def balanced_by_kind(err: torch.Tensor, w: torch.Tensor, kind: torch.Tensor | None, power: float = 1.0) -> torch.Tensor:
    """Mean over the prompt kinds present of ``L_k / sg(L_k)^power``, ``L_k`` a kind's mean of ``err [B, H]``
    over its valid steps ``w [B, H]``. ``power`` 1: every kind pulls with the same weight, whatever its loss
    scale (a gradient of log L_k); 0: the kinds' plain means; between: a kind's pull grows as L_k^(1-power)."""
    if kind is None:
        raise KeyError("loss_balance='prompt_kind' needs the batch's 'prompt_kind' (the loader stores it per frame)")
    kind = kind.reshape(-1).long()
    terms = []
    for k in torch.unique(kind):
        rows = (kind == k)[:, None].float() * w
        n = rows.sum()
        if n > 0:
            lk = (err * rows).sum() / n
            terms.append(lk / lk.detach().clamp_min(1e-12) ** power)
    return torch.stack(terms).mean()
