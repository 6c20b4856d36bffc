"""Generating camera paths: auto-regressive decoding, chunking, and the simulator's Policy.

DVGFormer decodes a frame in six transformer calls: the frame's pose, 45 image tokens and
``<BoA>`` together (one prefill; the previous frame's last motion token rides along),
then one call per motion token. With the KV cache each call attends over the cached keys
and values of everything before it, instead of re-running the whole sequence
(``use_cache=False`` does that, as the reference the tests and ``bench/inference.py``
compare against).

Paths longer than the 10-s context are made by chunking (release: chunk 30 frames,
step 15): when a 31st frame comes, the context drops its first 15 frames, the poses of
the rest are re-referenced to the new first frame (the model only ever saw windows that
start at the origin), and the cache is rebuilt from those 15 frames in one prefill. The
path itself is never restarted: motions are local, and the world path is their
integration from the episode's start (``train.geometry.integrate``, vectorised).

``LearnedPolicy`` wraps either model as ``sim.policy.Policy`` (``reset`` /
``select_action``, duck-typed): per observation it runs the frozen backbones
(``train.features.FeatureExtractor``), decodes five motions and returns them in the
manifest's units.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from train.baseline import RT1Baseline
from dataset.images import JPEG_QUALITY, depth_map
from dataset.images import observation as image_observation
from dataset.schema import IMAGE_SIZE, MOTIONS_PER_IMAGE
from train.checkpoint import CheckpointError
from train.checkpoint import load_model as load_checkpoint_folder
from dataset.reader import FPV_CODES
from train.data import Normalizer
from train.geometry import integrate, rereference
from train.model import DVGFormer, next_base

CHUNK_STEP = 15
"""Frames dropped from the context when it is full (release: chunk 30, step 15)."""


def _buffer_layer():
    from transformers.cache_utils import DynamicLayer

    class BufferLayer(DynamicLayer):
        """A ``DynamicLayer`` whose keys and values are views of a buffer that grows by
        doubling: an update writes the new tokens in place. ``DynamicLayer`` concatenates
        the whole cache on every call — at 10 s of context that copy was more than half of
        a decoding call's CPU time."""

        def lazy_initialization(self, key_states, value_states):
            super().lazy_initialization(key_states, value_states)
            self.length = 0
            self._k = self._v = None

        def update(self, key_states, value_states, *args, **kwargs):
            if not self.is_initialized:
                self.lazy_initialization(key_states, value_states)
            n = self.length + key_states.shape[-2]
            if self._k is None or n > self._k.shape[-2]:
                B, H, _, D = key_states.shape
                size = max(n, 2 * (0 if self._k is None else self._k.shape[-2]), 64)
                k, v = key_states.new_empty(B, H, size, D), value_states.new_empty(B, H, size, D)
                if self.length:
                    k[..., :self.length, :] = self._k[..., :self.length, :]
                    v[..., :self.length, :] = self._v[..., :self.length, :]
                self._k, self._v = k, v
            self._k[..., self.length:n, :] = key_states
            self._v[..., self.length:n, :] = value_states
            self.length = n
            self.keys, self.values = self._k[..., :n, :], self._v[..., :n, :]
            return self.keys, self.values

        def crop(self, tokens_to_remove: int) -> None:
            super().crop(tokens_to_remove)
            if self.is_initialized and self._k is not None:
                self.length = self.keys.shape[-2]

        def batch_select_indices(self, indices: torch.Tensor) -> None:
            """Keep only these rows of the batch (episodes that ended leave it): the buffer
            is copied down to them, so later updates stay in place."""
            if self.is_initialized and self._k is not None:
                self._k, self._v = self._k[indices], self._v[indices]
                self.keys, self.values = self._k[..., :self.length, :], self._v[..., :self.length, :]

    return BufferLayer


def new_cache():
    """An empty KV cache for ``DVGFormer.run`` (one ``BufferLayer`` per GPT-2 block)."""
    from transformers.cache_utils import Cache

    return Cache(layer_class_to_replicate=_BUFFER_LAYER)


_BUFFER_LAYER = _buffer_layer()


class DVGFormerDecoder:
    """The decoding state of B paths of one DVGFormer: frames so far, the KV cache (or the
    token history when decoding without it), the chunk's first frame."""

    def __init__(self, model: DVGFormer, normalizer: Normalizer, noise: torch.Tensor, fpv: torch.Tensor,
                 use_cache: bool = True, chunk_step: int = CHUNK_STEP, foresight: float = 0.0, ramp: bool = False):
        check_foresight(model, foresight, ramp)
        self.model, self.norm, self.use_cache, self.foresight, self.ramp = model, normalizer, use_cache, foresight, ramp
        self.noise, self.fpv = noise, fpv
        self.chunk_step = chunk_step
        self.frames: list[dict] = []  # per frame: position, quat (episode frame), dino, depth, motion
        self.chunk_start = 0
        self.cache = None
        self.tokens = None  # what has been fed (no-cache mode re-runs all of it)
        self.pending = None  # the previous frame's last motion token, fed with the next frame
        self.rebuilds = 0

    def _feed(self, x: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
        """Feed new tokens; the motion predicted by the last one (B, 6), ``previous`` the
        motion before it (the base of a residual prediction; None: only feed). The last
        token's output stays in ``self.last_hidden``."""
        if self.use_cache:
            hidden, self.cache = self.model.run(x, self.cache if self.cache is not None else new_cache(),
                                                use_cache=True)
        else:
            self.tokens = x if self.tokens is None else torch.cat([self.tokens, x], 1)
            hidden, _ = self.model.run(self.tokens)
        self.last_hidden = hidden[:, -1]
        return None if previous is None else self.model.predict(self.last_hidden, previous)

    def _pose_tokens(self, position, quat):
        """(B, L, 7) pose tokens of (B, L, 3/4) episode poses, relative to the chunk's first frame."""
        origin = self.frames[self.chunk_start]
        return self.norm.pose_tokens(*rereference(position, quat, origin["position"], origin["quat"]))

    def _restart_chunk(self) -> None:
        """Drop the oldest ``chunk_step`` frames; prefill the rest, re-referenced."""
        m = self.model
        self.chunk_start += self.chunk_step
        kept = self.frames[self.chunk_start:]
        stack = lambda key: torch.stack([f[key] for f in kept], 1)
        pose = self._pose_tokens(stack("position"), stack("quat"))
        x = torch.cat([m.prefix_tokens(self.noise, self.fpv),
                       m.frame_tokens(pose, stack("dino"), stack("depth"), stack("motion")).flatten(1, 2)], 1)
        self.cache, self.tokens, self.pending = None, None, None
        if self.use_cache:
            _, self.cache = m.run(x, new_cache(), use_cache=True)
        else:
            self.tokens = x
        self.rebuilds += 1

    @torch.inference_mode()
    def step(self, position: torch.Tensor, quat: torch.Tensor, dino: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """The next frame (pose in the episode's frame (B, 3), (B, 4); features (B, 45, C),
        (B, 5, 9)) → its five motions (B, 5, 6), normalised."""
        m, c = self.model, self.model.config
        if len(self.frames) - self.chunk_start == c.max_frames:
            self._restart_chunk()
        self.frames.append({"position": position, "quat": quat, "dino": dino, "depth": depth})
        t = len(self.frames) - 1 - self.chunk_start  # position in the context
        # the last two motions of the context (none at its first frame, as a training window
        # starts): the one before this frame's first is what <BoA> sees; a residual
        # prediction adds its correction to their motion_base
        context = [f["motion"][:, j] for f in self.frames[self.chunk_start:-1][-2:]
                   for j in range(f["motion"].shape[1])][-2:]
        zero = position.new_zeros(len(position), c.motion_dim)
        kind = getattr(c, "residual_base", "previous")
        base = lambda: zero if not context else next_base(context, kind)
        previous = context[-1] if context else zero
        x = m.partial_frame_tokens(t, pose=self._pose_tokens(position[:, None], quat[:, None])[:, 0], dino=dino,
                                   depth=depth, previous=previous)
        parts = ([m.prefix_tokens(self.noise, self.fpv)] if self.cache is None and self.tokens is None else [])
        parts += ([self.pending] if self.pending is not None else []) + [x]
        motions = [self._feed(torch.cat(parts, 1), base())]
        boa_hidden = self.last_hidden
        context.append(motions[-1])
        for k in range(c.motions_per_frame - 1):
            motions.append(self._feed(m.partial_frame_tokens(t, motion=motions[-1], k=k), base()))
            context.append(motions[-1])
        out = torch.stack(motions, 1)
        if self.foresight:
            out = self._fly_foresight(t, out, boa_hidden, previous)
        self.pending = m.partial_frame_tokens(t, motion=out[:, -1], k=c.motions_per_frame - 1)
        self.frames[-1]["motion"] = out
        return out

    def _fly_foresight(self, t: int, motions: torch.Tensor, boa_hidden: torch.Tensor,
                       previous: torch.Tensor) -> torch.Tensor:
        """The frame's flown motions (B, K, 6): ``foresight`` × the anticipation head's guess
        of the mean motion of the next H frames (read at ``<BoA>``) + the rest × the
        model's own. With ``ramp``, motion k goes only (k + 1)/K of the way from the last
        flown motion to that blend: the guess changes once a frame, and flown as a step it
        is the largest jump of the path (Δω is a maximum); the first frame, with nothing
        flown before it, is not ramped. The context then holds what was flown: the frame's
        motion tokens fed for the model's own motions are taken back and the flown ones fed
        instead."""
        m, K = self.model, self.model.config.motions_per_frame
        guess = m.anticipate(boa_hidden, previous)
        flown = (1 - self.foresight) * motions + self.foresight * guess[:, None]
        if self.ramp and len(self.frames) > 1:
            last = self.frames[-2]["motion"][:, -1:]
            share = torch.arange(1, K + 1, dtype=flown.dtype, device=flown.device)[None, :, None] / K
            flown = last + share * (flown - last)
        if K > 1:
            if self.use_cache:
                self.cache.crop(-(K - 1))
            else:
                self.tokens = self.tokens[:, :-(K - 1)]
            self._feed(torch.cat([m.partial_frame_tokens(t, motion=flown[:, k], k=k) for k in range(K - 1)], 1), None)
        return flown

    def keep(self, rows: torch.Tensor) -> None:
        """Keep only these rows (B') of the batch: every other path's state — its frames,
        noise, drone type, pending token, KV-cache rows — is dropped. The kept rows go on
        exactly as they would have (each row's computation never reads another's)."""
        self.noise, self.fpv = self.noise[rows], self.fpv[rows]
        self.frames = [{k: v[rows] for k, v in f.items()} for f in self.frames]
        if self.pending is not None:
            self.pending = self.pending[rows]
        if self.tokens is not None:
            self.tokens = self.tokens[rows]
        if self.cache is not None:
            self.cache.batch_select_indices(rows)


class RT1Decoder:
    """The baseline's state: the last 6 frames' features (no cache: the context slides)."""

    def __init__(self, model: RT1Baseline, batch: int):
        self.model, self.batch = model, batch
        self.frames: list[tuple[torch.Tensor, torch.Tensor]] = []

    @torch.inference_mode()
    def step(self, position, quat, dino, depth) -> torch.Tensor:
        H = self.model.config.history
        self.frames = (self.frames + [(dino, depth)])[-H:]
        pad = H - len(self.frames)
        d = torch.stack([torch.zeros_like(dino)] * pad + [f[0] for f in self.frames], 1)
        z = torch.stack([torch.zeros_like(depth)] * pad + [f[1] for f in self.frames], 1)
        valid = torch.arange(H, device=dino.device)[None].expand(len(dino), -1) >= pad
        return self.model.predict(d, z, valid)

    def keep(self, rows: torch.Tensor) -> None:
        """Keep only these rows of the batch (``DVGFormerDecoder.keep``)."""
        self.frames = [(d[rows], z[rows]) for d, z in self.frames]
        self.batch = len(rows)


def fpv_code(model, fpv: bool | None) -> int:
    """The drone-type token to use: the asked one if training saw it, else "unknown"."""
    code = FPV_CODES[fpv]
    seen = model.fpv_seen.tolist()
    if sum(seen) and not seen[code]:
        fallback = FPV_CODES[None] if seen[FPV_CODES[None]] else int(np.argmax(seen))
        warnings.warn(f"the model never trained on fpv={fpv}; using drone-type code {fallback}")
        code = fallback
    return code


def check_foresight(model, foresight: float, ramp: bool = False) -> None:
    """Refuse a ``foresight`` blend outside [0, 1], or any foresight for a model that is not
    a DVGFormer with an anticipation head (there is no guess to fly); ``ramp`` ramps into
    the foresight blend, so it needs one."""
    if not 0.0 <= foresight <= 1.0:
        raise ValueError(f"foresight is a blend in [0, 1], got {foresight}")
    if ramp and not foresight:
        raise ValueError("ramp ramps each frame into the foresight blend: give a foresight > 0 with it")
    if foresight and not (isinstance(model, DVGFormer) and model.config.anticipation_frames):
        raise ValueError(f"foresight flies the anticipation head's guess: this {getattr(model, 'kind', 'model')} has "
                         "none (a DVGFormer trained with dvgformer.anticipation_frames has one)")


def make_decoder(model, normalizer: Normalizer, noise: torch.Tensor, fpv: bool | None = None,
                 use_cache: bool = True, chunk_step: int = CHUNK_STEP, foresight: float = 0.0, ramp: bool = False):
    """A decoder for B = len(noise) paths: a registered model's own (``model.make_decoder``,
    ``train.registry``), else DVGFormer's or the baseline's. ``foresight`` and ``ramp``
    (DVGFormer with an anticipation head only): ``DVGFormerDecoder._fly_foresight``."""
    check_foresight(model, foresight, ramp)
    if hasattr(model, "make_decoder"):
        return model.make_decoder(normalizer, noise, fpv, use_cache)
    if isinstance(model, RT1Baseline):
        return RT1Decoder(model, len(noise))
    code = torch.full((len(noise),), fpv_code(model, fpv), dtype=torch.long, device=noise.device)
    return DVGFormerDecoder(model, normalizer, noise, code, use_cache, chunk_step, foresight, ramp)


@torch.inference_mode()
def generate(model, normalizer: Normalizer, features, n_frames: int, noise: torch.Tensor,
             fpv: bool | None = None, use_cache: bool = True, chunk_step: int = CHUNK_STEP,
             foresight: float = 0.0, ramp: bool = False) -> dict:
    """An open-loop path of ``n_frames`` frames (5 motions each) for each noise row.

    ``features(t, position, quat)`` gives frame t's (dino (B, 45, C), depth (B, 5, 9)) at
    the pose reached so far (a renderer would render there; a test may ignore it).
    Returns normalised and raw motions (B, N, 5, 6) and the path (B, 5N + 1, 3 / 4)."""
    B = len(noise)
    decoder = make_decoder(model, normalizer, noise, fpv, use_cache, chunk_step, foresight, ramp)
    position = noise.new_zeros(B, 3)
    quat = noise.new_tensor([1.0, 0, 0, 0]).expand(B, 4)
    normalised, raw = [], []
    for t in range(n_frames):
        dino, depth = features(t, position, quat)
        a = decoder.step(position, quat, dino, depth)
        r = normalizer.denormalise_motions(a)
        p, q = integrate(position, quat, r[..., :3], r[..., 3:])
        position, quat = p[:, -1], q[:, -1]
        normalised.append(a)
        raw.append(r)
    raw = torch.stack(raw, 1)
    flat = raw.flatten(1, 2)
    positions, quats = integrate(noise.new_zeros(B, 3), noise.new_tensor([1.0, 0, 0, 0]).expand(B, 4),
                                 flat[..., :3], flat[..., 3:])
    return {"motions": torch.stack(normalised, 1), "raw_motions": raw, "positions": positions,
            "quats": quats, "decoder": decoder}


def load_checkpoint(path: str | Path, device="cpu", kind: str | None = None):
    """(model in eval mode, Normalizer, checkpoint metadata) from a ``pipeline train``
    checkpoint folder (``train.checkpoint``; a pickle is refused with the command that
    converts it). ``kind``: the model the caller expects; another is an error."""
    model, ckpt = load_checkpoint_folder(path, kind=kind, device=device)
    try:
        normalizer = Normalizer(**ckpt.meta["normalizer"])
    except TypeError as exc:
        raise CheckpointError(f"{ckpt.path}: normalizer {ckpt.meta['normalizer']!r} ({exc})") from None
    return model, normalizer, ckpt.meta


class LearnedPolicy:
    """``sim.policy.Policy`` for a trained model: ``reset(observation, fpv)``, then
    ``select_action(observation)`` every 3-fps frame → (5, 6) motions (manifest units).

    The ``<Cond>`` noise of episode k is drawn from ``seed`` and k: the same seed gives the
    same episodes, another seed other paths. ``foresight`` (0 to 1; a DVGFormer with an
    anticipation head): fly that share of the head's guess of the next 2 s's mean motion in
    place of the model's own motions, ``ramp``ed into each frame or not
    (``DVGFormerDecoder._fly_foresight``)."""

    def __init__(self, model, normalizer: Normalizer, extractor, seed: int = 0, use_cache: bool = True,
                 images: dict | None = None, foresight: float = 0.0, ramp: bool = False):
        per_image = getattr(model.config, "motions_per_frame", MOTIONS_PER_IMAGE)
        if per_image != MOTIONS_PER_IMAGE:
            # the simulator steps 3 images a second, 5 motions each (sim.policy): a model of
            # another image rate would fly its motions against the wrong frames
            raise ValueError(f"the model predicts {per_image} motions per image (trained on an export with "
                             f"an image every {per_image} frames); the simulator flies {MOTIONS_PER_IMAGE} per "
                             "image (3 images a second): it cannot fly this model")
        self.model, self.norm, self.extractor = model.eval(), normalizer, extractor
        check_foresight(model, foresight, ramp)  # now, not at the first episode
        self.seed, self.use_cache, self.foresight, self.ramp = seed, use_cache, foresight, ramp
        # how the training images were stored: observations take the same route (dataset.images)
        images = images or {}
        self.image_size = tuple(images.get("image_size") or IMAGE_SIZE)
        self.jpeg_quality = int(images.get("jpeg_quality") or JPEG_QUALITY)
        self.episode = -1
        self.decoder = None
        self.device = next(model.parameters()).device

    @classmethod
    def from_checkpoint(cls, path: str | Path, extractor=None, seed: int = 0, device="cpu",
                        kind: str | None = None, foresight: float = 0.0, ramp: bool = False) -> "LearnedPolicy":
        from train.features import FeatureExtractor

        model, norm, ckpt = load_checkpoint(path, device, kind=kind)
        if "backbones" not in ckpt or "backbone_revision" not in ckpt:
            raise CheckpointError(f"{path}: no backbones / backbone_revision: it cannot say which features it needs")
        if extractor is None:
            spec = ckpt["backbones"]
            extractor = (FeatureExtractor.tiny(spec["seed"], spec["hidden"], depth=spec.get("depth"))
                         if spec["kind"] == "tiny"
                         else FeatureExtractor.pretrained(spec["dino"], spec["depth"])).to(device)
        if extractor.revision != ckpt["backbone_revision"]:
            raise ValueError(f"the model was trained on features of backbone revision {ckpt['backbone_revision']}, "
                             f"this extractor is {extractor.revision}")
        return cls(model, norm, extractor, seed, images=ckpt.get("images"), foresight=foresight, ramp=ramp)

    def episode_noise(self, episode: int) -> torch.Tensor:
        """(1, d): the ``<Cond>`` noise of episode ``episode``, a function of (seed, episode)."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + episode)
        return torch.randn(1, getattr(self.model.config, "hidden_size"), generator=g).to(self.device)

    def reset(self, observation: dict, fpv: bool | None = None) -> None:
        self.episode += 1
        self.decoder = make_decoder(self.model, self.norm, self.episode_noise(self.episode), fpv, self.use_cache,
                                    foresight=self.foresight, ramp=self.ramp)

    # -- batched: N episodes at once (``sim.vector.run_episodes``) ---------------------------
    def reset_batch(self, observations: list[dict], fpv: bool | None = None) -> None:
        """Start len(observations) episodes together. They are this policy's next episodes,
        in order: row i has the noise that the i-th of as many ``reset`` calls would draw,
        so a batch flies the same paths as the one-at-a-time run."""
        noise = torch.cat([self.episode_noise(self.episode + 1 + i) for i in range(len(observations))])
        self.episode += len(observations)
        self.decoder = make_decoder(self.model, self.norm, noise, fpv, self.use_cache, foresight=self.foresight,
                                    ramp=self.ramp)

    def select_actions(self, observations: list[dict]) -> np.ndarray:
        """(B, 5, 6) motions for the B live episodes (in the batch's current row order): the
        backbones once on the B new images, then one decoder call per token for all rows."""
        if self.decoder is None:
            raise RuntimeError("call reset_batch(observations, fpv) first")
        dino, depth = self.extractor(np.stack([self._image(o) for o in observations]),
                                     np.stack([self._depth(o) for o in observations]) if self.rendered_depth else None)
        f = lambda k: torch.as_tensor(np.stack([np.asarray(o[k], np.float32) for o in observations]),
                                      device=self.device)
        a = self.decoder.step(f("position"), f("quat"), dino.to(self.device), depth.to(self.device))
        return self.norm.denormalise_motions(a).double().cpu().numpy()

    def keep(self, rows) -> None:
        """Only these rows of the batch go on (the others' episodes ended)."""
        self.decoder.keep(torch.as_tensor(rows, dtype=torch.long, device=self.device))

    def _image(self, observation: dict) -> np.ndarray:
        """The observation's picture as training saw its images (size checked, JPEG round trip)."""
        return image_observation(observation["image"], self.image_size, self.jpeg_quality)

    @property
    def rendered_depth(self) -> bool:
        return getattr(self.extractor, "rendered_depth", False)

    def _depth(self, observation: dict) -> np.ndarray:
        """The depth stand-in: the observation's rendered depth as ``pipeline synth`` stored it."""
        return depth_map(observation["depth"])

    def select_action(self, observation: dict) -> np.ndarray:
        if self.decoder is None:
            raise RuntimeError("call reset(observation, fpv) first")
        dino, depth = self.extractor(self._image(observation)[None],
                                     self._depth(observation)[None] if self.rendered_depth else None)
        f = lambda k: torch.as_tensor(np.asarray(observation[k], np.float32), device=self.device)[None]
        a = self.decoder.step(f("position"), f("quat"), dino.to(self.device), depth.to(self.device))
        return self.norm.denormalise_motions(a[0]).double().cpu().numpy()
