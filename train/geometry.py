"""Pose maths in torch, batched, for training windows and generation.

The conventions are ``poses.path``'s (SPEC §1): quaternions (w, x, y, z), camera→world;
a local motion ``(v, ω)`` moves the pose ``(p, q)`` to ``(p + R(q) v, exp(R(q) ω) ⊗ q)``.

``poses.path.integrate`` does that one step at a time in a Python loop, which is right
for a policy rollout (one step per call) and what the release did for whole paths ("way
too slow"). Here the loop disappears: ``exp(R(q) ω) ⊗ q = q ⊗ exp(ω)``, so the
orientation after k steps is the running product ``q0 ⊗ exp(ω0) ⊗ … ⊗ exp(ω_{k-1})`` —
an associative scan (log2 N batched products) — and positions are a cumulative sum of
the rotated velocities.
"""
from __future__ import annotations

import torch


def qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def qconj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def qexp(rotvec: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) → unit quaternion (..., 4)."""
    angle = rotvec.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(θ/2)/θ → 1/2 as θ → 0; the series avoids 0/0 without a branch per element
    k = torch.where(angle > 1e-6, torch.sin(half) / angle.clamp_min(1e-12), 0.5 - angle * angle / 48)
    return torch.cat([torch.cos(half), k * rotvec], -1)


def rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R(q) v for (..., 4) unit quaternions and (..., 3) vectors."""
    w, u = q[..., :1], q[..., 1:]
    t = 2 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def canonical(q: torch.Tensor) -> torch.Tensor:
    """q with w ≥ 0 (q and −q are one rotation; the pose tokenizer sees one of them)."""
    return torch.where(q[..., :1] < 0, -q, q)


def cumulative_qmul(q: torch.Tensor) -> torch.Tensor:
    """Running products ``q_0 ⊗ q_1 ⊗ … ⊗ q_k`` along dim -2 of (..., N, 4):
    Hillis–Steele scan, log2 N batched products instead of N sequential ones."""
    out, shift = q, 1
    n = q.shape[-2]
    while shift < n:
        head, tail = out[..., :shift, :], out[..., shift:, :]
        out = torch.cat([head, qmul(out[..., :-shift, :], tail)], -2)
        shift *= 2
    return out


def integrate(position0: torch.Tensor, quat0: torch.Tensor, v_local: torch.Tensor,
              w_local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The path local motions drive from a start pose; ``poses.path.integrate`` batched.

    position0 (..., 3), quat0 (..., 4), v_local / w_local (..., N, 3) → positions
    (..., N+1, 3) and unit quaternions (..., N+1, 4), the start pose included."""
    steps = qexp(w_local)
    quats = cumulative_qmul(torch.cat([quat0.unsqueeze(-2), steps], -2))
    quats = quats / quats.norm(dim=-1, keepdim=True)
    world_v = rotate(quats[..., :-1, :], v_local)
    positions = torch.cat([position0.unsqueeze(-2), position0.unsqueeze(-2) + world_v.cumsum(-2)], -2)
    return positions, quats


def rereference(positions: torch.Tensor, quats: torch.Tensor, origin_p: torch.Tensor,
                origin_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses relative to an origin pose: ``R0ᵀ (p − p0)``, ``q0⁻¹ ⊗ q`` (SPEC §1).
    Used for windows that start after frame 0 and for chunked generation; local motions
    do not change."""
    inv = qconj(origin_q).unsqueeze(-2)
    return rotate(inv, positions - origin_p.unsqueeze(-2)), qmul(inv.expand_as(quats), quats)
