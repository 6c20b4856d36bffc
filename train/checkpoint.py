"""Checkpoints that are data: a folder of safetensors and JSON, never a pickle.

    OUT/checkpoint/
      checkpoint.json          model kind and config, normaliser, backbones, dataset version,
                               step, schedule, the optimizer's groups, the RNG states' small parts
      model.safetensors        the weights
      training.safetensors     optimizer moments and RNG state arrays (absent in an export)

``torch.load`` of a pickle can run any code the file's author wrote (a ``__reduce__``
payload), so no path a user hands in is ever unpickled. ``pipeline convert-checkpoint
OLD.pt`` turns a checkpoint of the pickle era into a folder: it reads it with
``torch.load(weights_only=True)``, which only builds tensors and plain containers (and the
numpy RNG array, by an explicit allow-list).

A checkpoint is written whole into a staging folder and swapped in by
``manifests.folders.publish_folder``: a reader sees the previous checkpoint or the new
one. ``checkpoint.json`` is the marker that says a folder is a checkpoint.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from manifests.folders import clear_staging, publish_folder, staging_folder

FORMAT = 1
MARKER = "checkpoint.json"
WEIGHTS = "model.safetensors"
TRAINING = "training.safetensors"
REQUIRED = ("format", "model_kind", "model_config", "normalizer")
PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".bin")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the cause."""


def convert_command(path: Path) -> str:
    return f"pipeline convert-checkpoint {path} --out {path.with_suffix('')}"


@dataclass
class Checkpoint:
    path: Path
    meta: dict
    weights: dict
    training: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.meta["model_kind"]


# -- writing ---------------------------------------------------------------------------------
def _plain(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to("cpu").contiguous().clone()


def flatten_optimizer(state: dict) -> tuple[dict, dict]:
    """A torch optimizer state dict → (tensors for safetensors, JSON part)."""
    tensors, other = {}, {}
    for pid, values in state["state"].items():
        for name, value in values.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{pid}.{name}"] = _plain(value)
            else:
                other.setdefault(str(pid), {})[name] = value
    return tensors, {"param_groups": state["param_groups"], "state_other": other}


def unflatten_optimizer(tensors: dict, meta: dict) -> dict:
    state: dict = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = value
    for pid, values in meta.get("state_other", {}).items():
        state.setdefault(int(pid), {}).update(values)
    return {"state": state, "param_groups": meta["param_groups"]}


def rng_parts(python_state, numpy_state, torch_states: list, cuda_states: list) -> tuple[dict, dict]:
    """(tensors, JSON) of the RNG states a resume restores."""
    tensors = {"rng.numpy": torch.from_numpy(np.asarray(numpy_state[1], np.int64))}
    for i, s in enumerate(torch_states):
        tensors[f"rng.torch.{i}"] = _plain(s)
    for i, s in enumerate(cuda_states or []):
        tensors[f"rng.cuda.{i}"] = _plain(s)
    meta = {"python": [python_state[0], list(python_state[1]), python_state[2]],
            "numpy": {"kind": numpy_state[0], "pos": int(numpy_state[2]), "has_gauss": int(numpy_state[3]),
                      "cached_gaussian": float(numpy_state[4])},
            "torch_states": len(torch_states), "cuda_states": len(cuda_states or [])}
    return tensors, meta


def restore_rng(tensors: dict, meta: dict) -> dict:
    """The RNG states in the shapes ``random``/``numpy``/``torch`` take back."""
    py = meta["python"]
    np_meta = meta["numpy"]
    return {"python": (py[0], tuple(py[1]), py[2]),
            "numpy": (np_meta["kind"], tensors["rng.numpy"].numpy().astype(np.uint32), np_meta["pos"],
                      np_meta["has_gauss"], np_meta["cached_gaussian"]),
            "torch": [tensors[f"rng.torch.{i}"] for i in range(meta["torch_states"])],
            "cuda": [tensors[f"rng.cuda.{i}"] for i in range(meta["cuda_states"])]}


def write_checkpoint(target: str | Path, meta: dict, weights: dict, training: dict | None = None) -> Path:
    """Publish a checkpoint folder at ``target`` (atomically replacing the previous one)."""
    from safetensors.torch import save_file

    target = Path(target)
    clear_staging(target)
    staging = staging_folder(target)
    save_file({k: _plain(v) for k, v in weights.items()}, str(staging / WEIGHTS))
    if training:
        save_file(training, str(staging / TRAINING))
    (staging / MARKER).write_text(json.dumps({"format": FORMAT, **meta}, indent=1, allow_nan=False))
    return publish_folder(staging, target, MARKER, "checkpoint")


# -- reading ---------------------------------------------------------------------------------
def resolve(path: str | Path) -> Path:
    """The checkpoint folder a user means by ``path``: the folder itself, or a run folder
    holding ``checkpoint/``. A pickle file (or a run folder with only ``checkpoint.pt``) is
    refused with the command that converts it."""
    p = Path(path)
    if p.is_dir() and not (p / MARKER).exists() and (p / "checkpoint" / MARKER).is_file():
        p = p / "checkpoint"
    if p.is_dir() and not (p / MARKER).exists() and (p / "checkpoint.pt").is_file():
        p = p / "checkpoint.pt"
    if p.is_file() and (p.suffix in PICKLE_SUFFIXES or _looks_pickled(p)):
        raise CheckpointError(f"{p} is a pickled checkpoint (torch.save): loading a pickle can run code, so it is "
                              f"not read; convert it once with `{convert_command(p)}`")
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint (a `pipeline train` run writes OUT/checkpoint/)")
    if not p.is_dir() or not (p / MARKER).is_file():
        raise CheckpointError(f"{p} is not a checkpoint folder (no {MARKER} in it)")
    return p


def _looks_pickled(p: Path) -> bool:
    with p.open("rb") as fh:
        head = fh.read(4)
    return head[:2] == b"PK" or head[:1] == b"\x80"  # torch's zip format, or a bare pickle


def _load_tensors(file: Path) -> dict:
    from safetensors.torch import load_file

    if not file.is_file():
        raise CheckpointError(f"{file}: missing (the checkpoint folder is incomplete)")
    try:
        return load_file(str(file))
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own errors for damage
        raise CheckpointError(f"{file}: unreadable safetensors file ({type(exc).__name__}: {exc})") from None


def read_checkpoint(path: str | Path, training_state: bool = False) -> Checkpoint:
    p = resolve(path)
    try:
        meta = json.loads((p / MARKER).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{p / MARKER}: not readable JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{p / MARKER}: expected a JSON object, got {type(meta).__name__}")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise CheckpointError(f"{p / MARKER}: missing fields {missing}")
    if meta["format"] != FORMAT:
        raise CheckpointError(f"{p / MARKER}: format {meta['format']!r}, this code reads format {FORMAT}")
    weights = _load_tensors(p / WEIGHTS)
    training = _load_tensors(p / TRAINING) if training_state else {}
    return Checkpoint(p, meta, weights, training)


def load_model(path: str | Path, kind: str | None = None, device="cpu"):
    """(model in eval mode, ``Checkpoint``) of a checkpoint folder. ``kind``: the model the
    caller expects (``--policy rt1:CKPT``); another kind is an error naming both."""
    from train.registry import build_model

    ckpt = read_checkpoint(path)
    if kind is not None and ckpt.kind != kind:
        raise CheckpointError(f"{ckpt.path} holds a {ckpt.kind} model, not {kind}: "
                              f"use {ckpt.kind}:{Path(path)}")
    try:
        model = build_model(ckpt.kind, ckpt.meta["model_config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{ckpt.path / MARKER}: model_config does not build a {ckpt.kind} ({exc})") from None
    load_weights(model, ckpt.weights, ckpt.path / WEIGHTS)
    return model.to(device).eval(), ckpt


def load_weights(model: torch.nn.Module, weights: dict, where: Path) -> None:
    """``load_state_dict`` with errors that name the file: missing or unexpected tensors,
    wrong shapes, non-finite values."""
    own = model.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    shapes = [f"{k} {tuple(weights[k].shape)} ≠ {tuple(v.shape)}" for k, v in own.items()
              if k in weights and weights[k].shape != v.shape]
    if missing or unexpected or shapes:
        raise CheckpointError(f"{where}: does not fit the model its config builds "
                              f"(missing {missing[:5]}{'…' if len(missing) > 5 else ''}, "
                              f"unexpected {unexpected[:5]}{'…' if len(unexpected) > 5 else ''}, shapes {shapes[:3]})")
    bad = [k for k, v in weights.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{where}: {len(bad)} tensors hold NaN or inf (e.g. {bad[0]}): a diverged run")
    model.load_state_dict(weights)


# -- the pickle era ----------------------------------------------------------------------------
def _numpy_allow_list() -> list:
    import numpy.dtypes

    reconstruct = getattr(getattr(np, "_core", np.core).multiarray, "_reconstruct")
    return [reconstruct, np.ndarray, np.dtype, numpy.dtypes.UInt32DType]


def convert_pickle(src: str | Path, out: str | Path, dataset_version: str | None = None) -> Path:
    """A ``checkpoint.pt`` of the pickle era → a checkpoint folder at ``out``. Read with
    ``weights_only=True``: only tensors, plain containers and numpy's RNG array. Old
    checkpoints did not record their dataset: ``dataset_version`` (the ``VERSION`` of the
    dataset it was trained on, ``--dataset``) lets ``--resume`` check it from now on."""
    src, out = Path(src), Path(out)
    if not src.is_file():
        raise CheckpointError(f"{src}: no such file")
    try:
        with torch.serialization.safe_globals(_numpy_allow_list()):
            old = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - refused globals, truncation, not a torch file
        raise CheckpointError(f"{src}: not a checkpoint this command can read safely "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0][:300]})") from None
    if not isinstance(old, dict) or not {"model_kind", "model_config", "model", "normalizer"} <= set(old):
        raise CheckpointError(f"{src}: not a `pipeline train` checkpoint (expected model_kind, model_config, "
                              f"model, normalizer)")
    if (out / MARKER).exists() or (out.exists() and any(out.iterdir())):
        raise CheckpointError(f"{out} exists: give another --out")
    meta = {k: old[k] for k in ("model_kind", "model_config", "normalizer")}
    for k in ("backbones", "backbone_revision", "train_config", "step", "world_size"):
        if k in old:
            meta[k] = old[k]
    meta["converted_from"] = src.name
    meta["dataset_version"] = dataset_version
    training = {}
    if "optimizer" in old and "rng" in old:
        tensors, opt_meta = flatten_optimizer(old["optimizer"])
        rng = old["rng"]
        rng_tensors, rng_meta = rng_parts(rng["python"], rng["numpy"], rng["torch"], rng.get("cuda") or [])
        training = {**tensors, **rng_tensors}
        meta.update(optimizer=opt_meta, scheduler=old.get("scheduler"), rng=rng_meta)
    meta = json.loads(json.dumps(meta, default=_json_default))
    return write_checkpoint(out, meta, old["model"], training)


def _json_default(value):
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return value.item()
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON: {type(value).__name__}")

