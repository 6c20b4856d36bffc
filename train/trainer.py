"""Training loop for DVGFormer and the RT-1 baseline (``pipeline train``).

One loop for one process or many (``torchrun --nproc_per_node N``: DistributedDataParallel,
NCCL on GPUs, gloo on CPU). What makes it exact and restartable:

- **Batches are a function of (seed, step).** The window order of an epoch is
  ``torch.utils.data.DistributedSampler``'s (seeded by the epoch); the random numbers of a
  step (window starts, flips, ``<Cond>`` noise, RT-1 targets) are drawn for the *global*
  batch from ``numpy.random.default_rng([seed, step])`` and each process takes its
  slice. N processes therefore see exactly the windows and numbers one process would,
  and a resumed run the ones the uninterrupted run would.
- **The loss is normalised by the global count** of real motions in the step (all
  accumulation micro-batches, all processes), so accumulation and DDP's gradient
  averaging give the gradient of the one global masked mean.
- **Checkpoints** (``OUT/checkpoint/``: safetensors + JSON, ``train.checkpoint``) hold
  model, optimizer, schedule, step, every process's RNG state, the normaliser and the
  dataset version, built in a staging folder and swapped in whole. ``--resume`` continues
  from the step after it (refused on another dataset or normaliser); the metrics CSV is
  cut back to that step. A run folder is never silently overwritten: without
  ``--resume`` an existing run needs ``--force``; ``OUT/run.lock`` keeps two trainings out
  of one folder.
- **Non-finite values stop the run.** The manifest is checked for NaN/inf poses and
  motions before anything trains (``train.data.Manifest``); a NaN/inf loss stops training
  with an error, keeping the last good checkpoint.

Frozen features are computed first (once, by rank 0) into the feature cache
(``train.features``); training then reads them from memory. bf16 autocast on CUDA, fp32
on CPU. AdamW, linear warmup over 3 % of the steps then cosine decay (SPEC §2).
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import random
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from pipeline.config import bounded, check_fields, parse_value
from pipeline.lock import RunLock
from train.baseline import RT1Config
from train.checkpoint import (MARKER, WEIGHTS, flatten_optimizer, load_weights, read_checkpoint, restore_rng,
                              rng_parts, unflatten_optimizer, write_checkpoint)
from dataset.reader import Manifest
from train.data import DataConfig, Normalizer, WindowDataset
from train.features import DEPTH_REPO, DINO_REPO, RENDERED, FeatureExtractor, features_for
from train.model import DVGFormerConfig, parameter_count
from train.registry import model_entry


@dataclass
class TrainConfig:
    model: str = "dvgformer"
    """Which model: ``dvgformer``, ``rt1`` (the RT-1-inspired baseline) or another name in ``train.registry``."""
    seed: int = 0
    """Seeds the initialisation, the window order and every augmentation draw."""
    batch_size: int = bounded(32, ge=1)
    """Windows per process per micro-step (paper: 32 per GPU)."""
    grad_accum: int = bounded(4, ge=1)
    """Micro-steps per optimizer step (paper: 4). Global batch = batch_size × grad_accum × processes."""
    lr: float = bounded(1e-4, ge=0, le=1)
    """Peak learning rate (release: 1e-4)."""
    weight_decay: float = bounded(0.01, ge=0)
    """AdamW weight decay, on matrices and convolution kernels only (not biases, norms, embeddings' 1-D tokens)."""
    warmup_fraction: float = bounded(0.03, ge=0, le=1)
    """Share of the steps spent in linear warmup before the cosine decay (SPEC: 3 %)."""
    epochs: int = bounded(10, ge=1)
    """Passes over the training windows (release: 10); ignored when ``max_steps`` > 0."""
    max_steps: int = bounded(0, ge=0)
    """Optimizer steps in all (0: ``epochs`` × steps per epoch)."""
    grad_clip: float = bounded(1.0, ge=0)
    """Gradient norm clip (0: off)."""
    log_every: int = bounded(10, ge=1)
    """Steps between rows of ``metrics.csv``."""
    eval_every: int = bounded(500, ge=1)
    """Steps between validation passes (and at the end)."""
    checkpoint_every: int = bounded(500, ge=1)
    """Steps between checkpoints (and at the end)."""
    keep_checkpoints: bool = False
    """Also keep each checkpoint's weights as ``OUT/steps/stepNNNNNN/`` (no optimizer
    state: they fly, evaluate and fine-tune, they do not resume): the candidates of
    ``pipeline select-checkpoint``, which picks one in closed loop."""
    backbones: str = "pretrained"
    """``pretrained`` (DINOv2-S with registers, Depth-Anything-V2-S from a local folder or the HF cache) or ``tiny`` (random small backbones: tests and CPU demos only)."""
    dino: str = DINO_REPO
    """DINOv2 weights: a Hugging Face id (in the local cache) or a folder."""
    depth: str = DEPTH_REPO
    """Depth-Anything-V2 weights: a Hugging Face id (in the local cache) or a folder; or
    ``rendered``: the depth stand-in, the renderer's own depth stored by ``pipeline synth``
    (synthetic sets only; the simulator's policy then uses its observation's depth)."""
    tiny_hidden: int = 32
    """Width of the ``tiny`` backbones."""
    feature_cache: str = ""
    """Feature cache root (default: ``features/`` beside the ``dataset`` link, i.e. WORKDIR/features)."""
    init_from: str = ""
    """Start from this checkpoint's weights (a run's ``checkpoint`` folder, or the run
    folder) with a fresh optimizer and schedule: fine-tuning, e.g. with another
    ``data.surprise_weight``. Its model kind and architecture must be this run's and its
    normalisation this dataset's (or see ``init_normalizer``). Empty: a fresh initialisation."""
    init_normalizer: bool = False
    """With ``init_from``: train in that checkpoint's normalisation instead of this
    dataset's ``stats.json`` (fine-tuning on another dataset: its weights were learned in
    those units). False: the two must be equal."""
    device: str = "auto"
    """``auto`` (CUDA when there is one), ``cpu`` or ``cuda``."""
    progress: bool = True
    """Show a tqdm progress bar."""
    data: DataConfig = field(default_factory=DataConfig)
    """Windows and augmentation (``[data]`` table)."""
    dvgformer: DVGFormerConfig = field(default_factory=DVGFormerConfig)
    """DVGFormer architecture (``[dvgformer]`` table)."""
    rt1: RT1Config = field(default_factory=RT1Config)
    """Baseline architecture (``[rt1]`` table)."""

    def to_dict(self) -> dict:
        return asdict(self)


RUN_ONLY = {"log_every", "eval_every", "checkpoint_every", "keep_checkpoints", "progress", "device", "feature_cache"}
"""Fields a resumed run may change: they do not alter the numbers."""


def config_from_dict(data: dict, origin: str = "config") -> TrainConfig:
    """A TrainConfig from nested dicts (TOML tables for ``data``/``dvgformer``/``rt1``),
    each value checked as the pipeline's params are (``pipeline.config.check_fields``:
    strict pydantic types, no NaN or inf); unknown keys are an error that lists the known
    ones."""
    def build(cls, values: dict, where: str):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(values) - set(fields)
        if unknown:
            raise ValueError(f"{origin}: unknown keys {sorted(unknown)} {'in ' + where.strip() if where else 'at the top level'}; "
                             f"known: {sorted(fields)}")
        tables, leaves = {}, {}
        for name, value in values.items():
            default = fields[name].default_factory() if fields[name].default_factory is not dataclasses.MISSING else fields[name].default
            if dataclasses.is_dataclass(default):
                if not isinstance(value, dict):
                    raise ValueError(f"{origin}: {where}{name} must be a table")
                tables[name] = build(type(default), value, f"[{name}] ")
            else:
                leaves[name] = value
        checked, errors = check_fields(cls, leaves, lambda name: origin, where)
        if errors:
            raise ValueError("; ".join(errors))
        return cls(**checked, **tables)

    return build(TrainConfig, data, "")


PRESETS = {
    "paper": {},
    "cpu": {"backbones": "tiny", "batch_size": 8, "grad_accum": 1, "lr": 5e-4, "max_steps": 300, "log_every": 10,
            "eval_every": 50, "checkpoint_every": 50, "device": "cpu",
            **{model: {"hidden_size": 128, "n_layer": 3, "n_head": 4, "dropout": 0.0} for model in ("dvgformer", "rt1")}},
}
"""``--preset``: ``paper`` is the paper's model and batch (the defaults: hours per epoch on a
CPU); ``cpu`` is the committed CPU run's size (docs/TRAINING-RUN.md: 3 layers, 128-d, batch
8, random tiny backbones) for 300 steps, minutes on a laptop. A config file and ``--set``
go on top."""


def load_config(path: str | Path | None = None, overrides: list[str] = (), preset: str | None = None) -> TrainConfig:
    """A preset (optional), then a TOML file (optional), then ``key=value`` /
    ``table.key=value`` overrides (TOML values; a bare word is a string)."""
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"--preset {preset!r}: choose {' or '.join(PRESETS)}")
    data: dict = json.loads(json.dumps(PRESETS.get(preset) or {}))  # a deep copy
    if path:
        try:
            loaded = tomllib.loads(Path(path).read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ValueError(f"--config {path}: {exc.strerror}") from None
        for key, value in loaded.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key].update(value)
            else:
                data[key] = value
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        value = parse_value(raw)  # as the pipeline's --set: a TOML value, else the bare word
        *tables, name = key.strip().split(".")
        target = data
        for t in tables:
            target = target.setdefault(t, {})
        target[name] = value
    return config_from_dict(data, str(path or "--set"))


def lr_factor(step: int, total: int, warmup_fraction: float) -> float:
    """Linear warmup to 1 over ``warmup_fraction`` of the steps, then cosine to 0."""
    warmup = max(1, round(warmup_fraction * total))
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


ETA_AFTER_STEPS = 5
"""Steps measured (after the first) before the projected end is printed."""


def projected_end(since: tuple[float, int], step: int, end: int) -> str:
    """"… s/step over steps a–b; N steps left, projected end HH:MM (in M min)"."""
    t0, first = since
    per_step = (time.time() - t0) / max(step - first, 1)
    left = (end - step) * per_step
    finish = time.strftime("%H:%M", time.localtime(time.time() + left))
    return (f"{per_step:.2f} s/step over steps {first + 1}–{step}; {end - step} steps left, projected end "
            f"{finish} (in {left / 60:.1f} min, validation passes not counted)")


class TrainingDiverged(ValueError):
    """The loss became NaN or inf; the last good checkpoint is kept."""


RUN_FILES = ("checkpoint", "checkpoint.pt", "metrics.csv")
"""What makes a folder a training run that a new run must not silently overwrite."""


def check_out_folder(out: Path, resume: bool, force: bool) -> None:
    """Refuse an ``--out`` that is a file, cannot be written, or holds a run that neither
    ``--resume`` (continue it) nor ``--force`` (start over) was given for."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {out}: cannot create it ({exc.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: not writable")
    existing = [name for name in RUN_FILES if (out / name).exists()]
    if existing and not resume and not force:
        raise ValueError(f"--out {out} already holds a training run ({', '.join(existing)}): continue it with "
                         "--resume, or start over with --force (its checkpoint and metrics are replaced)")


class Trainer:
    """``Trainer(dataset, out, config).run()``; ``resume=True`` continues ``out``'s checkpoint;
    ``force=True`` starts over in a folder that holds a run."""

    def __init__(self, dataset: str | Path, out: str | Path, config: TrainConfig | None = None,
                 resume: bool = False, log=print, force: bool = False):
        self.dataset, self.out = Path(dataset), Path(out)
        self.config, self.resume, self.log, self.force = config or TrainConfig(), resume, log, force
        self.history: list[tuple[int, float]] = []  # (step, train loss) of every step run here

    # -- set-up ------------------------------------------------------------------------------
    def _distributed(self):
        world = int(os.environ.get("WORLD_SIZE", "1"))
        cfg = self.config
        if cfg.device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        else:
            device = cfg.device
        if device == "cuda":
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
            torch.cuda.set_device(device)
        self.device = torch.device(device)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.world = dist.get_world_size() if dist.is_initialized() else 1
        self.rank = dist.get_rank() if dist.is_initialized() else 0

    def _barrier(self):
        if self.world > 1:
            dist.barrier()

    def _all_sum(self, value: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            value = value.clone()
            dist.all_reduce(value)
        return value

    def extractor(self) -> FeatureExtractor:
        cfg = self.config
        if cfg.backbones == "tiny":
            return FeatureExtractor.tiny(cfg.seed, cfg.tiny_hidden, depth=cfg.depth)
        if cfg.backbones == "pretrained":
            return FeatureExtractor.pretrained(cfg.dino, cfg.depth)
        raise ValueError(f"backbones = {cfg.backbones!r}: pretrained or tiny")

    def backbone_spec(self) -> dict:
        cfg = self.config
        if cfg.backbones == "tiny":
            return {"kind": "tiny", "seed": cfg.seed, "hidden": cfg.tiny_hidden,
                    **({"depth": RENDERED} if cfg.depth == RENDERED else {})}
        return {"kind": "pretrained", "dino": cfg.dino, "depth": cfg.depth}

    def prepare_features(self, manifest: Manifest):
        """Rank 0 fills the cache; then every rank loads the table."""
        extractor = self.extractor().to(self.device)
        self.revision = extractor.revision
        root = Path(self.config.feature_cache) if self.config.feature_cache else self.dataset.absolute().parent / "features"
        if self.rank == 0:
            features_for(manifest, extractor, root, progress=self.config.progress, log=self.log)
        self._barrier()
        return extractor, features_for(manifest, extractor, root, compute=False)

    def fill_feature_cache(self) -> None:
        """Compute the features of every image of the dataset (``--features-only``)."""
        self._distributed()
        self.prepare_features(Manifest(self.dataset))

    def build_model(self, dino_dim: int):
        """The registered model ``config.model`` (``train.registry``), its config the
        ``[MODEL]`` table with what the data fixes filled in."""
        cfg = self.config
        entry = model_entry(cfg.model)
        model_config = getattr(cfg, cfg.model, None) or entry.config_class()
        given = {"dino_dim": dino_dim, "max_frames": cfg.data.frames, "motions_per_frame": cfg.data.motions_per_frame}
        names = {f.name for f in dataclasses.fields(model_config)}
        return entry.model_class(dataclasses.replace(model_config, **{k: v for k, v in given.items() if k in names}))

    def setup(self) -> None:
        cfg = self.config
        self._distributed()
        self.ckpt_path = self.out / "checkpoint"
        saved = None
        if self.rank == 0:
            check_out_folder(self.out, self.resume, self.force)
        if self.resume:
            if not (self.ckpt_path / MARKER).is_file() and not (self.out / "checkpoint.pt").is_file():
                raise FileNotFoundError(f"--resume: no checkpoint at {self.ckpt_path}")
            saved = read_checkpoint(self.out, training_state=True)
            if "train_config" not in saved.meta or "rng" not in saved.meta:
                raise ValueError(f"--resume: {saved.path} holds weights only (an export), not a training state")
        manifest = Manifest(self.dataset)
        if cfg.data.motions_per_frame != manifest.motions_per_image:
            # the export says how many motions follow each image (normalize's image_fps)
            self.log(f"data.motions_per_frame = {manifest.motions_per_image}: the dataset has an image every "
                     f"{manifest.motions_per_image} frames")
            cfg = self.config = dataclasses.replace(
                cfg, data=dataclasses.replace(cfg.data, motions_per_frame=manifest.motions_per_image))
        if saved is not None:
            self._check_same_config(saved.meta["train_config"])
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        if manifest.stats.get("images_missing"):
            # a frame without its image would silently train as padding (no image tokens)
            raise ValueError(f"{self.dataset}: {manifest.stats['images_missing']} images are missing (an imported "
                             "release manifest: fetch the videos with `pipeline run --source "
                             "W/release-sources.txt` through normalize first, docs/TRAINING.md)")
        self.normalizer = Normalizer.from_stats(manifest.stats, cfg.data.position_scale)
        if cfg.init_normalizer:
            if not cfg.init_from:
                raise ValueError("init_normalizer = true needs init_from (the checkpoint whose normalisation to keep)")
            self.normalizer = Normalizer(**read_checkpoint(cfg.init_from).meta["normalizer"])
            self.log(f"init_normalizer: the normalisation of {cfg.init_from}, not {self.dataset}/stats.json's")
        self.dataset_version = manifest.version
        self.images = {"motions_per_image": manifest.motions_per_image, "image_size": list(manifest.image_size),
                       "jpeg_quality": manifest.jpeg_quality}
        if saved is not None:
            self._check_same_data(saved.meta)
        self.feature_extractor, features = self.prepare_features(manifest)
        model = self.build_model(self.feature_extractor.dino_dim)
        if model.config.depth_scale_m and cfg.depth != RENDERED:
            raise ValueError(f"{cfg.model}.depth_scale_m = {model.config.depth_scale_m}: metric depth needs "
                             f"depth = \"{RENDERED}\" (Depth-Anything's depth is relative; set it to 0)")
        d = model.config.hidden_size
        self.train_set = WindowDataset(manifest, "train", cfg.data, self.normalizer, features, noise_dim=d)
        self.val_set = WindowDataset(manifest, "val", cfg.data, self.normalizer, features, noise_dim=d)
        if not len(self.train_set):
            raise ValueError(f"{self.dataset}: no training windows")
        if cfg.init_from and saved is None:  # a resume restores its own weights below
            self.load_weights_from(model, cfg.init_from)
        model.fpv_seen.copy_(torch.tensor(self.train_set.fpv_counts()))
        self.model = model.to(self.device)
        torch.manual_seed(cfg.seed + 1 + self.rank)  # dropout differs across processes
        self.ddp = None
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel
            self.ddp = DistributedDataParallel(self.model, device_ids=[self.device] if self.device.type == "cuda" else None)
        self.sampler = torch.utils.data.DistributedSampler(
            self.train_set, num_replicas=self.world, rank=self.rank, shuffle=True, seed=cfg.seed, drop_last=True)
        per_step = cfg.batch_size * cfg.grad_accum
        self.steps_per_epoch = len(self.sampler) // per_step
        if self.steps_per_epoch == 0:
            raise ValueError(f"{len(self.train_set)} training windows over {self.world} process(es): one step needs "
                             f"batch_size × grad_accum = {per_step} per process; lower them")
        self.total_steps = cfg.max_steps or cfg.epochs * self.steps_per_epoch
        decay = [p for p in self.model.parameters() if p.requires_grad and p.ndim >= 2]
        other = [p for p in self.model.parameters() if p.requires_grad and p.ndim < 2]
        self.optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                            {"params": other, "weight_decay": 0.0}], lr=cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, self.total_steps, cfg.warmup_fraction))
        self.start_step = 0
        if saved is not None:
            self._restore(saved)
        self._order_epoch, self._order = None, None
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
            self.log(f"{cfg.model}: {parameter_count(self.model):,} trainable parameters; "
                     f"{len(self.train_set)} train / {len(self.val_set)} val windows "
                     f"({len(self.train_set.videos)} / {len(self.val_set.videos)} videos); "
                     f"{self.total_steps} steps of {per_step * self.world} windows; device {self.device}, "
                     f"{self.world} process(es); translation loss masked on "
                     f"{self.train_set.translation_masked_trajectories} training trajectories "
                     "(translation_observable = false: rotations only)")
            if self.train_set.unobservable_trajectories and not cfg.data.mask_unobservable_translation:
                self.log(f"data.mask_unobservable_translation is off: the translation of "
                         f"{self.train_set.unobservable_trajectories} training trajectories with "
                         "translation_observable = false is trained as if SfM had measured it")

    def load_weights_from(self, model, path: str) -> None:
        """Load ``init_from``'s weights into ``model`` (the same kind, architecture and
        normalisation, each a clear error naming the checkpoint otherwise)."""
        ckpt = read_checkpoint(path)
        where = ckpt.path / MARKER
        if ckpt.kind != model.kind:
            raise ValueError(f"init_from: {where} holds a {ckpt.kind} model, this run trains {model.kind}")
        mine = json.loads(json.dumps(model.config.to_dict()))
        # the saved architecture with the fields added since at the values it was trained with
        theirs = json.loads(json.dumps(type(model.config).from_dict(ckpt.meta["model_config"]).to_dict()))
        diff = [f"{k}: checkpoint {theirs.get(k)!r}, now {v!r}" for k, v in mine.items() if theirs.get(k) != v]
        if diff:
            raise ValueError(f"init_from: {where} has another architecture ({'; '.join(diff)})")
        if ckpt.meta.get("normalizer") != self.normalizer.to_dict():
            raise ValueError(f"init_from: {where} was trained with normalisation {ckpt.meta.get('normalizer')}, "
                             f"{self.dataset}/stats.json gives {self.normalizer.to_dict()} (init_normalizer = true "
                             "keeps the checkpoint's)")
        load_weights(model, ckpt.weights, ckpt.path / WEIGHTS)
        self.log(f"init_from: weights of {ckpt.path} (step {ckpt.meta.get('step')}); fresh optimizer and schedule")

    def _check_same_config(self, saved: dict) -> None:
        now = json.loads(json.dumps(self.config.to_dict()))  # as the checkpoint stores it (tuples are lists)
        # checkpoints from before the translation mask trained every translation
        saved = {**saved, "data": {"mask_unobservable_translation": False, "mask_interpolated_steps": False,
                                   **(saved.get("data") or {})}}
        # DVGFormer checkpoints from before residual motions predicted motions directly
        # (an RT-1 run's unused [dvgformer] table takes today's values)
        old_dvgformer = ({"residual_motion": False, "release_layout": False} if saved.get("model") == "dvgformer"
                         else now.get("dvgformer") or {})
        saved["dvgformer"] = {**old_dvgformer, **(saved.get("dvgformer") or {})}
        for table in ("dvgformer", "rt1"):  # saved before depth_scale_m: depth divided by its mean
            saved[table] = {"depth_scale_m": 0.0, **(saved.get(table) or {})}
        diff = []
        for k in sorted(set(now) | set(saved)):
            a, b = saved.get(k), now.get(k)
            if k in RUN_ONLY or a == b:
                continue
            if isinstance(a, dict) and isinstance(b, dict):  # name the fields, with both values
                diff += [f"{k}.{f}: checkpoint {a.get(f)!r}, now {b.get(f)!r}"
                         for f in sorted(set(a) | set(b)) if a.get(f) != b.get(f)]
            else:
                diff.append(k)
        if diff:
            raise ValueError(f"--resume with a different config ({'; '.join(diff)}): an exact resume needs the "
                             f"checkpoint's (--set SECTION.FIELD=VALUE); see {self.out / 'config.json'}")

    def _check_same_data(self, meta: dict) -> None:
        """An exact resume trains on the data and normalisation it started with."""
        where = self.ckpt_path / MARKER
        if meta.get("converted_from") and meta.get("dataset_version") is None:
            raise ValueError(f"--resume: {where} was converted from {meta['converted_from']} without --dataset, so "
                             "nothing says which data it trained on: convert it again with "
                             f"`pipeline convert-checkpoint ... --dataset {self.dataset}`")
        if meta.get("dataset_version") != self.dataset_version:
            raise ValueError(f"--resume on another dataset: {where} was trained on dataset version "
                             f"{meta.get('dataset_version')}, {self.dataset} is {self.dataset_version}; "
                             "start a new run (another --out) for this data")
        if meta["normalizer"] != self.normalizer.to_dict():
            raise ValueError(f"--resume with another normalisation: {where} holds {meta['normalizer']}, "
                             f"{self.dataset}/stats.json gives {self.normalizer.to_dict()}")

    def _restore(self, saved) -> None:
        load_weights(self.model, saved.weights, saved.path / WEIGHTS)
        self.optimizer.load_state_dict(unflatten_optimizer(saved.training, saved.meta["optimizer"]))
        self.scheduler.load_state_dict(saved.meta["scheduler"])
        self.start_step = saved.meta["step"]
        rng = restore_rng(saved.training, saved.meta["rng"])
        random.setstate(rng["python"])
        np.random.set_state(rng["numpy"])
        if len(rng["torch"]) == self.world:
            torch.set_rng_state(rng["torch"][self.rank])
            if self.device.type == "cuda" and rng.get("cuda"):
                torch.cuda.set_rng_state(rng["cuda"][self.rank], self.device)
        else:
            self.log(f"resume: checkpoint from {len(rng['torch'])} processes, now {self.world}: "
                     "dropout draws will differ")

    # -- batches -----------------------------------------------------------------------------
    def epoch_order(self, epoch: int) -> list[int]:
        if self._order_epoch != epoch:
            self.sampler.set_epoch(epoch)
            self._order, self._order_epoch = list(self.sampler), epoch
        return self._order

    def step_batches(self, step: int) -> list[dict]:
        """This process's micro-batches of optimizer step ``step``."""
        cfg = self.config
        epoch, k = divmod(step, self.steps_per_epoch)
        order = self.epoch_order(epoch)
        per_step = cfg.batch_size * cfg.grad_accum
        drawn = self.train_set.draw(np.random.default_rng([cfg.seed, step]), per_step * self.world)
        batches = []
        for a in range(cfg.grad_accum):
            j = np.arange(a * cfg.batch_size, (a + 1) * cfg.batch_size)
            indices = [order[k * per_step + i] for i in j]
            mine = {key: value[j * self.world + self.rank] for key, value in drawn.items()}  # global positions
            batches.append(self._to_device(self.train_set.batch(indices, mine)))
        return batches

    def _to_device(self, batch: dict) -> dict:
        return {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.device.type == "cuda")

    # -- the loop ----------------------------------------------------------------------------
    def train_step(self, step: int) -> float:
        batches = self.step_batches(step)
        module = self.model
        count = self._all_sum(sum(module.count_targets(b) for b in batches).double())
        err = torch.zeros((), dtype=torch.float64, device=self.device)
        runner = self.ddp or self.model
        for i, batch in enumerate(batches):
            sync = contextlib.nullcontext() if self.ddp is None or i == len(batches) - 1 else self.ddp.no_sync()
            with sync, self.autocast():
                out = runner(batch)
                loss = out["err_sum"] * (self.world / count.clamp_min(1)).float()
            loss.backward()
            err += out["err_sum"].detach().double()
        if self.config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        return float(self._all_sum(err) / count.clamp_min(1))

    @torch.no_grad()
    def validate(self) -> float | None:
        """Masked L1 over every validation window (fixed: own starts, no flip, zero noise)."""
        if not len(self.val_set):
            return None
        self.model.eval()
        err = count = 0.0
        for start in range(0, len(self.val_set), self.config.batch_size):
            batch = self._to_device(self.val_set.batch(np.arange(start, min(start + self.config.batch_size, len(self.val_set)))))
            with self.autocast():
                out = self.model(batch)
            err, count = err + float(out["err_sum"]), count + float(out["count"])
        self.model.train()
        return err / max(count, 1)

    def checkpoint(self, step: int) -> None:
        torch_states = [torch.get_rng_state()]
        cuda_states = [torch.cuda.get_rng_state(self.device)] if self.device.type == "cuda" else []
        if self.world > 1:
            gathered = [None] * self.world
            dist.all_gather_object(gathered, (torch_states[0], cuda_states[0] if cuda_states else None))
            torch_states = [g[0] for g in gathered]
            cuda_states = [g[1] for g in gathered] if cuda_states else []
        if self.rank == 0:
            optimizer_tensors, optimizer_meta = flatten_optimizer(self.optimizer.state_dict())
            rng_tensors, rng_meta = rng_parts(random.getstate(), np.random.get_state(), torch_states, cuda_states)
            meta = {"step": step, "model_kind": self.model.kind, "model_config": self.model.config.to_dict(),
                    "normalizer": self.normalizer.to_dict(), "dataset": str(self.dataset),
                    "dataset_version": self.dataset_version, "images": self.images, "backbones": self.backbone_spec(),
                    "backbone_revision": self.revision, "train_config": self.config.to_dict(),
                    "world_size": self.world, "optimizer": optimizer_meta,
                    "scheduler": self.scheduler.state_dict(), "rng": rng_meta}
            write_checkpoint(self.ckpt_path, meta, self.model.state_dict(), {**optimizer_tensors, **rng_tensors})
            if self.config.keep_checkpoints:
                write_checkpoint(self.out / "steps" / f"step{step:06d}", meta, self.model.state_dict())
        self._barrier()

    def run(self, stop_after: int | None = None) -> dict:
        """Train to the end (or until step ``stop_after`` is done: an interruption, for tests)."""
        lock = RunLock(self.out) if int(os.environ.get("RANK", "0")) == 0 else None
        if lock is not None:
            try:
                self.out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"--out {self.out}: cannot create it ({exc.strerror})") from None
            lock.acquire()
        try:
            return self._run(stop_after)
        finally:
            if lock is not None:
                lock.release()

    def _run(self, stop_after: int | None) -> dict:
        self.setup()
        cfg = self.config
        metrics = MetricsLog(self.out / "metrics.csv", self.start_step, enabled=self.rank == 0)
        board = tensorboard(self.out) if self.rank == 0 else None
        bar = None
        if cfg.progress and self.rank == 0:
            from tqdm import tqdm
            bar = tqdm(total=self.total_steps, initial=self.start_step, desc=f"train {cfg.model}", unit="step")
        self.model.train()
        t0, last_t, last_step = time.time(), time.time(), self.start_step
        windows = cfg.batch_size * cfg.grad_accum * self.world
        loss = val = None
        end = self.total_steps if stop_after is None else min(self.total_steps, stop_after)
        if self.start_step >= end and self.rank == 0:
            self.log(f"nothing to do: step {self.start_step} of {self.total_steps} is done ({self.ckpt_path})")
        if self.rank == 0 and end > self.start_step:
            self.log(f"{end - self.start_step} steps to run ({self.start_step} done of {self.total_steps})")
        eta_from = None  # (time, step) after the first step: its set-up costs are not the rate
        for step in range(self.start_step, end):
            if step == self.start_step + 1:
                eta_from = (time.time(), step)
            elif eta_from and step == eta_from[1] + ETA_AFTER_STEPS and self.rank == 0:
                self.log(projected_end(eta_from, step, end))
            loss = self.train_step(step)
            self.history.append((step, loss))
            done = step + 1
            last = done == self.total_steps
            val = None
            if done % cfg.eval_every == 0 or last:
                val = self.validate() if self.rank == 0 else None
                self._barrier()
            self._check_finite(done, loss, val)
            if done % cfg.log_every == 0 or last or val is not None or done == end:
                now = time.time()
                rate = windows * (done - last_step) / max(now - last_t, 1e-9)
                row = {"step": done, "epoch": round(done / self.steps_per_epoch, 4),
                       "lr": self.scheduler.get_last_lr()[0], "loss": loss,
                       "val_loss": "" if val is None else val, "samples_per_s": round(rate, 2),
                       "elapsed_s": round(now - t0, 2)}
                metrics.write(row)
                if board is not None:
                    board.add_scalar("loss/train", loss, done)
                    if val is not None:
                        board.add_scalar("loss/val", val, done)
                last_t, last_step = now, done
            if bar:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", **({"val": f"{val:.4f}"} if val is not None else {}))
            if done % cfg.checkpoint_every == 0 or last or done == end:
                self.checkpoint(done)
        if bar:
            bar.close()
        if board is not None:
            board.close()
        if self.rank == 0 and end == self.total_steps:  # the reference predictors beside metrics.csv
            from train.reference import write_reference_l1
            write_reference_l1(self.out / "reference_l1.json", self.train_set, self.val_set, self.model,
                               self.device, log=self.log)
        return {"out": str(self.out), "steps": end, "loss": loss, "val_loss": val,
                "checkpoint": str(self.ckpt_path), "parameters": parameter_count(self.model)}


    def _check_finite(self, step: int, loss: float, val: float | None) -> None:
        bad = [f"{name} {value}" for name, value in (("training loss", loss), ("validation L1", val))
               if value is not None and not math.isfinite(value)]
        if bad:
            kept = (f"the last good checkpoint, {self.ckpt_path}, is kept" if (self.ckpt_path / MARKER).is_file()
                    else "no checkpoint was written")
            raise TrainingDiverged(f"step {step}: {' and '.join(bad)}: training stopped ({kept}); lower lr, "
                                   "check the dataset, or resume from the checkpoint with other settings")


class MetricsLog:
    """``metrics.csv``: one row per logged step. On resume, rows after the checkpoint's step
    are dropped (those steps run again)."""

    FIELDS = ["step", "epoch", "lr", "loss", "val_loss", "samples_per_s", "elapsed_s"]

    def __init__(self, path: Path, start_step: int, enabled: bool = True):
        self.path, self.enabled = path, enabled
        if not enabled:
            return
        rows = []
        if start_step and path.is_file():
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        tmp = path.with_name(".tmp-" + path.name)
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, self.FIELDS)
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, path)

    def write(self, row: dict) -> None:
        if self.enabled:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, self.FIELDS).writerow(row)


def tensorboard(out: Path):
    """A SummaryWriter when TensorBoard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))
