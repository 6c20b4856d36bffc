"""Frozen image features, computed once per image and cached on disk.

The two backbones (DINOv2 ViT-S/14 with registers, Depth-Anything-V2-Small) are frozen,
so their output for an image never changes: the release recomputed them at every
training step, which costs far more than the 40 M-parameter transformer itself. Here
they run once per image and orientation (the flip augmentation needs the mirrored
image's features too) and the *pooled* outputs are stored — the average pooling to the
5×9 token grid has no parameters, so nothing trainable is lost:

- ``dino``: the 12×21 patch tokens of a 168×294 image, average-pooled to 5×9 → (45, C);
- ``depth``: the predicted (relative, inverse) depth map, average-pooled to 5×9. With
  ``depth = "rendered"`` (the depth stand-in: the pretrained Depth-Anything cannot be
  downloaded here) it is the renderer's own inverse depth that ``pipeline synth`` stored
  beside each image (``dataset.images.depth_map``), pooled the same way; the simulator's
  policy pools its observation's depth through the same function.

Store: ``ROOT/<revision>/shard-<hash>.safetensors``, one file per batch of images, each
with its images' sha256 in the header. ``revision`` hashes the backbone classes, configs
and weights, so new weights never read old features. A shard is written to a temp file
and renamed, so a kill loses at most the shard being written, and a rerun computes only
the images no shard holds (resumable).

Training reads a dataset's features through one *memory-mapped table* per dataset
(``ROOT/<revision>/tables/<hash of its image list>.{dino,depth}.npy``, rows in the
manifest's image order), assembled from the shards once, shard by shard, and renamed into
place whole. A batch gathers its rows from the map, so only the pages it touches are read:
at DroneMotion-99k's scale (≈ 3 M images, ≈ 210 GB of features) nothing has to fit in
memory, and processes of a DDP run share the same page cache.

Weights load from a local folder or the Hugging Face cache, offline; ``tiny`` builds
randomly initialised small configs of the same classes (tests, the CPU demo).
"""
from __future__ import annotations

import hashlib
import os
import time
import uuid
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

IMAGE_SIZE = (168, 294)
"""(H, W) the backbones see: 12×21 patches of 14 pixels."""
GRID = (5, 9)
"""Token grid after pooling: 45 image tokens per frame."""
DINO_REPO = "facebook/dinov2-with-registers-small"
DEPTH_REPO = "depth-anything/Depth-Anything-V2-Small-hf"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _hf_cache_dir() -> Path:
    try:
        from huggingface_hub.constants import HF_HUB_CACHE
        return Path(HF_HUB_CACHE)
    except ImportError:  # pragma: no cover
        return Path.home() / ".cache" / "huggingface" / "hub"


def load_pretrained(name_or_path: str, depth: bool = False):
    """A backbone from a local folder or the HF cache, never from the network."""
    from transformers import AutoModel, AutoModelForDepthEstimation

    cls = AutoModelForDepthEstimation if depth else AutoModel
    try:
        return cls.from_pretrained(name_or_path, local_files_only=True).eval()
    except (OSError, ValueError) as exc:
        repo = DEPTH_REPO if depth else DINO_REPO
        local = Path(name_or_path).exists() or name_or_path.startswith((".", "/", "~"))
        where = (f"the folder {name_or_path}" if local else
                 f"the Hugging Face cache ({_hf_cache_dir() / ('models--' + name_or_path.replace('/', '--'))})")
        raise FileNotFoundError(
            f"{'Depth' if depth else 'DINOv2'} backbone weights not found in {where}: {exc}. "
            f"This machine cannot download them. On a machine with internet, run\n"
            f"    huggingface-cli download {repo}\n"
            f"and copy {_hf_cache_dir() / ('models--' + repo.replace('/', '--'))} into this machine's "
            f"Hugging Face cache (or download with --local-dir DIR and pass that folder), "
            f"or train with backbones = \"tiny\" (random small backbones, for demos only).") from exc


def tiny_backbones(seed: int = 0, hidden: int = 32):
    """Small random DINOv2-with-registers and Depth-Anything models of the release's
    classes, for tests and the CPU demo (deterministic in ``seed``)."""
    from transformers import (AutoModel, AutoModelForDepthEstimation, DepthAnythingConfig, Dinov2Config,
                              Dinov2WithRegistersConfig)

    torch.manual_seed(seed)
    dino = AutoModel.from_config(Dinov2WithRegistersConfig(
        hidden_size=hidden, num_hidden_layers=1, num_attention_heads=2, intermediate_size=2 * hidden,
        image_size=70, patch_size=14, num_register_tokens=4)).eval()
    backbone = Dinov2Config(hidden_size=hidden, num_hidden_layers=4, num_attention_heads=2,
                            intermediate_size=2 * hidden, image_size=70, out_indices=[1, 2, 3, 4],
                            reshape_hidden_states=False)
    depth = AutoModelForDepthEstimation.from_config(DepthAnythingConfig(
        backbone_config=backbone, reassemble_hidden_size=hidden, neck_hidden_sizes=[8, 16, 16, 16],
        fusion_hidden_size=16, head_hidden_size=8)).eval()
    return dino, depth


RENDERED = "rendered"
"""``depth = "rendered"``: the depth stand-in (module doc)."""


def pool_depth(depth_maps) -> torch.Tensor:
    """(B, h, w) depth maps → (B, 5, 9): the average pooling both depth sources go through."""
    x = torch.as_tensor(np.asarray(depth_maps, np.float32) if not isinstance(depth_maps, torch.Tensor) else depth_maps)
    return F.adaptive_avg_pool2d(x.float().unsqueeze(1), GRID)[:, 0]


class FeatureExtractor(torch.nn.Module):
    """Images → pooled frozen features. ``revision`` names what produced them. ``depth``
    None: the depth feature is the rendered depth given to ``forward`` (``RENDERED``)."""

    def __init__(self, dino, depth):
        super().__init__()
        self.rendered_depth = depth is None
        self.dino, self.depth = dino.eval(), (depth.eval() if depth is not None else None)
        for p in self.parameters():
            p.requires_grad_(False)
        self.dino_dim = dino.config.hidden_size
        self.registers = getattr(dino.config, "num_register_tokens", 0)
        self.patch = dino.config.patch_size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.revision = self._revision()

    @classmethod
    def pretrained(cls, dino: str = DINO_REPO, depth: str = DEPTH_REPO) -> "FeatureExtractor":
        return cls(load_pretrained(dino), None if depth == RENDERED else load_pretrained(depth, depth=True))

    @classmethod
    def tiny(cls, seed: int = 0, hidden: int = 32, depth: str | None = None) -> "FeatureExtractor":
        """Random small backbones; ``depth = "rendered"`` keeps only the DINOv2 one."""
        dino, depth_model = tiny_backbones(seed, hidden)
        return cls(dino, None if depth == RENDERED else depth_model)

    def _revision(self) -> str:
        """sha256 of classes, configs and every weight: the cache key's backbone half."""
        h = hashlib.sha256(repr((IMAGE_SIZE, GRID, "v1")).encode())
        if self.rendered_depth:
            h.update(b"depth: rendered")
        for model in (m for m in (self.dino, self.depth) if m is not None):
            h.update(type(model).__name__.encode())
            h.update(model.config.to_json_string(use_diff=False).encode())
            for name, tensor in sorted(model.state_dict().items()):
                h.update(name.encode())
                h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:20]

    def preprocess(self, images) -> torch.Tensor:
        """(B, H, W, 3) uint8 RGB (numpy or tensor) → normalised (B, 3, 168, 294)."""
        x = torch.as_tensor(np.ascontiguousarray(images)).to(self.mean.device)
        x = x.permute(0, 3, 1, 2).float() / 255
        if tuple(x.shape[-2:]) != IMAGE_SIZE:
            x = F.interpolate(x, size=IMAGE_SIZE, mode="bilinear", antialias=True, align_corners=False)
        return (x - self.mean) / self.std

    @torch.no_grad()
    def forward(self, images, depth_maps=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H, W, 3) uint8 RGB → dino (B, 45, C) and depth (B, 5, 9), float32. With
        rendered depth, ``depth_maps`` (B, h, w) (``dataset.images.depth_map``) give the
        depth; without them (filling the image cache) it is zero until ``features_for``
        lays the stored maps over it."""
        x = self.preprocess(images)
        h, w = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        tokens = self.dino(pixel_values=x).last_hidden_state[:, 1 + self.registers:]  # CLS, registers
        grid = tokens.transpose(1, 2).reshape(len(x), -1, h, w)
        dino = F.adaptive_avg_pool2d(grid.float(), GRID).flatten(2).transpose(1, 2)
        if self.rendered_depth:
            depth = (pool_depth(depth_maps).to(dino.device) if depth_maps is not None
                     else dino.new_zeros(len(x), *GRID))
        else:
            depth = pool_depth(self.depth(pixel_values=x).predicted_depth)
        return dino, depth


def read_images(paths) -> np.ndarray:
    """JPEG files → (B, H, W, 3) uint8 RGB at the backbones' size."""
    import cv2

    out = []
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise OSError(f"cannot read image {path}")
        if image.shape[:2] != IMAGE_SIZE:
            image = cv2.resize(image, IMAGE_SIZE[::-1], interpolation=cv2.INTER_AREA)
        out.append(image[:, :, ::-1])
    return np.stack(out)


class FeatureTable:
    """Features of a list of images (memory-mapped, or in memory), rows in that list's order:
    ``dino`` (N, 2, 45, C) float16 and ``depth`` (N, 2, 5, 9) float32; index 1 of the
    second axis is the horizontally flipped image."""

    def __init__(self, dino: torch.Tensor, depth: torch.Tensor, files: dict | None = None):
        self.dino, self.depth = dino, depth
        self.files = files or {}  # the memory maps behind the tensors, when there are

    def gather(self, image_id: torch.Tensor, flip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T) image ids (−1: padding → zeros) and (B,) flips → (B, T, 45, C), (B, T, 5, 9)."""
        ids = image_id.clamp_min(0)
        orient = flip.long()[:, None].expand_as(ids)
        valid = (image_id >= 0)[..., None, None]
        dino = torch.where(valid, self.dino[ids, orient].float(), 0.0)
        depth = torch.where(valid, self.depth[ids, orient], 0.0)
        return dino, depth


class FeatureStore:
    """The sharded on-disk cache for one backbone revision."""

    def __init__(self, root: str | Path, revision: str):
        self.dir = Path(root) / revision
        self.revision = revision
        self.index: dict[str, tuple[Path, int]] = {}
        self.refresh()

    def refresh(self) -> None:
        from safetensors import safe_open

        self.index = {}
        for shard in sorted(self.dir.glob("shard-*.safetensors")):
            try:
                with safe_open(str(shard), framework="pt") as f:
                    shas = f.metadata()["sha256"].split(",")
            except Exception:  # a foreign or damaged file: recompute its images
                continue
            for row, sha in enumerate(shas):
                self.index.setdefault(sha, (shard, row))

    def missing(self, shas) -> list[str]:
        return sorted(set(s for s in shas if s not in self.index))

    def compute(self, extractor: FeatureExtractor, shas, paths, shard_size: int = 256,
                batch_size: int = 16, progress: bool = False, log=print) -> int:
        """Compute and store the features of the images not cached yet; returns how many."""
        from safetensors.torch import save_file

        path_of = dict(zip(shas, paths))
        todo = self.missing(shas)
        if not todo:
            return 0
        self.dir.mkdir(parents=True, exist_ok=True)
        for stale in self.dir.glob(".tmp-*"):  # left by a killed run (an hour old: not a live writer)
            if time.time() - stale.stat().st_mtime > 3600:
                stale.unlink(missing_ok=True)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(todo), desc="features", unit="img")
        device = next(extractor.parameters()).device
        for start in range(0, len(todo), shard_size):
            chunk = todo[start:start + shard_size]
            dino, depth = [], []
            for b in range(0, len(chunk), batch_size):
                images = read_images([path_of[s] for s in chunk[b:b + batch_size]])
                both = np.concatenate([images, images[:, :, ::-1]])  # the image and its mirror
                d, z = extractor(torch.from_numpy(both).to(device))
                n = len(images)
                dino.append(torch.stack([d[:n], d[n:]], 1).half().cpu())
                depth.append(torch.stack([z[:n], z[n:]], 1).cpu())
                if bar:
                    bar.update(n)
            name = hashlib.sha256(",".join(chunk).encode()).hexdigest()[:16]
            tmp = self.dir / f".tmp-{uuid.uuid4().hex[:8]}.safetensors"
            save_file({"dino": torch.cat(dino).contiguous(), "depth": torch.cat(depth).contiguous()}, str(tmp),
                      metadata={"sha256": ",".join(chunk), "revision": self.revision})
            os.replace(tmp, self.dir / f"shard-{name}.safetensors")  # the shard appears whole or not at all
        if bar:
            bar.close()
        self.refresh()
        log(f"features: {len(todo)} images computed → {self.dir}")
        return len(todo)

    def load(self, shas, table_dir: str | Path | None = None) -> FeatureTable:
        """The cached features of ``shas`` (all must be cached), in that order, as a
        memory-mapped table (assembled first if this image list has none yet)."""
        missing = self.missing(shas)
        if missing:
            raise KeyError(f"{len(missing)} images have no cached features in {self.dir} (e.g. {missing[0]})")
        if not len(shas):
            raise KeyError("no images given")
        tables = Path(table_dir) if table_dir else self.dir / "tables"
        name = hashlib.sha256(",".join(shas).encode()).hexdigest()[:20]
        paths = {k: tables / f"{name}.{k}.npy" for k in ("dino", "depth")}
        if not all(p.is_file() for p in paths.values()):
            self._assemble(shas, paths)
        # copy-on-write: torch wants a writable buffer; nothing is ever written back
        arrays = {k: np.load(p, mmap_mode="c") for k, p in paths.items()}
        if len(arrays["dino"]) != len(shas):
            raise ValueError(f"{paths['dino']}: {len(arrays['dino'])} rows for {len(shas)} images (a damaged table: "
                             "delete it to rebuild)")
        return FeatureTable(torch.from_numpy(arrays["dino"]), torch.from_numpy(arrays["depth"]), files=arrays)

    def _assemble(self, shas, paths: dict[str, Path]) -> None:
        """Write the table of ``shas`` shard by shard into temp ``.npy`` maps, then rename
        them into place (depth last: its presence marks a whole table)."""
        from safetensors import safe_open

        shards = sorted(set(self.index[s][0] for s in shas))
        shard_pos = {shard: k for k, shard in enumerate(shards)}
        shard_of = np.array([shard_pos[self.index[s][0]] for s in shas])
        row_of = np.array([self.index[s][1] for s in shas])
        folder = next(iter(paths.values())).parent
        folder.mkdir(parents=True, exist_ok=True)
        for stale in folder.glob(".tmp-*"):  # left by a kill -9 (an hour old: not a live writer)
            if time.time() - stale.stat().st_mtime > 3600:
                stale.unlink(missing_ok=True)
        tag = uuid.uuid4().hex[:8]
        tmp = {k: p.with_name(f".tmp-{tag}-{p.name}") for k, p in paths.items()}
        maps = {}
        try:
            for k, shard in enumerate(shards):
                out_idx = np.flatnonzero(shard_of == k)
                with safe_open(str(shard), framework="np") as f:
                    for key in ("dino", "depth"):
                        block = f.get_tensor(key)
                        if key not in maps:
                            maps[key] = np.lib.format.open_memmap(tmp[key], mode="w+", dtype=block.dtype,
                                                                  shape=(len(shas), *block.shape[1:]))
                        maps[key][out_idx] = block[row_of[out_idx]]
            for key in ("dino", "depth"):
                maps[key].flush()
                del maps[key]
                os.replace(tmp[key], paths[key])
        finally:
            for t in tmp.values():
                t.unlink(missing_ok=True)


def features_for(manifest, extractor: FeatureExtractor, cache_root: str | Path, progress: bool = False,
                 compute: bool = True, log=print) -> FeatureTable:
    """The feature table of every image of a ``dataset.reader.Manifest`` (computed if
    missing). With rendered depth, the stored depth maps of the manifest (and their
    mirrors) replace the depth feature."""
    store = FeatureStore(cache_root, extractor.revision)
    paths = [manifest.dir / p for p in manifest.image_path]
    if compute:
        store.compute(extractor, list(manifest.image_sha256), paths, progress=progress, log=log)
    table = store.load(list(manifest.image_sha256))
    if extractor.rendered_depth:
        table.depth = rendered_depth_features(manifest)
    return table


def rendered_depth_features(manifest) -> torch.Tensor:
    """(N, 2, 5, 9): each image's stored rendered depth pooled, and its mirror's."""
    from dataset.images import read_depth

    if manifest.depth_path is None or any(p is None for p in manifest.depth_path):
        raise ValueError(f"{manifest.dir}: depth = \"rendered\" needs the renderer's depth beside every image "
                         "(a `pipeline synth` set; real footage has none): train with the depth backbone instead")
    out = torch.empty(len(manifest.depth_path), 2, *GRID)
    for start in range(0, len(manifest.depth_path), 1024):
        maps = np.stack([read_depth(manifest.dir / p) for p in manifest.depth_path[start:start + 1024]])
        out[start:start + len(maps), 0] = pool_depth(maps)
        out[start:start + len(maps), 1] = pool_depth(maps[:, :, ::-1].copy())
    return out
