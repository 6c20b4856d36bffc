"""The learned models, by name: ``MODELS[name] = ModelEntry(config class, model class)``.

``pipeline train --model NAME``, checkpoint loading (``train.checkpoint``), inference
(``train.infer``) and ``pipeline evaluate --policy NAME:CKPT`` all look a model up here,
so a new learned policy is one module (its config dataclass and ``nn.Module`` with a
``kind`` attribute, ``forward(batch) → {"err_sum", "count", ...}`` and a decoder for
``train.infer.make_decoder``) plus one ``register_model`` call (docs/ARCHITECTURE.md).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ModelEntry:
    config_class: type
    model_class: type


MODELS: dict[str, ModelEntry] = {}


def register_model(name: str, config_class: type, model_class: type) -> None:
    if getattr(model_class, "kind", None) != name:
        raise ValueError(f"model class {model_class.__name__}.kind must be {name!r}")
    MODELS[name] = ModelEntry(config_class, model_class)


def model_entry(name: str) -> ModelEntry:
    _register_builtin()
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; registered: {', '.join(sorted(MODELS))}")
    return MODELS[name]


def build_model(kind: str, config: dict):
    """A model from its kind and config dict (as a checkpoint stores them). Fields the
    config class does not know are an error naming them (a checkpoint of newer code)."""
    import dataclasses

    entry = model_entry(kind)
    config = dict(config)
    known = {f.name for f in dataclasses.fields(entry.config_class)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(f"{kind} config has fields this code does not know: {unknown}")
    if "image_grid" in config:
        config["image_grid"] = tuple(config["image_grid"])
    from_dict = getattr(entry.config_class, "from_dict", None)  # fills defaults older checkpoints lack
    return entry.model_class(from_dict(config) if from_dict else entry.config_class(**config))


def _register_builtin() -> None:
    if "dvgformer" in MODELS and "rt1" in MODELS:
        return
    from train.baseline import RT1Baseline, RT1Config
    from train.model import DVGFormer, DVGFormerConfig

    MODELS.setdefault("dvgformer", ModelEntry(DVGFormerConfig, DVGFormer))
    MODELS.setdefault("rt1", ModelEntry(RT1Config, RT1Baseline))


def model_names() -> list[str]:
    _register_builtin()
    return sorted(MODELS)
