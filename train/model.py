"""DVGFormer (Hou, Zheng, Torr, CVPR 2025; SPEC §2), in one file.

The sequence the GPT-2 backbone reads, for T ≤ 30 frames at 3 fps::

    <Cond> <FPV> | c_0 x_0^0 … x_0^44 <BoA> a_0^0 … a_0^4 | c_1 … | …
      2 tokens     52 tokens per frame

- ``<Cond>``: a Gaussian noise vector, the condition for the whole path: at inference a
  different noise gives a different path, the same noise the same path.
- ``<FPV>``: a learned embedding for FPV / non-FPV / unknown (the release trained one and
  then replaced it by an untrained head at inference; here it is the same token in both).
- ``c_t``: the pose (position, quaternion; relative to the window's first frame) through a
  3-layer MLP. ``x_t``: 45 image tokens, the DINOv2 branch (5×9 pooled patch features, a
  2-layer MLP) plus the depth branch (5×9 pooled depth, three 3×3 convolutions).
  ``<BoA>``: a learned token, "begin of action". ``a_t^k``: the 15-fps motions (v, ω),
  normalised, through a 3-layer MLP.
- Prediction: the output at ``<BoA>`` predicts a_t^0, the output at a_t^k predicts
  a_t^{k+1}; the output at a_t^4 predicts nothing (the next frame's pose and image come
  from the world). Teacher forcing in training; the same layout decoded token by token at
  inference (``train.infer``).
- Residual motions (``residual_motion``, on for new training): each motion is predicted
  as the motion before it plus a correction from the head, which starts at zero — an
  untrained model copies the previous motion. "Before it" is the previous motion token
  within the frame, the previous frame's last motion at k = 0, and zero (the mean motion)
  at the window's first. ``<BoA>`` also gets that previous motion as input (``boa`` plus
  the motion tokenizer's embedding of it): without it, the first motion of a frame is
  predicted 47 tokens after the last motion it continues, and stayed at the constant
  predictor's error (issue 19). Off: the paper's and the release's direct prediction.
- ``release_layout``: the authors' release computes the prefix as ``[drone type, noise]``,
  both through ``embed_ln``, and feeds the raw pooled depth; on, this model does the same,
  so that weights loaded from it (``train.release``) compute its function.
- Positions: frame-level (30 × 192) and sub-frame-level (52 × 192) embeddings, interleaved
  (even channels frame, odd channels sub-frame) to 384 and added to the tokens; the two
  prefix tokens have their own learned embeddings. GPT-2's ``wpe`` is zeroed and frozen.
- Loss: L1 on the normalised motions, averaged over the motion components that count
  (``batch["loss_mask"]``): real motions only (the release averaged over padding too), and
  no translation on trajectories whose translation SfM could not observe (``train.data``).
  With ``anticipation_frames``, training adds an auxiliary L1: the ``<BoA>`` output also
  predicts the mean motion of the next few frames (not part of the paper).

The frozen backbones are not part of this module: their pooled outputs come cached
(``train.features``). Everything here is trained.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
import torch.nn as nn

from pipeline.config import bounded

PREFIX = 2
"""``<Cond>`` and ``<FPV>``."""


@dataclass
class ModelConfig:
    """What every learned policy's config has (``train.registry``): a GPT-2 backbone over
    image tokens, predicting motions."""
    hidden_size: int = 384
    """Token width (GPT-2 ``n_embd``)."""
    n_layer: int = 12
    """GPT-2 blocks."""
    n_head: int = 6
    """Attention heads."""
    motions_per_frame: int = 5
    """Motion tokens per frame (15 fps / 3 fps; set from the dataset's motions_per_image)."""
    image_grid: tuple = (5, 9)
    """Image token grid (45 tokens)."""
    dino_dim: int = 384
    """Channels of the cached DINOv2 features (ViT-S: 384); set from the extractor."""
    motion_dim: int = 6
    """Motion: v (3) and ω (3) in the current camera's frame."""
    dropout: float = 0.1
    """GPT-2's residual, embedding and attention dropout."""
    depth_scale_m: float = bounded(0.0, ge=0)
    """How the pooled depth enters the depth branch. 0: divided by the image's mean
    (Depth-Anything's relative depth has an arbitrary scale per image, so only the map's
    shape counts). > 0: metric inverse depth (1/m, the rendered stand-in's
    ``depth = "rendered"``) times this many metres, so that it says how near things are:
    with 10, something 10 m away reads 1. Why: divided by its mean, a block that fills the
    view reads like open ground (issue 19)."""

    @property
    def image_tokens(self) -> int:
        return self.image_grid[0] * self.image_grid[1]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        """The config a checkpoint stores (lists back to tuples)."""
        data = dict(data)
        if "image_grid" in data:
            data["image_grid"] = tuple(data["image_grid"])
        return cls(**data)


@dataclass
class DVGFormerConfig(ModelConfig):
    max_frames: int = 30
    """Frames in the context (10 s at 3 fps): rows of the frame-level embedding."""
    pose_dim: int = 7
    """Pose input: position (3) and quaternion (4)."""
    residual_motion: bool = True
    """Predict each motion as the one before it plus a correction (head zero-initialised),
    and give ``<BoA>`` the previous motion as input. A saved config without this field
    (checkpoints from before it) means False: ``DVGFormerConfig.from_dict``."""
    residual_base: Literal["previous", "linear"] = "previous"
    """With ``residual_motion``, what the correction is added to: ``previous``, the motion
    before (an untrained model copies it); ``linear``, the linear extrapolation
    2 a₋₁ − a₋₂ of the two before (the previous one for a window's second motion, zero for
    its first: ``motion_base``), so that an untrained model predicts what the ``linear``
    reference predictor does. ``<BoA>``'s input is the previous motion either way."""
    anticipation_frames: int = bounded(0, ge=0)
    """Training only: an auxiliary head on each frame's ``<BoA>`` output predicts the mean of
    the motions of this many frames ahead (a_t^0 … a_{t+H−1}^4: with 6, the next 2 s), as a
    correction to the motion before the frame (zero-initialised). Its L1 joins the training
    loss (``anticipation_weight``); validation, inference and the saved function's motions
    never use it. Why (issue 19): a flight turns away from a wall at one step only, and
    after it history says the rest, so the motion L1 rewards sight on very few steps (the
    wall set's models trained without the head lose ≤ 0.0001 of it when each window gets
    another window's images: ``train.reference``'s ``other_images``). The mean of the next
    2 s differs from what the history says on every frame before a turn, and only the
    images can tell it. 0: no such head (checkpoints from before it)."""
    anticipation_weight: float = bounded(1.0, ge=0)
    """Weight of the mean anticipation L1 against the mean motion L1 (a frame whose H
    frames ahead are not all in the window, or not all counted, adds nothing)."""
    boa_sees_depth: bool = False
    """``<BoA>``'s input also gets the whole depth grid of its frame (5 × 9, scaled as the
    depth branch scales it) through an MLP with weights per grid cell, its last layer
    zero-initialised (an untrained one adds nothing). Why (issue 19): the depth branch is a
    convolution, the same at every cell, and ``<BoA>`` starts by attending evenly to the 45
    image tokens, so what it gets is close to the same for a view and its mirror: which
    side of a wall is open does not reach the motion until attention learns to look to the
    side. On the 3,200-flight wall set W2 a linear probe of the first frame's depth grid
    tells the open side in 99 % of the validation wall flights, while a model trained
    without this predicts the same first yaw rate for all of them (docs/TRAINING-RUN.md,
    session 14). Not part of the paper."""
    release_layout: bool = False
    """The release's prefix order ``[drone type, noise]``, both LayerNorm'd, and raw pooled
    depth (no division by its mean): set by ``--init-from-release`` (with residual_motion
    off) so that the loaded weights compute the release's function."""

    @property
    def tokens_per_frame(self) -> int:
        return 1 + self.image_tokens + 1 + self.motions_per_frame

    @property
    def boa_index(self) -> int:
        """Sub-frame index of ``<BoA>``; the motion tokens follow it."""
        return 1 + self.image_tokens

    @property
    def max_tokens(self) -> int:
        return PREFIX + self.max_frames * self.tokens_per_frame

    @classmethod
    def from_dict(cls, data: dict) -> "DVGFormerConfig":
        """The config a checkpoint stores. Fields added later take the value that gives the
        behaviour the checkpoint was trained with, not today's default."""
        return super().from_dict({"residual_motion": False, "residual_base": "previous", **data})


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with GELU between them (SPEC: GELU everywhere)."""
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers += [nn.Linear(a, b)] + ([nn.GELU()] if i < len(sizes) - 2 else [])
    return nn.Sequential(*layers)


class ImageTokenizer(nn.Module):
    """Cached DINOv2 and depth features of one frame → 45 tokens (the two branches added)."""

    def __init__(self, dino_dim: int, d: int, grid: tuple, scale_invariant_depth: bool = True,
                 depth_scale_m: float = 0.0):
        super().__init__()
        self.grid = tuple(grid)
        self.scale_invariant_depth = scale_invariant_depth and not depth_scale_m
        self.depth_scale_m = depth_scale_m
        self.dino = mlp([dino_dim, d, d])
        self.depth = nn.Sequential(nn.Conv2d(1, d, 3, padding=1), nn.GELU(),
                                   nn.Conv2d(d, d, 3, padding=1), nn.GELU(),
                                   nn.Conv2d(d, d, 3, padding=1))

    def scaled_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """(..., 5, 9) pooled depth as the branch reads it."""
        # Depth-Anything's output is relative (inverse) depth with an arbitrary scale per
        # image: divide by the image's mean so that only the shape of the map counts (the
        # release feeds it raw: off in its layout).
        if self.scale_invariant_depth:
            return depth / depth.mean((-2, -1), keepdim=True).abs().clamp_min(1e-20)
        if self.depth_scale_m:  # metric inverse depth (``ModelConfig.depth_scale_m``)
            return depth * self.depth_scale_m
        return depth

    def forward(self, dino: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """dino (..., 45, C), depth (..., 5, 9) → (..., 45, d)."""
        lead = depth.shape[:-2]
        z = self.depth(self.scaled_depth(depth).reshape(-1, 1, *self.grid)).flatten(2).transpose(1, 2)
        return self.dino(dino) + z.reshape(*lead, -1, z.shape[-1])


def gpt2(d: int, n_layer: int, n_head: int, n_positions: int, dropout: float):
    """A GPT-2 that reads ``inputs_embeds`` only: one-entry vocabulary, ``wpe`` zeroed
    and frozen (the positions are added before it, bi-level)."""
    from transformers import GPT2Config, GPT2Model

    config = GPT2Config(n_embd=d, n_layer=n_layer, n_head=n_head, n_positions=n_positions, vocab_size=1,
                        bos_token_id=0, eos_token_id=0, resid_pdrop=dropout, embd_pdrop=dropout,
                        attn_pdrop=dropout)
    model = GPT2Model(config)
    for table in (model.wpe, model.wte):
        table.weight.data.zero_()
        table.weight.requires_grad_(False)
    return model


class DVGFormer(nn.Module):
    kind = "dvgformer"

    def __init__(self, config: DVGFormerConfig):
        super().__init__()
        self.config = c = config
        d = c.hidden_size
        self.pose_tokenizer = mlp([c.pose_dim, d, d, d])
        self.motion_tokenizer = mlp([c.motion_dim, d, d, d])
        self.image_tokenizer = ImageTokenizer(c.dino_dim, d, c.image_grid,
                                              scale_invariant_depth=not c.release_layout,
                                              depth_scale_m=c.depth_scale_m)
        self.boa = nn.Parameter(torch.randn(d) * 0.02)
        self.fpv_embedding = nn.Embedding(3, d)  # 0 non-FPV, 1 FPV, 2 unknown (train.data.FPV_CODES)
        self.prefix_pe = nn.Parameter(torch.randn(PREFIX, d) * 0.02)
        self.frame_pe = nn.Embedding(c.max_frames, d // 2)
        self.sub_pe = nn.Embedding(c.tokens_per_frame, d - d // 2)
        self.embed_ln = nn.LayerNorm(d)
        self.transformer = gpt2(d, c.n_layer, c.n_head, c.max_tokens, c.dropout)
        self.head = nn.Linear(d, c.motion_dim)
        if c.residual_motion:  # the correction starts at zero: an untrained model copies the previous motion
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        if c.boa_sees_depth:
            cells = c.image_grid[0] * c.image_grid[1]
            self.depth_view = mlp([cells, d, d])
            nn.init.zeros_(self.depth_view[-1].weight)
            nn.init.zeros_(self.depth_view[-1].bias)
        if c.anticipation_frames:
            self.anticipation_head = nn.Linear(d, c.motion_dim)
            nn.init.zeros_(self.anticipation_head.weight)
            nn.init.zeros_(self.anticipation_head.bias)
        # training windows per drone-type code: an embedding never trained is not used at
        # inference (``train.infer`` falls back to "unknown")
        self.register_buffer("fpv_seen", torch.zeros(3, dtype=torch.long))

    # -- tokens --------------------------------------------------------------------------
    def position(self, frame: torch.Tensor, sub: torch.Tensor) -> torch.Tensor:
        """Bi-level positional embedding of tokens at (frame, sub-frame) indices."""
        frame, sub = torch.broadcast_tensors(frame, sub)
        f, s = self.frame_pe(frame), self.sub_pe(sub)
        if f.shape[-1] == s.shape[-1]:
            return torch.stack([f, s], -1).flatten(-2)  # interleaved: f0 s0 f1 s1 …
        return torch.cat([f, s], -1)

    def prefix_tokens(self, noise: torch.Tensor, fpv: torch.Tensor) -> torch.Tensor:
        """(B, 2, d): ``<Cond>`` and ``<FPV>``, positioned. The noise goes in as drawn: a
        standard normal vector already has the scale of a normalised token. In the
        release's layout the order is ``[<FPV>, <Cond>]`` and both are LayerNorm'd
        (``prefix_pe`` rows keep their roles: row 0 ``<Cond>``, row 1 ``<FPV>``)."""
        fpv_token = self.fpv_embedding(fpv)
        noise = noise.to(fpv_token.dtype)
        if self.config.release_layout:
            return self.embed_ln(torch.stack([fpv_token, noise], 1)) + self.prefix_pe[[1, 0]]
        return torch.stack([noise, self.embed_ln(fpv_token)], 1) + self.prefix_pe

    def boa_tokens(self, previous: torch.Tensor | None, lead: tuple, depth: torch.Tensor | None = None) -> torch.Tensor:
        """(*lead, d) ``<BoA>`` inputs: the learned token, plus the embedded previous motion
        (*lead, 6) with residual motions, plus the frame's depth grid (*lead[:-1], 5, 9)
        with ``boa_sees_depth``."""
        x = self.boa.expand(*lead, -1)
        if self.config.residual_motion:
            x = x + self.motion_tokenizer(previous)
        if self.config.boa_sees_depth:
            view = self.depth_view(self.image_tokenizer.scaled_depth(depth).flatten(-2))
            x = x + view.reshape(*lead, -1)
        return x

    def frame_tokens(self, pose, dino, depth, motion, first_frame: int = 0) -> torch.Tensor:
        """(B, T, 52, d) for T frames: pose (B, T, 7), dino (B, T, 45, C), depth
        (B, T, 5, 9), motion (B, T, 5, 6) normalised. Frame t sits at ``first_frame + t``."""
        B, T = pose.shape[:2]
        previous = previous_motions(motion)[:, :, :1] if self.config.residual_motion else None
        parts = [self.pose_tokenizer(pose).unsqueeze(2), self.image_tokenizer(dino, depth),
                 self.boa_tokens(previous, (B, T, 1), depth), self.motion_tokenizer(motion)]
        x = self.embed_ln(torch.cat(parts, 2))
        frame = torch.arange(first_frame, first_frame + T, device=x.device)
        sub = torch.arange(self.config.tokens_per_frame, device=x.device)
        return x + self.position(frame[:, None], sub[None, :])

    def partial_frame_tokens(self, t: int, pose=None, dino=None, depth=None, motion=None, k: int = 0,
                             previous=None):
        """Tokens of frame ``t`` one piece at a time, for decoding: the first 47
        (pose, image, ``<BoA>``; ``previous`` (B, 6) the motion before the frame, with
        residual motions) when ``pose`` is given, else motion token ``k`` (B, 1, d)."""
        device = self.boa.device
        if pose is not None:
            B = pose.shape[0]
            x = torch.cat([self.pose_tokenizer(pose)[:, None], self.image_tokenizer(dino, depth),
                           self.boa_tokens(None if previous is None else previous[:, None], (B, 1), depth)], 1)
            sub = torch.arange(self.config.boa_index + 1, device=device)
        else:
            x = self.motion_tokenizer(motion)[:, None]
            sub = torch.tensor([self.config.boa_index + 1 + k], device=device)
        return self.embed_ln(x) + self.position(torch.full_like(sub, t), sub)

    # -- backbone ------------------------------------------------------------------------
    def run(self, x: torch.Tensor, cache=None, use_cache: bool = False):
        """GPT-2 over token embeddings; returns (hidden, cache)."""
        out = self.transformer(inputs_embeds=x, cache=cache, use_cache=use_cache)
        return out.last_hidden_state, out.cache

    def predict(self, hidden: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """The motions predicted at ``hidden`` (…, d): the head's output, plus ``previous``
        (…, 6), the motion before each, with residual motions."""
        out = self.head(hidden).float()
        if self.config.residual_motion:
            if previous is None:
                raise ValueError("residual_motion: predict needs the previous motions")
            out = out + previous.float()
        return out

    # -- training ------------------------------------------------------------------------
    def forward(self, batch: dict) -> dict:
        """Teacher-forced predictions and the masked L1.

        Returns ``pred`` (B, T, 5, 6), ``err_sum`` (Σ |pred − target| over the components
        that count: ``loss_mask``), ``count`` (how many components count: real motions × 6
        less the masked translations) and ``loss`` = err_sum / count."""
        c = self.config
        hidden, read = self.frame_hidden(batch)
        # <BoA> predicts a^0, a^k predicts a^{k+1}: the 5 outputs before the last token;
        # with residual motions each is the correction to the motion before it
        previous = motion_base(read, c.residual_base) if c.residual_motion else None
        pred = self.predict(hidden[:, :, c.boa_index:c.boa_index + c.motions_per_frame], previous)
        mask = loss_mask(batch, c.motion_dim)
        out = masked_l1(pred, batch["motion"], mask, batch.get("loss_weight"))
        if c.anticipation_frames and self.training:
            out["anticipation_l1"], anticipation_sum = self.anticipation_l1(hidden[:, :, c.boa_index], read,
                                                                             batch["motion"], mask)
            # each frame's target stands for its K motions: with weight 1 the mean anticipation
            # L1 counts as much as the mean motion L1
            out["err_sum"] = out["err_sum"] + c.anticipation_weight * c.motions_per_frame * anticipation_sum
            out["loss"] = out["err_sum"] / out["count"].clamp_min(1)
        return out

    def frame_hidden(self, batch: dict):
        """(B, T, 52, d) the backbone's outputs at every frame token, teacher-forced, and the
        motions it read."""
        B, T = batch["pose"].shape[:2]
        read = batch.get("motion_input", batch["motion"])  # what it reads; `motion` is the target
        frames = self.frame_tokens(batch["pose"], batch["dino"], batch["depth"], read)
        x = torch.cat([self.prefix_tokens(batch["noise"], batch["fpv"]), frames.flatten(1, 2)], 1)
        hidden, _ = self.run(x)
        return hidden[:, PREFIX:].reshape(B, T, self.config.tokens_per_frame, -1), read

    def anticipation(self, boa_hidden: torch.Tensor, read: torch.Tensor) -> torch.Tensor:
        """(B, T, 6) the anticipation head's guess of each frame's ``future_mean``."""
        return self.anticipate(boa_hidden, previous_motions(read)[:, :, 0])

    def anticipate(self, boa_hidden: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """(…, 6) the anticipation head's guess at ``<BoA>`` outputs (…, d), ``previous`` (…, 6)
        the motion before each frame (its base with residual motions)."""
        out = self.anticipation_head(boa_hidden).float()
        return out + previous.float() if self.config.residual_motion else out

    def anticipation_l1(self, boa_hidden: torch.Tensor, read: torch.Tensor, motion: torch.Tensor,
                        mask: torch.Tensor):
        """(mean L1, Σ |error|) of the anticipation head at ``<BoA>`` (B, T, d) against
        ``future_mean`` of the target motions (``anticipation_frames``), over the counted
        components."""
        target, counts = future_mean(motion, mask, self.config.anticipation_frames)
        guess = self.anticipation(boa_hidden, read)
        total = torch.where(counts, (guess - target).abs(), 0.0).sum()
        return total / counts.sum().clamp_min(1), total

    def count_targets(self, batch: dict) -> torch.Tensor:
        """What ``forward``'s ``count`` will be, without running it (loss normalisation
        across accumulation steps and processes)."""
        return weighted_count(loss_mask(batch, self.config.motion_dim), batch.get("loss_weight"))


def previous_motions(motion: torch.Tensor) -> torch.Tensor:
    """(B, T, K, 6) motions of a window → the motion before each one: a_t^{k-1} within a
    frame, a_{t-1}^{K-1} at k = 0, zero (the normalised mean motion) before the first."""
    B, T, K, D = motion.shape
    flat = motion.reshape(B, T * K, D)
    return torch.cat([flat.new_zeros(B, 1, D), flat[:, :-1]], 1).reshape(B, T, K, D)


def motion_base(motion: torch.Tensor, kind: str = "previous") -> torch.Tensor:
    """(B, T, K, 6) motions of a window → what a residual prediction of each adds its
    correction to: ``previous``, the motion before it (``previous_motions``); ``linear``,
    2 a₋₁ − a₋₂ from the two before it in the window, the motion before for the window's
    second motion and zero for its first (``train.reference``'s ``linear`` predictor)."""
    previous = previous_motions(motion)
    if kind == "previous":
        return previous
    if kind != "linear":
        raise ValueError(f"residual_base: 'previous' or 'linear', got {kind!r}")
    B, T, K, _ = motion.shape
    index = torch.arange(T * K, device=motion.device).reshape(1, T, K, 1)  # the motion's place in its window
    return torch.where(index >= 2, 2 * previous - previous_motions(previous), previous)


def next_base(context: list[torch.Tensor], kind: str = "previous") -> torch.Tensor | None:
    """``motion_base`` for the next motion of a window decoded one motion at a time:
    ``context`` the window's motions so far, each (B, 6); None when there are none (the
    caller's zero)."""
    if not context:
        return None
    if kind == "previous" or len(context) == 1:
        return context[-1]
    return 2 * context[-1] - context[-2]


def future_mean(motion: torch.Tensor, mask: torch.Tensor, frames: int):
    """(B, T, K, 6) target motions and their loss mask → (B, T, 6) the mean of the H·K
    motions from each frame's first (a_t^0 … a_{t+H−1}^{K−1}, H = ``frames``) and (B, T, 6)
    where it counts: every one of them counted in that component, all within the window."""
    B, T, K, D = motion.shape
    flat = torch.where(mask, motion.float(), 0.0).reshape(B, T * K, D)
    zero = flat.new_zeros(B, 1, D)
    total = torch.cat([zero, flat.cumsum(1)], 1)
    counted = torch.cat([zero, mask.reshape(B, T * K, D).float().cumsum(1)], 1)
    start = torch.arange(T, device=motion.device) * K
    end = start + frames * K
    inside = end <= T * K
    end = end.clamp(max=T * K)
    n = frames * K
    full = (counted[:, end] - counted[:, start] == n) & inside[None, :, None]
    return (total[:, end] - total[:, start]) / n, full


def loss_mask(batch: dict, motion_dim: int) -> torch.Tensor:
    """(…, 5, motion_dim) bool: which motion components count in the loss. A batch from
    ``train.data`` carries it (``loss_mask``: padding and unobservable translation out); one
    without it (built by hand) counts every component of its real motions."""
    if "loss_mask" in batch:
        return batch["loss_mask"]
    mask = batch["motion_mask"]
    return mask[..., None].expand(*mask.shape, motion_dim)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
              weight: torch.Tensor | None = None) -> dict:
    """L1 over the components ``mask`` (shaped like ``pred``) lets count: the others (padding,
    unobservable translation) add nothing to the sum or the count, whatever their target
    holds (``where``, not a product, so that even a NaN target stays out). ``weight``
    (shaped like ``pred`` without its last axis): how many times each motion counts
    (``train.data``'s ``loss_weight``); then ``count`` is the weighted count and ``loss``
    the weighted mean."""
    err = (pred - target.float()).abs()
    if weight is not None:
        err = err * weight[..., None]
    err_sum = torch.where(mask, err, 0.0).sum()
    count = weighted_count(mask, weight)
    return {"pred": pred, "err_sum": err_sum, "count": count, "loss": err_sum / count.clamp_min(1)}


def weighted_count(mask: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """How many components ``mask`` lets count, each counted ``weight`` times (per motion)."""
    if weight is None:
        return mask.sum()
    return torch.where(mask, weight[..., None].float(), 0.0).sum()


def parameter_count(model: nn.Module, trainable: bool = True) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable)
