"""Training windows from the final manifest (README "Final manifest").

A *window* is up to 10 s of one trajectory: ``frames`` = 30 images at 3 fps, each with its
pose and the 5 motions (15 fps) that follow it, 150 motions in all. A trajectory shorter
than 10 s gives a padded window; ``frame_mask`` / ``motion_mask`` say what is real. A
longer one gives a window at a random image (training) or consecutive windows (validation),
its poses re-referenced to the window's first pose, as chunked generation does.

Everything here is array indexing over the whole manifest held in memory (one row per
15-fps frame): a batch is built by one gather, with no Python loop over frames or
samples. Randomness (window start, flip, ``<Cond>`` noise, RT-1 target frames) comes in
as arrays (``draw``) so that the trainer can draw them for a *global* batch from a seed
and the step number and give each process its slice: resume and DDP then see the same
numbers as one uninterrupted process.

Augmentation: the horizontal flip of ``poses.path.flip_horizontal`` on poses and
motions, with the feature of the mirrored image (the feature cache holds both).

Loss mask: ``loss_mask`` (B, T, 5, 6) says which motion *components* count in the L1.
Steps from or to an interpolated frame (a pose SfM did not measure) count nowhere
(``mask_interpolated_steps``).
With ``surprise_weight`` > 0 or ``first_motion_weight`` ≠ 1, training batches also carry
``loss_weight`` (B, T, 5): how many times each motion counts (``DataConfig``). With
``history_noise`` > 0 they carry ``motion_input`` (B, T, 5, 6): the motions DVGFormer
reads, perturbed, while ``motion`` stays the target.
Padding counts nowhere (as ``motion_mask``); on a trajectory whose manifest row says
``translation_observable = false`` (a pan or hover kept by ukf-threshold's
``unobservable = "mark"``: rotations sound, positions SfM could not know) the translation
components ``vx vy vz`` do not count and the rotation ones ``wx wy wz`` do.
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np
import torch

from pipeline.config import bounded
from dataset.reader import Manifest  # noqa: F401  (re-exported: the reader lives with the manifest)
from dataset.schema import MOTION_COLUMNS
from poses.path import flip_horizontal, relative_to
from poses.quaternion import canonical
from train.geometry import canonical as torch_canonical

TRANSLATION_COMPONENTS = np.isin(MOTION_COLUMNS, ("vx", "vy", "vz"))
"""Which of a motion's 6 components are translation (v, camera frame); the rest are the
rotation ω. A flip only negates components, so this split is the same after it."""


@dataclass
class DataConfig:
    frames: int = 30
    """Images per window (10 s at 3 fps), the model's context."""
    motions_per_frame: int = 5
    """15-fps motions per 3-fps image."""
    flip_prob: float = 0.5
    """Probability of the horizontal flip (images, poses and motions together)."""
    position_scale: float = 0.02
    """Pose tokens see positions × this: mean speed is ≈ 1 unit per 15-fps frame, so a
    10-s window spans ≈ 150 units; scaled, about ±3."""
    val_fraction: float = 0.1
    """Share of *videos* held out for validation (all clips of a video on one side)."""
    targets_per_window: int = 8
    """RT-1 baseline: frames per window used as training targets (each is one 2-s context)."""
    mask_interpolated_steps: bool = True
    """Leave the motions of steps that start or end at an interpolated frame (a pose SfM
    did not measure, the frame table's ``interpolated``) out of the loss: an interpolated
    step describes the interpolator, not the flight. They stay in the model's input. Off:
    they count like measured ones (the behaviour before the switch)."""
    mask_unobservable_translation: bool = True
    """Leave the translation components (vx vy vz) of trajectories with
    ``translation_observable = false`` out of the loss, keeping their rotations (ωx ωy ωz).
    Such rows are pans/hovers kept by ukf-threshold ``unobservable = "mark"``: SfM could not
    measure their positions, so their velocities are noise. Off: every real motion counts
    in full, whatever the manifest says (the behaviour before the column existed)."""
    surprise_weight: float = bounded(0.0, ge=0)
    """Training only: extra L1 weight on the motions that depart from linear extrapolation
    along their trajectory. A motion counts 1 + surprise_weight × min(s, 1) times, s being
    its largest component of |a − (2a₋₁ − a₋₂)| in units of the dataset's motion std (0 for
    a trajectory's first two). Why: nearly every 15-fps step continues the two before it
    (s < 0.3 on 97 % of the 1,600-flight set's steps), so a model trained on the plain L1
    learns to extrapolate and can ignore the few steps where a flight starts to turn or
    climb away from something (issue 19). 0: every motion counts once. Validation and the
    reference predictors never weight."""
    first_motion_weight: float = bounded(1.0, ge=1)
    """Training only: how many times each window's first motion counts in the L1 (1: like
    every other). It is the one motion predicted with no motion history, from the pose
    and the images alone, which is what a closed-loop episode's first step must do.
    Why: the reactive flights decide which way to turn around a wall in their first frame
    (median onset 0.5 frames on the 3,200-flight set W2); every later motion of a window
    continues the turn already in its history. One motion in 150 is too little loss to
    learn the decision from: a model trained without this predicts ≈ 0 there, while a
    linear probe of the first frame's rendered depth tells the open side in 99 % of
    W2's validation wall flights (docs/TRAINING-RUN.md, session 14). With
    ``surprise_weight`` the two multiply. Validation and the reference predictors never weight."""
    history_noise: float = bounded(0.0, ge=0)
    """Training only, DVGFormer: the motions the model *reads* (its motion tokens, the
    ``<BoA>`` token's previous motion and the residual base) get a Gaussian random walk
    along the window whose std reaches this (motion-std units) at the window's last motion;
    the targets stay the flight's. Why: every training flight continues smoothly at one
    speed, so a model that only ever reads true histories never learns to pull a drifting
    one back, and in closed loop its own small errors add up (docs/TRAINING-RUN.md: kept
    checkpoints of one run sink or climb 20 m in 10 s and speed up 2–3×). Noise in the
    history teaches the correction to undo it (as DART does for the states of behaviour
    cloning). 0: the model reads the true motions. Validation is never perturbed."""


@dataclass
class Normalizer:
    """How raw poses and motions become model inputs and targets (saved with a model)."""
    motion_mean: list
    motion_std: list
    position_scale: float = 0.02

    @classmethod
    def from_stats(cls, stats: dict, position_scale: float) -> "Normalizer":
        if stats.get("motion_columns", list(MOTION_COLUMNS)) != list(MOTION_COLUMNS):
            raise ValueError(f"stats.json motion columns {stats.get('motion_columns')} != {MOTION_COLUMNS}")
        std = np.maximum(np.asarray(stats["motion_std"], float), 1e-4)  # a constant column
        return cls(list(map(float, stats["motion_mean"])), list(map(float, std)), position_scale)

    def normalise_motions(self, m):
        mean, std = np.asarray(self.motion_mean), np.asarray(self.motion_std)
        if isinstance(m, torch.Tensor):
            mean, std = m.new_tensor(mean), m.new_tensor(std)
        return (m - mean) / std

    def denormalise_motions(self, m):
        mean, std = np.asarray(self.motion_mean), np.asarray(self.motion_std)
        if isinstance(m, torch.Tensor):
            mean, std = m.new_tensor(mean), m.new_tensor(std)
        return m * std + mean

    def pose_tokens(self, positions, quats):
        """(…, 7) pose-token input: scaled position and the quaternion with w ≥ 0."""
        if isinstance(positions, torch.Tensor):
            return torch.cat([positions * self.position_scale, torch_canonical(quats)], -1)
        return np.concatenate([positions * self.position_scale, canonical(quats)], -1)

    def to_dict(self) -> dict:
        return asdict(self)


def video_split(video_ids: list[str], val_fraction: float) -> set[str]:
    """The validation videos: those whose id hashes below ``val_fraction``. A hash, not a
    shuffle, so a video stays on its side when the dataset grows. At least one video on
    each side when there are two or more and ``val_fraction`` > 0."""
    videos = sorted(set(video_ids))
    if val_fraction <= 0 or len(videos) < 2:
        return set()
    h = {v: int(hashlib.sha256(v.encode()).hexdigest()[:12], 16) / 16 ** 12 for v in videos}
    val = {v for v in videos if h[v] < val_fraction}
    if not val:
        val = {min(videos, key=h.get)}
    if len(val) == len(videos):
        val.discard(max(videos, key=h.get))
    return val


class WindowDataset:
    """Windows of one split (``train``, ``val`` or ``all``) of a manifest.

    ``features`` is a ``train.features.FeatureTable`` whose rows follow
    ``manifest.image_sha256`` (or None: batches then carry ``image_id`` only)."""

    def __init__(self, manifest: Manifest, split: str, config: DataConfig, normalizer: Normalizer,
                 features=None, noise_dim: int = 384):
        self.m, self.config, self.norm, self.features, self.noise_dim = manifest, config, normalizer, features, noise_dim
        if config.motions_per_frame != manifest.motions_per_image:
            raise ValueError(f"data.motions_per_frame = {config.motions_per_frame}, but {manifest.dir} has an image "
                             f"every {manifest.motions_per_image} frames (stats.json motions_per_image)")
        val = video_split(list(manifest.video_id), config.val_fraction)
        in_val = np.isin(manifest.video_id, list(val))
        keep = {"train": ~in_val, "val": in_val, "all": np.ones(len(manifest), bool)}[split]
        trajectories = np.flatnonzero(keep)
        self.split = split
        if split == "train":  # one window per trajectory per epoch, its start drawn per step
            self.window_traj = trajectories
            self.window_start = np.full(len(trajectories), -1)
        else:  # consecutive windows covering each trajectory, for a fixed validation set
            counts = -(-manifest.n_images[trajectories] // config.frames)
            self.window_traj = np.repeat(trajectories, counts)
            self.window_start = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) * config.frames
        self.videos = sorted(set(manifest.video_id[trajectories]))
        # trajectories of this split whose row says translation_observable = false, and of
        # those the ones whose translation loss is masked (all of them, or none when off)
        self.unobservable_trajectories = int((~manifest.translation_observable[trajectories]).sum())
        self.translation_masked_trajectories = (self.unobservable_trajectories
                                                if config.mask_unobservable_translation else 0)

    def __len__(self) -> int:
        return len(self.window_traj)

    def fpv_counts(self) -> list[int]:
        """Windows per drone-type code: which ``<FPV>`` embeddings get trained."""
        return np.bincount(self.m.fpv[self.window_traj], minlength=3).tolist()

    def draw(self, rng: np.random.Generator, n: int, train: bool = True) -> dict:
        """The random numbers for ``n`` samples (one global batch)."""
        out = {"start_u": rng.random(n), "flip": (rng.random(n) < self.config.flip_prob) & train,
               "noise": rng.standard_normal((n, self.noise_dim)).astype(np.float32),
               "target_u": rng.random((n, self.config.targets_per_window))}
        if train and self.config.history_noise > 0:  # drawn last: runs without it keep their streams
            steps = self.config.frames * self.config.motions_per_frame
            out["history_steps"] = rng.standard_normal((n, steps, 6)).astype(np.float32)
        return out

    def batch(self, indices, random: dict | None = None) -> dict:
        """The tensors of windows ``indices`` (B,) with ``random`` from ``draw``. Without it
        (validation): the windows' own starts, no flip, zero noise, and every frame an
        RT-1 target, so that both models are scored on the same motions."""
        c, m = self.config, self.m
        idx = np.asarray(indices, np.int64)
        B, T, K = len(idx), c.frames, c.motions_per_frame
        if random is None:
            random = {"start_u": np.zeros(B), "flip": np.zeros(B, bool),
                      "noise": np.zeros((B, self.noise_dim), np.float32), "target_u": None}
        traj = self.window_traj[idx]
        n_frames, n_images = m.n_frames[traj], m.n_images[traj]
        start = self.window_start[idx]
        drawn = np.floor(random["start_u"] * np.maximum(n_images - T + 1, 1)).astype(np.int64)
        start = np.where(start < 0, drawn, start)  # first image of the window

        local = start[:, None] * K + np.arange(T * K)[None]  # (B, T·K) frame in its trajectory
        valid = local < n_frames[:, None]
        row = m.offset[traj][:, None] + np.where(valid, local, 0)
        motion = m.motion[row]  # (B, T·K, 6)
        motion_mask = valid & ~np.isnan(motion).any(-1)
        image_row, frame_mask = row[:, ::K], valid[:, ::K]  # (B, T)

        origin = m.offset[traj] + start * K  # the window's first pose: what its poses are relative to
        positions, quats = relative_to(m.position[origin], m.quat[origin], m.position[image_row], m.quat[image_row])

        flip = np.asarray(random["flip"], bool)
        v, w = motion[..., :3], motion[..., 3:]
        fp, fq, fv, fw = flip_horizontal(positions, quats, v, w)
        f3 = flip[:, None, None]
        positions, quats = np.where(f3, fp, positions), np.where(f3, fq, quats)
        motion = np.concatenate([np.where(f3, fv, v), np.where(f3, fw, w)], -1)

        motion = np.where(motion_mask[..., None], self.norm.normalise_motions(np.nan_to_num(motion)), 0.0)
        # which components count in the L1: real motions only, and no translation where SfM
        # could not observe it (the flip above only negated components: the split still holds)
        translation_counts = m.translation_observable[traj] | (not c.mask_unobservable_translation)  # (B,)
        counted = ~TRANSLATION_COMPONENTS[None] | translation_counts[:, None]  # (B, 6)
        loss_mask = motion_mask[..., None] & counted[:, None]  # (B, T·K, 6)
        if c.mask_interpolated_steps:  # a step from or to a pose SfM did not measure
            next_row = np.minimum(row + 1, len(m.interpolated) - 1)
            loss_mask &= ~(m.interpolated[row] | m.interpolated[next_row])[..., None]
        weighted = random["target_u"] is not None and (c.surprise_weight > 0 or c.first_motion_weight != 1)
        if weighted:  # training batches only
            weight = 1.0 + c.surprise_weight * np.minimum(self.surprise(row, local, motion_mask), 1.0)
            weight[:, 0] *= c.first_motion_weight
        pose = np.where(frame_mask[..., None], self.norm.pose_tokens(positions, quats), 0.0)
        image_id = np.where(frame_mask, m.image_id[image_row], -1)

        n_valid = frame_mask.sum(1)[:, None]
        if random["target_u"] is None:  # every frame (padding has no real motion: no loss)
            targets = np.broadcast_to(np.arange(T), (B, T)).copy()
        else:
            targets = np.minimum(np.floor(random["target_u"] * n_valid), n_valid - 1).astype(np.int64)
        out = {
            "pose": torch.from_numpy(pose.astype(np.float32)),                       # (B, T, 7)
            "motion": torch.from_numpy(motion.reshape(B, T, K, 6).astype(np.float32)),  # (B, T, 5, 6)
            "motion_mask": torch.from_numpy(motion_mask.reshape(B, T, K)),          # (B, T, 5)
            "loss_mask": torch.from_numpy(loss_mask.reshape(B, T, K, 6)),            # (B, T, 5, 6)
            "frame_mask": torch.from_numpy(frame_mask),                              # (B, T)
            "fpv": torch.from_numpy(m.fpv[traj]),                                    # (B,)
            "noise": torch.from_numpy(np.asarray(random["noise"], np.float32)),     # (B, d)
            "image_id": torch.from_numpy(image_id),                                  # (B, T)
            "flip": torch.from_numpy(flip),
            "targets": torch.from_numpy(targets),                                    # (B, K) RT-1
        }
        if weighted:
            out["loss_weight"] = torch.from_numpy(weight.reshape(B, T, K).astype(np.float32))  # (B, T, 5)
        if random.get("history_steps") is not None and c.history_noise > 0:  # training batches only
            walk = np.cumsum(random["history_steps"], 1) * (c.history_noise / np.sqrt(T * K))
            read = np.where(motion_mask[..., None], motion + walk, 0.0)
            out["motion_input"] = torch.from_numpy(read.reshape(B, T, K, 6).astype(np.float32))  # (B, T, 5, 6)
        if self.features is not None:
            out["dino"], out["depth"] = self.features.gather(out["image_id"], out["flip"])
        return out

    def surprise(self, row: np.ndarray, local: np.ndarray, motion_mask: np.ndarray) -> np.ndarray:
        """(B, T·K): how far each motion departs from linear extrapolation of the two before
        it in its trajectory, max over components, in motion-std units; 0 where there are not
        two real motions before it. A flip only negates components: the same before and after."""
        m = self.m
        # gather the batch's rows first: no copy of the whole manifest per batch
        a, a1, a2 = (m.motion[r] for r in (row, np.maximum(row - 1, 0), np.maximum(row - 2, 0)))
        known = motion_mask & (local >= 2) & ~np.isnan(a1).any(-1) & ~np.isnan(a2).any(-1)
        departure = np.abs(np.nan_to_num(a - 2 * a1 + a2)) / np.asarray(self.norm.motion_std)
        return np.where(known, departure.max(-1), 0.0)
