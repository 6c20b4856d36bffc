"""The RT-1-inspired baseline of the paper (§ Baseline; SPEC §2).

It sees only images: the past 6 frames at 3 fps (2 s), 45 tokens each from the same
frozen DINOv2 + depth features and the same image tokenizer as DVGFormer, and predicts
the 5 motions that follow the newest frame. No pose or motion tokens, no ``<Cond>``,
no history beyond 2 s — the two differences the paper credits for DVGFormer's gain.

Sequence (GPT-2, same size as DVGFormer's by default)::

    x_{t-5}^0 … x_{t-5}^44 | … | x_t^0 … x_t^44 | q^0 … q^4     (6 × 45 + 5 tokens)

``q^k`` are learned action queries whose outputs are the motions a_t^k (RT-1 reads its
action tokens off the end of the sequence too). Frames before the path's start are a
learned ``<NoImage>`` token (padding the history rather than masking it keeps every
attention row non-empty). Positions: frame-level (6) and sub-frame-level (45 + 5)
embeddings, interleaved, as in DVGFormer.

Training uses the same windows and L1; each window gives ``targets_per_window`` frames,
each with its own 2-s history (``train.data.DataConfig``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from train.model import ImageTokenizer, ModelConfig, gpt2, loss_mask, masked_l1, weighted_count


@dataclass
class RT1Config(ModelConfig):
    """The baseline's config: the shared fields (``train.model.ModelConfig``; n_layer 12 is
    DVGFormer's size, for a like-for-like comparison) and its history."""
    history: int = 6
    """Frames seen: the newest and the 5 before it (2 s at 3 fps)."""


class RT1Baseline(nn.Module):
    kind = "rt1"

    def __init__(self, config: RT1Config):
        super().__init__()
        self.config = c = config
        d = c.hidden_size
        self.image_tokenizer = ImageTokenizer(c.dino_dim, d, c.image_grid, depth_scale_m=c.depth_scale_m)
        self.no_image = nn.Parameter(torch.randn(d) * 0.02)
        self.queries = nn.Parameter(torch.randn(c.motions_per_frame, d) * 0.02)
        self.frame_pe = nn.Embedding(c.history + 1, d // 2)  # row `history`: the queries
        self.sub_pe = nn.Embedding(c.image_tokens + c.motions_per_frame, d - d // 2)
        self.embed_ln = nn.LayerNorm(d)
        n_tokens = c.history * c.image_tokens + c.motions_per_frame
        self.transformer = gpt2(d, c.n_layer, c.n_head, n_tokens, c.dropout)
        self.head = nn.Linear(d, c.motion_dim)
        self.register_buffer("fpv_seen", torch.zeros(3, dtype=torch.long))  # unused: no <FPV> token

    def predict(self, dino: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """dino (N, 6, 45, C), depth (N, 6, 5, 9), valid (N, 6) oldest first → (N, 5, 6)."""
        c = self.config
        N, H = valid.shape
        images = self.image_tokenizer(dino, depth)  # (N, 6, 45, d)
        images = torch.where(valid[..., None, None], images, self.no_image)
        frame = torch.arange(H, device=images.device)[:, None].expand(H, c.image_tokens)
        sub = torch.arange(c.image_tokens, device=images.device)[None].expand(H, -1)
        x = self.embed_ln(images) + self._position(frame, sub)
        q_sub = torch.arange(c.image_tokens, c.image_tokens + c.motions_per_frame, device=images.device)
        q = self.embed_ln(self.queries) + self._position(torch.full_like(q_sub, H), q_sub)
        x = torch.cat([x.flatten(1, 2), q.expand(N, -1, -1)], 1)
        hidden = self.transformer(inputs_embeds=x).last_hidden_state
        return self.head(hidden[:, -c.motions_per_frame:]).float()

    def _position(self, frame, sub):
        f, s = self.frame_pe(frame), self.sub_pe(sub)
        if f.shape[-1] == s.shape[-1]:
            return torch.stack([f, s], -1).flatten(-2)
        return torch.cat([f, s], -1)

    def histories(self, batch: dict, frames: torch.Tensor):
        """The 2-s contexts ending at ``frames`` (B, K) of each window → dino (B·K, 6, 45, C),
        depth, valid (B·K, 6)."""
        H = self.config.history
        B = frames.shape[0]
        idx = frames[:, :, None] - torch.arange(H - 1, -1, -1, device=frames.device)  # (B, K, 6)
        valid = idx >= 0
        idx = idx.clamp_min(0)
        b = torch.arange(B, device=frames.device)[:, None, None].expand_as(idx)
        valid = valid & batch["frame_mask"][b, idx]
        return batch["dino"][b, idx].flatten(0, 1), batch["depth"][b, idx].flatten(0, 1), valid.flatten(0, 1)

    def forward(self, batch: dict) -> dict:
        """L1 at ``batch["targets"]`` (B, K) frames of each window (``DVGFormer.forward``'s
        return values; ``pred`` is (B, K, 5, 6))."""
        frames = batch["targets"]
        B, K = frames.shape
        dino, depth, valid = self.histories(batch, frames)
        pred = self.predict(dino, depth, valid).reshape(B, K, self.config.motions_per_frame, -1)
        b = torch.arange(B, device=frames.device)[:, None].expand_as(frames)
        mask = loss_mask(batch, self.config.motion_dim)[b, frames]  # (B, K, 5, 6): as DVGFormer's
        return masked_l1(pred, batch["motion"][b, frames], mask, target_weight(batch, b, frames))

    def count_targets(self, batch: dict) -> torch.Tensor:
        frames = batch["targets"]
        b = torch.arange(frames.shape[0], device=frames.device)[:, None].expand_as(frames)
        return weighted_count(loss_mask(batch, self.config.motion_dim)[b, frames], target_weight(batch, b, frames))


def target_weight(batch: dict, b: torch.Tensor, frames: torch.Tensor) -> torch.Tensor | None:
    """The target frames' ``loss_weight`` (B, K, 5), when the batch has one."""
    weight = batch.get("loss_weight")
    return None if weight is None else weight[b, frames]
