"""Reference predictors: what learning nothing scores on the models' own validation L1.

A validation L1 means little alone: camera motion is smooth, so predictors that never
look at an image already score well. These are scored on exactly what
``Trainer.validate`` scores the models on — the same validation windows
(``train.data.WindowDataset`` "val": consecutive windows, no flip), the same normalised
motion targets and the same ``loss_mask`` (real motions; no translation on
``translation_observable = false`` trajectories), summed and divided the same way
(Σ |error| over the counted components / their count):

- ``constant``: the training split's median normalised motion, per component (the
  constant with the least L1 on the training motions; counted components only);
- ``copy_previous``: each motion predicted as the one before it in the window — the
  previous motion token within a frame, the previous frame's last motion at k = 0, zero
  (the mean motion) for the window's first: ``train.model.motion_base(…, "previous")``,
  the base a residual DVGFormer adds its correction to, so the model sees the same history;
- ``linear``: linear extrapolation 2 a₋₁ − a₋₂ from the two motions before it in the
  window (copy-previous for the window's second motion, zero for its first):
  ``motion_base(…, "linear")``, the base with ``dvgformer.residual_base = "linear"``.

``reference_l1`` also breaks each L1 down by the motion's index k in its frame (k = 0 is
predicted at ``<BoA>``); given a model, it scores the model the same way beside them, and
gives L1(model) − L1(predictor) for each with a 95 % paired bootstrap interval over the
validation windows (``model.minus``). It also scores the model blind-folded:
``model.other_images`` is its L1 when each window's images (DINO and depth features) are
those of the window half the validation set away, its poses and motions its own, with
L1(other images) − L1(own) and its interval (``minus_own``). A model that uses what it
sees gets worse; one that only extrapolates its history does not (issue 19: the
1,200-step obstacle run's DVGFormer moved by +0.000013 [−0.000024, +0.000041] on 0.0260,
and flew into a block as if it were not there).
The L1 is nearly all smooth flight, which extrapolation already gets right. So
``model.departures`` scores the steps where a flight *starts to depart* from linear
extrapolation: some component of a − (2 a₋₁ − a₋₂) is at least ``DEPARTURE_STD`` motion
stds, the step before did not depart, and that component of the motion before was near
the mean (``START_STD``): a manoeuvre's onset, a change of intention, a gust, not the end
of a turn (whose sign history gives).
History alone cannot tell which way such a step goes; the images can, when the cause is
in view (a wall ahead, open at one end). On those steps it gives
``agree``: the share where the model's own departure from linear (prediction − base) has
the sign of the flight's on the flight's largest departing component, with a 95 %
bootstrap interval over windows (0.5 is a coin; linear itself departs nowhere and
scores 0); the same with another window's images (``other_images_agree``); and the L1
on those steps, model minus linear, with its paired interval. A model that sees turns
the way the flight turns, and loses that share when blindfolded. For a DVGFormer with
an anticipation head (``dvgformer.anticipation_frames``), ``model.anticipation`` scores
the head the same way: its L1 against the mean motion of the next H frames, beside
copying the motion before the frame and beside itself with another window's images.
``model.first_motion`` scores each window's first motion alone, the one predicted with no
motion history (what a closed-loop episode's first step is): the model beside the
constant, the mean motion and itself with another window's images. On the reactive
flights the decision which way to turn around a wall is made there (issue 19).
``pipeline train`` writes the report beside ``metrics.csv`` at the end of training
(``reference_l1.json``); ``pipeline reference-l1 --dataset D`` computes it alone.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from train.data import TRANSLATION_COMPONENTS, WindowDataset
from train.model import motion_base

PREDICTORS = ("constant", "copy_previous", "linear")
DEPARTURE_STD = 1.0
"""A step departs from linear extrapolation when some component of a − (2 a₋₁ − a₋₂) is at
least this many motion stds (normalised units)."""
START_STD = 0.5
"""A departure *starts* when that component of the motion before it is within this many
stds of the mean motion."""


def training_median(train_set: WindowDataset) -> np.ndarray:
    """(6,) the median normalised motion of the training split, per component, over the
    motions that count in the loss (real rows; translation only where it is observable or
    not masked)."""
    m = train_set.m
    traj = np.unique(train_set.window_traj)
    rows = np.concatenate([np.arange(m.offset[k], m.offset[k] + m.n_frames[k]) for k in traj]) if len(traj) else \
        np.zeros(0, np.int64)
    motion = m.motion[rows]
    real = ~np.isnan(motion).any(1)
    observable = np.repeat(m.translation_observable[traj] | (not train_set.config.mask_unobservable_translation),
                           m.n_frames[traj])
    normalised = train_set.norm.normalise_motions(np.nan_to_num(motion))
    median = np.zeros(motion.shape[1])
    for j in range(motion.shape[1]):
        counted = real & (observable | ~TRANSLATION_COMPONENTS[j])
        if counted.any():
            median[j] = np.median(normalised[counted, j])
    return median


def reference_predictions(motion: torch.Tensor, median: np.ndarray) -> dict[str, torch.Tensor]:
    """Each predictor's (B, T, 5, 6) predictions of a window batch's ``motion`` (normalised)."""
    return {"constant": motion.new_tensor(median).expand_as(motion), "copy_previous": motion_base(motion, "previous"),
            "linear": motion_base(motion, "linear")}


class _L1:
    """Σ |error| and count over the counted components, overall, per index k in the frame
    and per window (for the paired interval)."""

    def __init__(self, k: int):
        self.err, self.count = np.zeros(k), np.zeros(k)
        self.window_err: list[np.ndarray] = []
        self.window_count: list[np.ndarray] = []

    def add(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> None:
        err = torch.where(mask, (pred.float() - target.float()).abs(), 0.0)
        self.err += err.sum((0, 1, 3)).double().cpu().numpy()
        self.count += mask.sum((0, 1, 3)).double().cpu().numpy()
        self.window_err.append(err.sum((1, 2, 3)).double().cpu().numpy())
        self.window_count.append(mask.sum((1, 2, 3)).double().cpu().numpy())

    def result(self) -> dict:
        return {"l1": float(self.err.sum() / max(self.count.sum(), 1)),
                "l1_by_k": [float(e / max(c, 1)) for e, c in zip(self.err, self.count)]}


class _Departures:
    """The departure steps of a model's validation windows (``DEPARTURE_STD``): per window,
    how many, how many the model's departure agrees with in sign, and the L1 of the model
    and of linear on them (``score``)."""

    def __init__(self):
        self.steps: list[np.ndarray] = []
        self.agree: dict[str, list[np.ndarray]] = {"model": [], "other_images": []}
        self.err: dict[str, list[np.ndarray]] = {"model": [], "linear": []}
        self.count: list[np.ndarray] = []

    @staticmethod
    def steps_of(motion: torch.Tensor, mask: torch.Tensor, base: torch.Tensor):
        """(B, T, K) departure steps and (B, T, K) their largest departing component: a
        counted component with |a − base| ≥ ``DEPARTURE_STD``, the two motions before it in
        the window real (a window's first two motions have no linear base), the step
        before it known and not departing (an onset), and that component of the motion
        before within ``START_STD`` of the mean (a start, not a stop)."""
        B, T, K, D = motion.shape
        real = mask.any(-1).reshape(B, T * K)
        known = real.clone()
        known[:, :2] = False
        known[:, 2:] &= real[:, 1:-1] & real[:, :-2]
        departure = torch.where(mask, (motion - base).abs(), 0.0).reshape(B, T * K, D)
        size, component = departure.max(-1)
        departs = known & (size >= DEPARTURE_STD)
        # the first of a run only: after a departure the next step's base is off by it, and
        # what the flight does then (it stops accelerating) history already tells
        onset = departs.clone()
        onset[:, 0] = False
        onset[:, 1:] &= known[:, :-1] & ~departs[:, :-1]
        # from near the mean motion only: a turn or climb that stops departs against its own
        # sign, which history gives; one that starts could go either way
        before = torch.cat([motion.new_zeros(B, 1, D), motion.reshape(B, T * K, D)[:, :-1]], 1)
        start = before.gather(-1, component.unsqueeze(-1)).squeeze(-1).abs() < START_STD
        return (onset & start).reshape(B, T, K), component.reshape(B, T, K)

    def add(self, motion, mask, base, pred, pred_other) -> None:
        steps, component = self.steps_of(motion, mask, base)
        pick = component.unsqueeze(-1)
        truth = (motion - base).gather(-1, pick).squeeze(-1).sign()
        for name, p in (("model", pred), ("other_images", pred_other)):
            own = (p.float() - base).gather(-1, pick).squeeze(-1).sign()
            self.agree[name].append(((own == truth) & steps).sum((1, 2)).double().numpy())
        for name, p in (("model", pred), ("linear", base)):
            err = torch.where(mask & steps.unsqueeze(-1), (p.float() - motion).abs(), 0.0)
            self.err[name].append(err.sum((1, 2, 3)).double().numpy())
        self.count.append((mask & steps.unsqueeze(-1)).sum((1, 2, 3)).double().numpy())
        self.steps.append(steps.sum((1, 2)).double().numpy())

    def score(self, samples: int = 2000, seed: int = 0) -> dict:
        steps = np.concatenate(self.steps)
        out = {"threshold_std": DEPARTURE_STD, "steps": int(steps.sum()), "windows": int((steps > 0).sum())}
        idx = np.random.default_rng(seed).integers(0, len(steps), (samples, len(steps)))
        for name, agree in self.agree.items():
            agree = np.concatenate(agree)
            key = "agree" if name == "model" else "other_images_agree"
            boot = agree[idx].sum(1) / np.maximum(steps[idx].sum(1), 1)
            out[key] = float(agree.sum() / max(steps.sum(), 1))
            out[key + "_interval95"] = [float(q) for q in np.quantile(boot, [0.025, 0.975])]
        err, count = {k: np.concatenate(v) for k, v in self.err.items()}, np.concatenate(self.count)
        out["l1"] = float(err["model"].sum() / max(count.sum(), 1))
        out["linear_l1"] = float(err["linear"].sum() / max(count.sum(), 1))
        out["minus_linear"] = paired_l1_difference(err["model"], err["linear"], count)
        return out


def paired_l1_difference(err_a: np.ndarray, err_b: np.ndarray, count: np.ndarray, samples: int = 2000,
                         seed: int = 0) -> dict:
    """L1(a) − L1(b) over windows that count the same components (per window: Σ |error|
    of a and of b, and the count), with a 95 % percentile bootstrap interval that resamples
    windows (paired: a window's difficulty cancels). An interval below 0 means a is the
    better predictor on these windows."""
    err_a, err_b, count = (np.asarray(x, float) for x in (err_a, err_b, count))
    point = float((err_a.sum() - err_b.sum()) / max(count.sum(), 1))
    idx = np.random.default_rng(seed).integers(0, len(count), (samples, len(count)))
    boot = (err_a[idx].sum(1) - err_b[idx].sum(1)) / np.maximum(count[idx].sum(1), 1)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return {"difference": point, "interval95": [float(lo), float(hi)], "windows": int(len(count))}


def reference_l1(train_set: WindowDataset, val_set: WindowDataset, model=None, device="cpu",
                 batch_size: int = 64) -> dict:
    """The reference predictors' validation L1 (and ``model``'s, when given: its
    ``forward`` on the same batches, which needs ``val_set`` with features)."""
    median = training_median(train_set)
    K = val_set.config.motions_per_frame
    scores = {name: _L1(K) for name in PREDICTORS + (("model", "other_images") if model is not None else ())}
    departures = _Departures()
    anticipates = model is not None and getattr(model.config, "anticipation_frames", 0) > 0
    anticipation = {name: _L1(1) for name in ("model", "other_images", "copy")} if anticipates else {}
    first = {name: _L1(1) for name in ("model", "other_images", "constant", "mean")} if model is not None else {}
    counted = 0
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    with torch.no_grad():
        for start in range(0, len(val_set), batch_size):
            batch = val_set.batch(np.arange(start, min(start + batch_size, len(val_set))))
            motion, mask = batch["motion"], batch["loss_mask"]
            counted += int(mask.sum())
            references = reference_predictions(motion, median)
            for name, pred in references.items():
                scores[name].add(pred, motion, mask)
            if model is not None:
                out = model({k: v.to(device) for k, v in batch.items()})
                scores["model"].add(out["pred"].cpu(), motion, mask)
                blind = {**batch, **other_images(val_set, start, len(motion))}
                pred_other = model({k: v.to(device) for k, v in blind.items()})["pred"].cpu()
                scores["other_images"].add(pred_other, motion, mask)
                departures.add(motion, mask, motion_base(motion, "linear"), out["pred"].cpu(), pred_other)
                head = lambda x: x[:, :1, :1]  # each window's first motion: no motion history
                for name, pred in (("model", out["pred"].cpu()), ("other_images", pred_other),
                                   ("constant", references["constant"]),
                                   ("mean", torch.zeros_like(motion))):
                    first[name].add(head(pred), head(motion), head(mask))
                if anticipates:
                    score_anticipation(model, batch, blind, anticipation, device)
    if model is not None and was_training:
        model.train()
    report = {"val_windows": len(val_set), "counted_components": counted,
              "constant_median": [float(x) for x in median],
              **{name: s.result() for name, s in scores.items()}}
    if model is not None:
        report["model"]["kind"] = model.kind
        # the model against each predictor on the same windows: L1(model) − L1(predictor)
        model_err = np.concatenate(scores["model"].window_err)
        count = np.concatenate(scores["model"].window_count)
        report["model"]["minus"] = {name: paired_l1_difference(model_err, np.concatenate(scores[name].window_err), count)
                                    for name in PREDICTORS}
        report["model"]["other_images"] = {
            **report.pop("other_images"),
            "minus_own": paired_l1_difference(np.concatenate(scores["other_images"].window_err), model_err, count)}
        report["model"]["departures"] = departures.score()
        report["model"]["first_motion"] = first_motion_report(first)
        if anticipates:
            report["model"]["anticipation"] = anticipation_report(anticipation, model.config.anticipation_frames)
    return report


def score_anticipation(model, batch: dict, blind: dict, scores: dict, device) -> None:
    """Add a batch to the anticipation scores: the head's guess of each frame's mean motion
    over the next H frames (``train.model.future_mean``) with its own images and another
    window's, and the motion before the frame (what the zero-initialised head guesses)."""
    from train.model import future_mean, previous_motions

    motion, mask = batch["motion"], batch["loss_mask"]
    target, counts = future_mean(motion, mask, model.config.anticipation_frames)
    boa = model.config.boa_index
    for name, b in (("model", batch), ("other_images", blind)):
        hidden, read = model.frame_hidden({k: v.to(device) for k, v in b.items()})
        guess = model.anticipation(hidden[:, :, boa], read).cpu()
        scores[name].add(guess[:, :, None], target[:, :, None], counts[:, :, None])
    scores["copy"].add(previous_motions(motion)[:, :, 0, None], target[:, :, None], counts[:, :, None])


def anticipation_report(scores: dict, frames: int) -> dict:
    """The anticipation head's validation L1 beside copying the motion before the frame and
    beside itself blind-folded, with paired intervals: ``minus_copy`` below 0 is a head that
    knows more of the next H frames than the history's last motion; ``other_minus_own``
    above 0, one that reads it from the images."""
    err = {k: np.concatenate(s.window_err) for k, s in scores.items()}
    count = np.concatenate(scores["model"].window_count)
    return {"frames": frames, **{f"{k}_l1": s.result()["l1"] for k, s in scores.items()},
            "minus_copy": paired_l1_difference(err["model"], err["copy"], count),
            "other_minus_own": paired_l1_difference(err["other_images"], err["model"], count)}


def first_motion_report(scores: dict) -> dict:
    """Each validation window's first motion, the one predicted with no motion history (a
    closed-loop episode's first step): the model's L1 beside the constant (median) and the
    mean motion (what the residual base gives there), and beside itself with another
    window's images. ``other_minus_own`` above 0: the model reads it from the images;
    ``minus_mean`` below 0: it knows more than the mean."""
    err = {k: np.concatenate(s.window_err) for k, s in scores.items()}
    count = np.concatenate(scores["model"].window_count)
    return {"windows": int((count > 0).sum()), **{f"{k}_l1": s.result()["l1"] for k, s in scores.items()},
            "minus_mean": paired_l1_difference(err["model"], err["mean"], count),
            "minus_constant": paired_l1_difference(err["model"], err["constant"], count),
            "other_minus_own": paired_l1_difference(err["other_images"], err["model"], count)}


def other_images(val_set: WindowDataset, start: int, n: int) -> dict:
    """The image features (``dino``, ``depth``, ``image_id``) of the windows half the set
    away from windows ``start`` … ``start + n − 1``: what a model that did not look would
    not miss."""
    shifted = (np.arange(start, start + n) + len(val_set) // 2) % len(val_set)
    other = val_set.batch(shifted)
    return {k: other[k] for k in ("dino", "depth", "image_id") if k in other}


def write_reference_l1(path: str | Path, train_set: WindowDataset, val_set: WindowDataset, model=None,
                       device="cpu", log=print) -> dict | None:
    """``reference_l1`` to ``path`` (JSON), with one log line; None (nothing written) when
    there are no validation windows."""
    if not len(val_set):
        return None
    report = reference_l1(train_set, val_set, model, device)
    Path(path).write_text(json.dumps(report, indent=1))
    names = (("model",) if model is not None else ()) + PREDICTORS
    log("validation L1: " + ", ".join(f"{n} {report[n]['l1']:.4f}" for n in names) + f" ({path})")
    if model is not None:
        log("model − predictor (95 % paired bootstrap over windows): " + ", ".join(
            f"{n} {d['difference']:+.4f} [{d['interval95'][0]:+.4f}, {d['interval95'][1]:+.4f}]"
            for n, d in report["model"]["minus"].items()))
        blind = report["model"]["other_images"]
        log(f"model with another window's images: L1 {blind['l1']:.4f}, minus its own "
            f"{blind['minus_own']['difference']:+.5f} [{blind['minus_own']['interval95'][0]:+.5f}, "
            f"{blind['minus_own']['interval95'][1]:+.5f}] (above 0: it uses what it sees)")
        d = report["model"]["departures"]
        log(f"departure steps ({d['steps']}, ≥ {d['threshold_std']:g} std off linear): the model departs the "
            f"flight's way on {100 * d['agree']:.1f} % [{100 * d['agree_interval95'][0]:.1f}, "
            f"{100 * d['agree_interval95'][1]:.1f}] (with another window's images {100 * d['other_images_agree']:.1f} %); "
            f"L1 there {d['l1']:.3f}, minus linear's {d['minus_linear']['difference']:+.3f} "
            f"[{d['minus_linear']['interval95'][0]:+.3f}, {d['minus_linear']['interval95'][1]:+.3f}]")
        f = report["model"]["first_motion"]
        log(f"first motion of each window (no history; {f['windows']} windows): L1 {f['model_l1']:.4f}, the mean "
            f"motion {f['mean_l1']:.4f} (minus {f['minus_mean']['difference']:+.4f} [{f['minus_mean']['interval95'][0]:+.4f}, "
            f"{f['minus_mean']['interval95'][1]:+.4f}]); with another window's images {f['other_images_l1']:.4f} "
            f"(minus its own {f['other_minus_own']['difference']:+.4f} [{f['other_minus_own']['interval95'][0]:+.4f}, "
            f"{f['other_minus_own']['interval95'][1]:+.4f}])")
        a = report["model"].get("anticipation")
        if a:
            log(f"anticipation ({a['frames']} frames ahead): L1 {a['model_l1']:.4f}, copying the motion before "
                f"{a['copy_l1']:.4f} (minus {a['minus_copy']['difference']:+.4f} [{a['minus_copy']['interval95'][0]:+.4f}, "
                f"{a['minus_copy']['interval95'][1]:+.4f}]); with another window's images "
                f"{a['other_images_l1']:.4f} (minus its own {a['other_minus_own']['difference']:+.5f} "
                f"[{a['other_minus_own']['interval95'][0]:+.5f}, {a['other_minus_own']['interval95'][1]:+.5f}])")
    return report


def reference_report_for(dataset: str | Path, config) -> dict:
    """The report for a dataset and a ``train.trainer.TrainConfig`` (its ``data`` settings
    pick the windows, the split and the mask), without features or a model."""
    from train.data import Manifest, Normalizer

    manifest = Manifest(dataset)
    norm = Normalizer.from_stats(manifest.stats, config.data.position_scale)
    train_set = WindowDataset(manifest, "train", config.data, norm)
    val_set = WindowDataset(manifest, "val", config.data, norm)
    if not len(val_set):
        raise ValueError(f"{dataset}: no validation windows (data.val_fraction = {config.data.val_fraction})")
    return reference_l1(train_set, val_set)
