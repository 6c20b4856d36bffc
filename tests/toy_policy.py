"""A learned policy in one module and one registration (docs/ARCHITECTURE.md, "Where to add
things"): the smallest model `pipeline train` trains and `pipeline evaluate` flies — a
linear map from the newest frame's pooled image features to its motions."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from train.model import ModelConfig, loss_mask, masked_l1
from train.registry import register_model


@dataclass
class ToyConfig(ModelConfig):
    """The shared fields are enough here."""


class ToyPolicy(nn.Module):
    kind = "linear_toy"

    def __init__(self, config: ToyConfig):
        super().__init__()
        self.config = config
        self.head = nn.Linear(config.dino_dim + 45, config.motions_per_frame * config.motion_dim)
        self.register_buffer("fpv_seen", torch.zeros(3, dtype=torch.long))  # what the trainer fills in

    def predict(self, dino: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """(..., 45, C), (..., 5, 9) → (..., K, 6) normalised motions."""
        x = torch.cat([dino.mean(-2), depth.flatten(-2)], -1)
        return self.head(x).unflatten(-1, (self.config.motions_per_frame, self.config.motion_dim))

    def forward(self, batch: dict) -> dict:
        return masked_l1(self.predict(batch["dino"], batch["depth"]), batch["motion"],
                         loss_mask(batch, self.config.motion_dim))

    def count_targets(self, batch: dict) -> torch.Tensor:
        return loss_mask(batch, self.config.motion_dim).sum()

    def make_decoder(self, normalizer, noise, fpv, use_cache):
        return ToyDecoder(self)


class ToyDecoder:
    def __init__(self, model: ToyPolicy):
        self.model = model

    @torch.inference_mode()
    def step(self, position, quat, dino, depth) -> torch.Tensor:
        return self.model.predict(dino, depth)


register_model("linear_toy", ToyConfig, ToyPolicy)
