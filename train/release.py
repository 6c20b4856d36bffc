"""The authors' released DVGFormer checkpoint → our ``train.model.DVGFormer``.

The release (``hou-yz/dvgformer``; weights on Hugging Face as ``yunzhong-hou/DVGFormer``)
is a ``transformers.PreTrainedModel`` whose state dict holds, besides the trained model,
its frozen DINOv2 and Depth-Anything backbones and several heads that its training never
used. ``load_release_checkpoint(path, model, normalizer)`` copies what the two
architectures share through the explicit table ``MAPPING`` below and returns a
``LoadReport`` that names every tensor on either side that was *not* loaded, and why.

Where the names and shapes come from (``hou-yz/dvgformer``):

- ``src/models/modeling_dvgformer.py`` ``DVGFormerModel.__init__``: ``boa_token_embed``,
  ``pad_token_embed``, ``in_frame_pe`` (n_token_frame × d/2), ``cross_frame_pe``
  (frames × d/2), ``prepend_pe`` (n_token_prepend or 3 rows, by version), ``embed_quality``,
  ``embed_drone_type`` (2 × d), ``embed_img`` (``backbone`` = torch-hub DINOv2,
  ``bottleneck`` = [AdaptiveAvgPool2d, Conv2d 1×1, GELU, Conv2d 1×1], ``depth_model`` =
  Depth-Anything-V2-Small, ``depth_feat`` = [AdaptiveAvgPool2d, 3 × Conv2d 3×3 with GELU]),
  ``embed_state`` / ``embed_action`` (Linear, GELU, Linear, GELU, Linear), ``embed_ln``,
  ``transformer`` (``transformers.GPT2Model``), ``predict_drone_type``,
  ``predict_action``, ``predict_stop``, ``predict_next_state``, ``predict_future_action``.
- ``_tokenize``: the prefix is prepended one token at a time in the order noise, quality,
  drone type, so the sequence starts ``[drone type, noise, frame 0 …]`` and
  ``prepend_pe[0]`` is the drone-type slot, ``prepend_pe[1]`` the noise slot.
- ``forward``: ``embed_ln`` over every token (prefix included), then
  ``stack([cross_frame_pe, in_frame_pe], -1).flatten(-2)``: even channels frame-level, odd
  channels sub-frame-level, as ours.
- ``ImageTokenizer.forward``: ``depth_feat`` (pool, three 3×3 convolutions) on
  Depth-Anything's raw output.

The model to load into is built with ``DVGFormerConfig(release_layout=True,
residual_motion=False)``: that layout is the release's (prefix ``[drone type, noise]``,
both LayerNorm'd; raw depth) and its motions are predicted directly, so that the loaded
model computes the release's function (``tests/test_release.py`` checks it against a
re-implementation of the release's forward). ``pipeline train --init-from-release`` sets
both.
- ``src/data/state_action_conversion.py``: the fixed normalisation the release trains
  with, ``state_avg``/``state_std`` and ``action_avg``/``action_std`` (below).
- ``train.py`` / ``run_gpu01.sh``: the released run's settings (all defaults but
  ``--drone_type both``): 12 layers, 6 heads, fps 3, 150 frames, local motions, iterative
  dense prediction, loss weights 0 for drone type, stop, next state and future motions.
- ``requirements.txt``: ``transformers==4.45.2``, whose ``GPT2Model`` keeps the HF
  ``Conv1D`` layout (weight ``(in, out)``) that our installed ``transformers`` also uses;
  the table transposes only if our module were an ``nn.Linear`` (checked per tensor, since
  a square matrix's shape cannot tell).

The release's fixed input/output normalisation differs from ours (``stats.json``
mean/std, positions × ``position_scale``); given our ``Normalizer``, it is folded exactly
into the first layer of each tokenizer and into the head, so the loaded model works in our
normalisation (``LoadReport.notes`` lists what still differs in behaviour).
"""
from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from train.data import Normalizer

RELEASE_STATE_AVG = np.array([0, 0, 0, 0.8, 0, 0, 0], float)
RELEASE_STATE_STD = np.array([30, 30, 30, 0.3, 0.3, 0.3, 0.3], float)
"""``src/data/state_action_conversion.py``: pose input = (state − avg) / std, state =
(x, y, z, qw, qx, qy, qz) relative to the sequence's first frame."""
RELEASE_ACTION_AVG = np.zeros(6)
RELEASE_ACTION_STD = np.array([0.5, 0.5, 0.5, 0.01, 0.02, 0.01], float)
"""The same file: motion input and target = (v, ω local, per 15-fps frame − avg) / std."""

RELEASE_CONFIG_DEFAULTS = {
    # src/models/config_dvgformer.py, DVGFormerConfig.__init__: what the release's own
    # from_pretrained uses for a key that config.json lacks
    "vision_backbone": "dinov2_vits14_reg", "use_depth": True, "prediction_option": "iterative",
    "action_option": "dense", "motion_option": "local", "image_featmap_shape": [5, 9],
    "drone_types": [1], "n_token_noise": 1, "n_token_quality": 0, "n_token_drone_type": 1,
    "n_token_state": 1, "n_token_boa": 1, "n_token_action": 1, "fps": 3, "max_model_frames": 150,
    "hidden_size": 384, "n_layer": 12, "n_head": 6,
}
RELEASE_TRAIN_PY_CONFIG = {**RELEASE_CONFIG_DEFAULTS, "drone_types": [0, 1]}
"""The released run's settings (``train.py`` defaults, ``run_gpu01.sh``: ``--drone_type
both``), for a bare state dict without its ``config.json``: pass ``config=`` explicitly;
nothing is assumed silently."""

REQUIRED_SETTINGS = {
    "motion_option": "local", "prediction_option": "iterative", "action_option": "dense",
    "n_token_noise": 1, "n_token_quality": 0, "n_token_drone_type": 1, "n_token_state": 1,
    "n_token_boa": 1, "n_token_action": 1,
}
"""Release settings under which its tensors mean what ours do (else: a clear error)."""

SOURCE_FPS = 15


@dataclass(frozen=True)
class Rule:
    """One row of the mapping: release tensor → our tensor.

    ``how``: ``copy`` (same layout), ``conv1x1`` (a 1×1 Conv2d ``(out, in, 1, 1)`` →
    Linear ``(out, in)``), ``gpt2`` (HF Conv1D ``(in, out)``; transposed only if ours is an
    ``nn.Linear``). ``rows``: (release rows, our rows) when only some rows map. ``fold``:
    the normalisation folded in (``pose_in``, ``motion_in``, ``motion_out``)."""
    release: str
    ours: str
    how: str = "copy"
    rows: tuple | None = None
    fold: str | None = None
    why: str = ""


def _mlp_rules(release: str, ours: str, fold: str) -> list[Rule]:
    out = []
    for r, o in ((0, 0), (2, 2), (4, 4)):  # Linear, GELU, Linear, GELU, Linear in both
        for p in ("weight", "bias"):
            out.append(Rule(f"{release}.{r}.{p}", f"{ours}.{o}.{p}", fold=fold if r == 0 else None))
    return out


GPT2_BLOCK = ["ln_1.weight", "ln_1.bias", "attn.c_attn.weight", "attn.c_attn.bias",
              "attn.c_proj.weight", "attn.c_proj.bias", "ln_2.weight", "ln_2.bias",
              "mlp.c_fc.weight", "mlp.c_fc.bias", "mlp.c_proj.weight", "mlp.c_proj.bias"]

MAPPING: list[Rule] = [
    Rule("boa_token_embed", "boa"),
    Rule("prepend_pe", "prefix_pe", rows=((1,), (0,)),
         why="the release's noise slot (its sequence starts [drone type, noise]) → our <Cond> slot"),
    Rule("prepend_pe", "prefix_pe", rows=((0,), (1,)),
         why="the release's drone-type slot → our <FPV> slot"),
    Rule("embed_drone_type.weight", "fpv_embedding.weight", rows=((0, 1), (0, 1)),
         why="codes 0 non-FPV, 1 FPV in both"),
    Rule("cross_frame_pe.weight", "frame_pe.weight"),
    Rule("in_frame_pe.weight", "sub_pe.weight"),
    Rule("embed_ln.weight", "embed_ln.weight"),
    Rule("embed_ln.bias", "embed_ln.bias"),
    *_mlp_rules("embed_state", "pose_tokenizer", "pose_in"),
    *_mlp_rules("embed_action", "motion_tokenizer", "motion_in"),
    Rule("embed_img.bottleneck.1.weight", "image_tokenizer.dino.0.weight", how="conv1x1"),
    Rule("embed_img.bottleneck.1.bias", "image_tokenizer.dino.0.bias"),
    Rule("embed_img.bottleneck.3.weight", "image_tokenizer.dino.2.weight", how="conv1x1"),
    Rule("embed_img.bottleneck.3.bias", "image_tokenizer.dino.2.bias"),
    *[Rule(f"embed_img.depth_feat.{r}.{p}", f"image_tokenizer.depth.{o}.{p}")
      for r, o in ((1, 0), (3, 2), (5, 4)) for p in ("weight", "bias")],
    *[Rule(f"transformer.h.{{i}}.{name}", f"transformer.h.{{i}}.{name}",
           how="gpt2" if name.endswith("weight") and ".c_" in name else "copy") for name in GPT2_BLOCK],
    Rule("transformer.ln_f.weight", "transformer.ln_f.weight"),
    Rule("transformer.ln_f.bias", "transformer.ln_f.bias"),
    Rule("predict_action.weight", "head.weight", fold="motion_out"),
    Rule("predict_action.bias", "head.bias", fold="motion_out"),
]
"""Release name → our name. ``{i}`` is a GPT-2 block index (both have the same count)."""

RELEASE_NOT_LOADED = [
    # (name pattern, why): release tensors with no counterpart in our model
    (r"embed_img\.backbone\.", "frozen DINOv2 backbone (torch hub dinov2_vits14_reg): ours is not part of "
                               "the model; train/features.py runs the same weights from the HF hub "
                               "(facebook/dinov2-with-registers-small) and caches their pooled output"),
    (r"embed_img\.depth_model\.", "frozen Depth-Anything-V2-Small: ours runs in train/features.py, outside the model"),
    (r"predict_drone_type\.", "the drone-type head: trained with loss weight 0 (loss_coef_drone_type=0), i.e. "
                              "untrained, yet used at inference to choose the drone-type token; ours takes the "
                              "FPV code from the data instead"),
    (r"predict_stop\.", "end-of-sequence head (loss_coef_stop=0 in the released run): not in our model"),
    (r"predict_next_state\.", "next-pose head (loss_coef_state=0): not in our model"),
    (r"predict_future_action\.", "future-motion head (loss_coef_future=0): not in our model"),
    (r"embed_quality\.", "quality token: n_token_quality=0, never in the release's sequence"),
    (r"pad_token_embed$", "padding token: ours has none (right padding under causal attention: no real "
                          "token sees a padded one, and the loss skips them)"),
    (r"transformer\.wte\.", "GPT-2's token table (vocabulary × d): unused with inputs_embeds; ours has one zeroed row"),
    (r"transformer\.wpe\.", "GPT-2's learned positions: zeroed and frozen in both (the bi-level embedding replaces them)"),
    (r"transformer\.h\.\d+\.attn\.(masked_)?bias$", "GPT-2 attention-mask buffer (not a parameter)"),
]

OURS_NOT_LOADED = [
    (r"transformer\.wte\.", "one zeroed, frozen row: never read (inputs_embeds)"),
    (r"transformer\.wpe\.", "zeroed and frozen by design (bi-level positions are added before GPT-2)"),
    (r"fpv_seen$", "a count of training windows per drone-type code, not a weight: set from the release "
                   "config's drone_types (see notes)"),
]


@dataclass
class LoadReport:
    """What ``load_release_checkpoint`` did: every tensor on either side is in exactly one
    of ``loaded`` / ``release_not_loaded`` / ``ours_not_loaded`` (partly-loaded tensors in
    ``loaded`` with their rows, the rest of their rows in ``ours_not_loaded``)."""
    source: str
    config: dict
    loaded: list = field(default_factory=list)
    release_not_loaded: list = field(default_factory=list)
    ours_not_loaded: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"source": self.source, "config": self.config, "loaded": self.loaded,
                "release_not_loaded": self.release_not_loaded, "ours_not_loaded": self.ours_not_loaded,
                "notes": self.notes}

    def summary(self) -> str:
        """Readable: counts, the not-loaded tensors grouped by reason, the notes."""
        n_loaded = sum(int(np.prod(e["shape"])) for e in self.loaded)
        lines = [f"release checkpoint {self.source}: {len(self.loaded)} tensors loaded "
                 f"({n_loaded:,} values; {sum(1 for e in self.loaded if e.get('fold'))} with the "
                 f"release's normalisation folded in)"]
        for side, entries in (("release tensors not loaded", self.release_not_loaded),
                              ("our tensors not loaded", self.ours_not_loaded)):
            groups: dict[str, list] = {}
            for e in entries:
                groups.setdefault(e["reason"], []).append(e["name"])
            lines.append(f"{side}: {len(entries)}")
            for reason, names in groups.items():
                shown = ", ".join(names[:3]) + (f", … ({len(names)} in all)" if len(names) > 3 else "")
                lines.append(f"  - {shown}: {reason}")
        lines += ["notes:"] + [f"  - {n}" for n in self.notes]
        return "\n".join(lines)


# -- reading ------------------------------------------------------------------------------
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin", "model.safetensors.index.json",
                "pytorch_model.bin.index.json")


def _load_file(path: Path) -> dict:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    if path.suffix == ".json":  # a sharded checkpoint's index
        index = json.loads(path.read_text())
        out = {}
        for shard in sorted(set(index["weight_map"].values())):
            out.update(_load_file(path.parent / shard))
        return out
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        raise ValueError(f"{path}: not a state dict (a dict of tensors)")
    return data


def read_release_checkpoint(path: str | Path, config: dict | None = None) -> tuple[dict, dict, str]:
    """(state dict, config, description) of a release checkpoint: a Hugging Face snapshot
    folder (``config.json`` and ``model.safetensors`` / ``pytorch_model.bin``, or a sharded
    index) or a weights file (with ``config.json`` beside it, or ``config=``)."""
    path = Path(path)
    if path.is_dir():
        weights = next((path / n for n in WEIGHT_FILES if (path / n).is_file()), None)
        if weights is None:
            raise FileNotFoundError(f"{path}: no release weights in it (looked for {', '.join(WEIGHT_FILES)}); "
                                    "download with `huggingface-cli download yunzhong-hou/DVGFormer --local-dir DIR`")
        config_file = path / "config.json"
    elif path.is_file():
        weights, config_file = path, path.with_name("config.json")
    else:
        raise FileNotFoundError(f"{path}: no such release checkpoint (a folder or a weights file)")
    if config is None:
        if not config_file.is_file():
            raise FileNotFoundError(
                f"{config_file}: the release checkpoint's config.json is missing; it says how the weights were "
                f"trained (motion_option, fps, drone_types, …). Put it beside the weights, or pass config= "
                f"(train.release.RELEASE_TRAIN_PY_CONFIG is the released run's train.py settings)")
        config = json.loads(config_file.read_text())
    try:
        state = _load_file(weights)
    except (OSError, RuntimeError, ValueError, KeyError) as exc:
        raise ValueError(f"{weights}: cannot read release weights: {exc}") from None
    return state, dict(config), str(weights)


# -- checks ----------------------------------------------------------------------------------
def release_settings(config: dict, state: dict) -> dict:
    """The release settings that matter here: config.json's, else the release's own
    defaults (what its from_pretrained would use); n_layer counted from the state dict."""
    if config.get("model_type", "dvgformer") != "dvgformer":
        raise ValueError(f"config model_type = {config['model_type']!r}: not a DVGFormer release checkpoint")
    gpt2 = config.get("gpt2_config") or {}
    out = {k: config.get(k, gpt2.get(k, v)) for k, v in RELEASE_CONFIG_DEFAULTS.items()}
    blocks = {int(m.group(1)) for k in state for m in [re.match(r"transformer\.h\.(\d+)\.", k)] if m}
    out["n_layer"] = len(blocks)
    for key in ("activation_function", "layer_norm_epsilon"):
        if key in gpt2:
            out[key] = gpt2[key]
    return out


def _check_settings(settings: dict, model) -> None:
    c = model.config
    layout = [f"{k} = {getattr(c, k, None)!r} (the release's function needs {v!r})"
              for k, v in (("release_layout", True), ("residual_motion", False)) if getattr(c, k, None) != v]
    if layout:
        raise ValueError("our model is not in the release's layout: " + "; ".join(layout) +
                         "; build it with DVGFormerConfig(release_layout=True, residual_motion=False)")
    bad = [f"{k} = {settings[k]!r} (ours needs {v!r})" for k, v in REQUIRED_SETTINGS.items() if settings[k] != v]
    if SOURCE_FPS % settings["fps"] or SOURCE_FPS // settings["fps"] != c.motions_per_frame:
        bad.append(f"fps = {settings['fps']} ({SOURCE_FPS // max(settings['fps'], 1)} motions per frame; "
                   f"our model has motions_per_frame = {c.motions_per_frame})")
    frames = settings["max_model_frames"] // max(SOURCE_FPS // max(settings["fps"], 1), 1)
    mine = {"hidden_size": c.hidden_size, "n_layer": c.n_layer, "n_head": c.n_head,
            "image_featmap_shape": list(c.image_grid), "frames": c.max_frames}
    theirs = {"hidden_size": settings["hidden_size"], "n_layer": settings["n_layer"], "n_head": settings["n_head"],
              "image_featmap_shape": list(settings["image_featmap_shape"]), "frames": frames}
    bad += [f"{k} = {theirs[k]} (our model: {mine[k]}; build DVGFormerConfig with the release's sizes)"
            for k in mine if mine[k] != theirs[k]]
    ours_gpt2 = model.transformer.config
    for key in ("activation_function", "layer_norm_epsilon"):
        if key in settings and settings[key] != getattr(ours_gpt2, key):
            bad.append(f"GPT-2 {key} = {settings[key]!r} (ours {getattr(ours_gpt2, key)!r})")
    if bad:
        raise ValueError("release checkpoint does not fit our DVGFormer: " + "; ".join(bad))


# -- the normalisation fold ---------------------------------------------------------------
def release_normalizer(position_scale: float = 0.02) -> Normalizer:
    """Our ``Normalizer`` with the release's motion normalisation (mean 0, its fixed std):
    with it the motion layers are copied unchanged (the pose layer is still folded)."""
    return Normalizer(list(RELEASE_ACTION_AVG), list(RELEASE_ACTION_STD), position_scale)


def _fold(kind: str, name: str, weight: torch.Tensor, bias: torch.Tensor, normalizer: Normalizer):
    """The (weight, bias) that make our layer compute the release's layer on our inputs.

    pose_in:    ours u = (p·k, q), release s_n = (s − A)/S with s = (u_p/k, u_q) = D u
                → W' = W · diag(D/S),          b' = b − W (A/S)
    motion_in:  ours m_n = (m − μ)/σ, release (m − Aₘ)/Sₘ = (σ m_n + μ − Aₘ)/Sₘ
                → W' = W · diag(σ/Sₘ),         b' = b + W (μ − Aₘ)/Sₘ
    motion_out: release r = W h + b predicts (m − Aₘ)/Sₘ, ours wants (m − μ)/σ
                → W' = diag(Sₘ/σ) · W,         b' = (Sₘ b + Aₘ − μ)/σ
    """
    W, b = weight.double(), bias.double()
    mu = torch.tensor(normalizer.motion_mean, dtype=torch.float64)
    sigma = torch.tensor(normalizer.motion_std, dtype=torch.float64)
    Am, Sm = torch.from_numpy(RELEASE_ACTION_AVG), torch.from_numpy(RELEASE_ACTION_STD)
    if kind == "pose_in":
        D = torch.tensor([1 / normalizer.position_scale] * 3 + [1.0] * 4, dtype=torch.float64)
        A, S = torch.from_numpy(RELEASE_STATE_AVG), torch.from_numpy(RELEASE_STATE_STD)
        return W * (D / S)[None], b - W @ (A / S)
    if kind == "motion_in":
        return W * (sigma / Sm)[None], b + W @ ((mu - Am) / Sm)
    if kind == "motion_out":
        return (Sm / sigma)[:, None] * W, (Sm * b + Am - mu) / sigma
    raise ValueError(f"{name}: unknown fold {kind!r}")


# -- loading ----------------------------------------------------------------------------
def _is_linear(model, name: str) -> bool:
    module = model.get_submodule(name.rsplit(".", 1)[0])
    return isinstance(module, torch.nn.Linear)


def _shape(t) -> list:
    return list(t.shape)


def load_release_checkpoint(path, model, normalizer: Normalizer | None = None,
                            config: dict | None = None) -> LoadReport:
    """Load the release's weights into ``model`` (a ``train.model.DVGFormer``) where the
    architectures agree; return the report.

    ``normalizer``: our normalisation (the training run's, from the dataset's
    ``stats.json``); the release's fixed one is folded into the pose and motion tokenizers
    and the head so the model works with it. ``None`` copies those tensors verbatim (then
    they expect the release's normalised inputs: for inspection and tests).

    Everything is checked before anything is copied: a missing tensor, a shape that does
    not fit or a release setting under which the tensors mean something else raises
    ``ValueError`` / ``KeyError`` naming it, and leaves ``model`` untouched."""
    state, raw_config, source = read_release_checkpoint(path, config)
    settings = release_settings(raw_config, state)
    _check_settings(settings, model)
    ours = model.state_dict()
    report = LoadReport(source=source, config=settings)
    use_depth = bool(settings["use_depth"])

    rules = []
    for rule in MAPPING:
        if "{i}" in rule.release:
            rules += [Rule(rule.release.format(i=i), rule.ours.format(i=i), rule.how, rule.rows, rule.fold, rule.why)
                      for i in range(settings["n_layer"])]
        elif rule.release.startswith("embed_img.depth_feat.") and not use_depth:
            continue
        else:
            rules.append(rule)

    # 1. every target value, checked; nothing copied yet
    planned: dict[str, torch.Tensor] = {}
    used_release, row_loaded = set(), {}
    for rule in rules:
        if rule.release not in state:
            raise KeyError(f"release checkpoint {source} has no {rule.release} (expected for our {rule.ours}); "
                           f"a different release version? {len(state)} tensors in it")
        if rule.ours not in ours:
            raise KeyError(f"our model has no {rule.ours} (mapping target of {rule.release})")
        src, dst = state[rule.release], ours[rule.ours]
        value = src.detach().to(torch.float64)
        if rule.how == "conv1x1":
            if value.ndim != 4 or tuple(value.shape[2:]) != (1, 1):
                raise ValueError(f"{rule.release}: expected a 1×1 convolution (out, in, 1, 1), got {_shape(src)}")
            value = value[:, :, 0, 0]
        elif rule.how == "gpt2" and _is_linear(model, rule.ours):
            value = value.t()  # HF Conv1D (in, out) → nn.Linear (out, in)
        if rule.rows is not None:
            src_rows, dst_rows = rule.rows
            if value.shape[0] <= max(src_rows):
                raise ValueError(f"{rule.release}: {_shape(src)} has no row {max(src_rows)}")
            value = value[list(src_rows)]
            target = planned.get(rule.ours, dst.detach().to(torch.float64).clone())
            if tuple(value.shape[1:]) != tuple(target.shape[1:]):
                raise ValueError(f"{rule.release} rows {list(src_rows)}: {_shape(value)} do not fit "
                                 f"{rule.ours} {_shape(dst)}")
            target[list(dst_rows)] = value
            planned[rule.ours] = target
            row_loaded.setdefault(rule.ours, set()).update(dst_rows)
        else:
            if tuple(value.shape) != tuple(dst.shape):
                raise ValueError(f"{rule.release} {_shape(src)} → our {rule.ours} {_shape(dst)}: shapes do not fit "
                                 f"(build our model with the release's sizes: {settings})")
            planned[rule.ours] = value
        used_release.add(rule.release)
        report.loaded.append({"release": rule.release, "ours": rule.ours, "shape": _shape(value), "how": rule.how,
                              "rows": [list(r) for r in rule.rows] if rule.rows else None, "fold": rule.fold,
                              "dtype": str(src.dtype).replace("torch.", ""), **({"why": rule.why} if rule.why else {})})

    if normalizer is not None:  # the release's fixed normalisation → ours, exactly
        for rule in rules:
            if rule.fold and rule.ours.endswith(".weight"):
                bias_name = rule.ours[:-len("weight")] + "bias"
                planned[rule.ours], planned[bias_name] = _fold(rule.fold, rule.ours, planned[rule.ours],
                                                               planned[bias_name], normalizer)
    else:
        for entry in report.loaded:
            entry["fold"] = None
        report.notes.append("normalizer=None: the pose and motion tokenizers and the head were copied verbatim; "
                            "they expect the release's normalised inputs ((state − state_avg)/state_std, "
                            "motion/action_std), which our data pipeline does not produce")

    # 2. copy (all checks passed)
    with torch.no_grad():
        for name, value in planned.items():
            ours[name].copy_(value.to(ours[name].dtype))

    # 3. what was not loaded, on either side, and why
    for name, tensor in state.items():
        if name in used_release:
            if name == "prepend_pe" and tensor.shape[0] > 2:
                report.release_not_loaded.append({"name": f"prepend_pe[2:{tensor.shape[0]}]", "shape": _shape(tensor[2:]),
                                                  "reason": "prefix slots beyond the two tokens the release uses "
                                                            "(n_token_prepend = 2; one version of modeling_dvgformer.py "
                                                            "allocates 3 rows, another n_token_prepend)"})
            continue
        reason = next((why for pattern, why in RELEASE_NOT_LOADED if re.match(pattern, name)), None)
        if reason is None and name.startswith("embed_img.depth_feat.") and not use_depth:
            reason = "use_depth = false"
        report.release_not_loaded.append({"name": name, "shape": _shape(tensor),
                                          "reason": reason or "not in the mapping table (unknown to this importer)"})
    mapped = {r.ours for r in rules}
    for name, tensor in ours.items():
        if name in row_loaded:
            rest = [i for i in range(tensor.shape[0]) if i not in row_loaded[name]]
            if rest:
                why = ("code 2 'unknown drone type': the release has no such code; kept as initialised"
                       if name == "fpv_embedding.weight" else "rows without a release counterpart")
                report.ours_not_loaded.append({"name": f"{name}[{','.join(map(str, rest))}]",
                                               "shape": [len(rest), *tensor.shape[1:]], "reason": why})
            continue
        if name in mapped:
            continue
        reason = next((why for pattern, why in OURS_NOT_LOADED if re.match(pattern, name)), None)
        if reason is None and name.startswith("image_tokenizer.depth.") and not use_depth:
            reason = "the release has no depth branch (use_depth = false): kept as initialised"
        report.ours_not_loaded.append({"name": name, "shape": _shape(tensor),
                                       "reason": reason or "no release counterpart: kept as initialised"})

    wpe = state.get("transformer.wpe.weight")
    if wpe is not None and float(wpe.abs().max()) > 0:
        report.notes.append(f"the release's transformer.wpe is not zero (max |x| = {float(wpe.abs().max()):.3g}) "
                            "although its code zeroes and freezes it; not loaded (ours stays zero)")

    # 4. drone-type codes the release trained, and what still differs in behaviour
    trained = sorted(int(c) for c in settings["drone_types"] if int(c) in (0, 1))
    if hasattr(model, "fpv_seen"):
        with torch.no_grad():
            for code in trained:
                model.fpv_seen[code] = max(int(model.fpv_seen[code]), 1)
    report.notes += [
        f"fpv_seen[{', '.join(map(str, trained))}] marked trained: the release config's drone_types = "
        f"{settings['drone_types']} (its drone-type embedding is an input in training); pipeline train "
        "overwrites fpv_seen with the dataset's own counts",
        "release layout: the prefix is [drone type, noise], both LayerNorm'd, the depth branch reads the raw "
        "pooled depth and motions are predicted directly (release_layout = true, residual_motion = false); "
        "prefix_pe rows are mapped by role",
        f"image branch: the release's features are {settings['vision_backbone']} patch tokens (x_norm_patchtokens) "
        "pooled to 5×9; they match ours only with backbones = pretrained (facebook/dinov2-with-registers-small "
        "is the same network)",
        "quaternion sign: ours feeds q with w ≥ 0, the release q0⁻¹ ⊗ q as computed (the same for rotations "
        "under 180° from the window's first frame)",
        "so on the same features the loaded model computes the release's function; what differs is what "
        "feeds it (the backbones' features above, our data's poses and motions): fine-tune it "
        "(pipeline train --init-from-release) before judging it",
    ]
    return report


def release_init_trainer(dataset, out, config, checkpoint, log=print):
    """A ``train.trainer.Trainer`` whose DVGFormer starts from the release's weights,
    folded into this run's normalisation (the dataset's ``stats.json``). The report goes to
    ``OUT/release_init.json`` and the log."""
    from train.trainer import Trainer

    class ReleaseInitTrainer(Trainer):
        def build_model(self, dino_dim: int):
            if self.config.model != "dvgformer":
                raise ValueError(f"--init-from-release loads a DVGFormer; this run's model is {self.config.model!r}")
            model = super().build_model(dino_dim)
            self.release_report = load_release_checkpoint(checkpoint, model, self.normalizer)
            if self.rank == 0:
                self.out.mkdir(parents=True, exist_ok=True)
                (self.out / "release_init.json").write_text(json.dumps(self.release_report.to_dict(), indent=1))
                self.log(self.release_report.summary())
            return model

    # the release's layout and direct prediction, whatever the config said: the weights
    # compute the release's function only there (and the run's config.json says so)
    if config.dvgformer.residual_motion or not config.dvgformer.release_layout:
        log("--init-from-release: dvgformer.release_layout = true, dvgformer.residual_motion = false "
            "(the release's layout and direct motion prediction)")
    config = dataclasses.replace(config, dvgformer=dataclasses.replace(
        config.dvgformer, release_layout=True, residual_motion=False))
    return ReleaseInitTrainer(dataset, out, config, log=log)
