"""Threshold calibration for ukf-threshold from labeled reconstructions.

Labels (the annotator writes them; any tool may): a Parquet file with one row per label,
``reconstruction_id`` (the sfm row id of the reconstruction), ``label`` (``correct`` /
``incorrect`` / ``skip``), ``annotator``, ``labeled_at`` (ISO time), and optionally
``ukf_score`` (else the score is looked up in the workdir's ukf-threshold manifest).
Several labels of one reconstruction: each annotator's latest counts, then the majority;
a tie or only ``skip`` leaves it out.

The filter keeps a path when ``score ≤ threshold``. Per candidate threshold we report
precision (correct among kept), recall (kept among correct) and the rejection rate of
incorrect ones; the ROC treats "incorrect" as the positive class detected by a high
score, so AUC = P(score of an incorrect > score of a correct).

Choice rule: the threshold maximising Youden's J = TPR − FPR (incorrect rejected minus
correct rejected), ties broken by the larger threshold (keep more data); the value set
is the midpoint between that score and the next larger one, so a score equal to a
labeled correct one is kept.
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

LABELS = ("correct", "incorrect", "skip")


def resolve_labels(labels: pa.Table) -> dict[str, str]:
    """reconstruction_id → correct/incorrect (latest per annotator, then majority)."""
    missing = {"reconstruction_id", "label"} - set(labels.column_names)
    if missing:
        raise ValueError(f"labels file lacks column(s) {sorted(missing)}")
    rows = labels.to_pylist()
    rows.sort(key=lambda r: r.get("labeled_at") or "")
    latest: dict[tuple[str, str], str] = {}
    for r in rows:
        if r["label"] not in LABELS:
            raise ValueError(f"label {r['label']!r} of {r['reconstruction_id']}: expected one of {LABELS}")
        latest[(r["reconstruction_id"], r.get("annotator") or "")] = r["label"]
    votes: dict[str, Counter] = {}
    for (rid, _), label in latest.items():
        if label != "skip":
            votes.setdefault(rid, Counter())[label] += 1
    out = {}
    for rid, counter in votes.items():
        (top, n), *rest = counter.most_common() + [(None, 0)]
        if rest and rest[0][1] == n:
            continue
        out[rid] = top
    return out


def roc_table(scores: np.ndarray, correct: np.ndarray) -> dict:
    """Per candidate threshold (each distinct score, and below all): counts and rates."""
    order = np.argsort(scores)
    scores, correct = scores[order], correct[order]
    n_pos, n_neg = int((~correct).sum()), int(correct.sum())  # positive = incorrect
    candidates = np.r_[-np.inf, np.unique(scores)]
    rows = []
    for t in candidates:
        kept = scores <= t
        kept_correct = int((kept & correct).sum())
        kept_incorrect = int((kept & ~correct).sum())
        tpr = (n_pos - kept_incorrect) / n_pos if n_pos else 0.0
        fpr = (n_neg - kept_correct) / n_neg if n_neg else 0.0
        precision = kept_correct / (kept_correct + kept_incorrect) if kept.any() else 1.0
        recall = kept_correct / n_neg if n_neg else 0.0
        rows.append({"score": float(t), "kept": int(kept.sum()), "precision": precision,
                     "recall": recall, "tpr": tpr, "fpr": fpr})
    # AUC by the rank statistic (ties count half)
    neg, pos = scores[correct], scores[~correct]
    auc = float(((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum())
                / (len(pos) * len(neg))) if len(pos) and len(neg) else float("nan")
    return {"rows": rows, "auc": auc, "correct": n_neg, "incorrect": n_pos, "scores": scores.tolist()}


def choose_threshold(table: dict) -> dict:
    rows = table["rows"]
    best = max(range(len(rows)), key=lambda i: (rows[i]["tpr"] - rows[i]["fpr"], rows[i]["score"]))
    chosen = rows[best]
    higher = [r["score"] for r in rows if r["score"] > chosen["score"]]
    if chosen["score"] == -np.inf:
        value = (higher[0] / 2) if higher else 0.0
    else:
        value = (chosen["score"] + higher[0]) / 2 if higher else chosen["score"] * 1.05
    return {**chosen, "threshold": float(value), "youden_j": chosen["tpr"] - chosen["fpr"]}


def plot(table: dict, chosen: dict, current: float | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in table["rows"] if np.isfinite(r["score"])]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    fpr = [r["fpr"] for r in table["rows"]]
    tpr = [r["tpr"] for r in table["rows"]]
    ax1.plot(fpr, tpr, "-", color="tab:blue", lw=2, drawstyle="steps-post")
    ax1.plot([0, 1], [0, 1], ":", color="grey")
    ax1.plot([chosen["fpr"]], [chosen["tpr"]], "*", color="red", ms=16,
             label=f"chosen {chosen['threshold']:.3f}")
    ax1.set_xlabel("correct reconstructions rejected (FPR)")
    ax1.set_ylabel("incorrect reconstructions rejected (TPR)")
    ax1.set_title(f"ROC, AUC = {table['auc']:.3f} ({table['correct']} correct, {table['incorrect']} incorrect)")
    ax1.legend(loc="lower right")
    s = [r["score"] for r in rows]
    ax2.plot(s, [r["precision"] for r in rows], label="precision (correct among kept)", drawstyle="steps-post")
    ax2.plot(s, [r["recall"] for r in rows], label="recall (correct kept)", drawstyle="steps-post")
    ax2.axvline(chosen["threshold"], color="red", label=f"chosen {chosen['threshold']:.3f}")
    if current is not None:
        ax2.axvline(current, color="grey", ls="--", label=f"current {current:.3f}")
    ax2.set_xscale("log")
    ax2.set_xlabel("threshold on UKF score (kept when score ≤ threshold)")
    ax2.set_ylim(0, 1.05)
    ax2.legend(loc="lower right", fontsize=8)
    ax2.set_title("precision / recall of kept paths")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def calibrate(labels_path: Path, scores_by_id: dict[str, float], out_dir: Path,
              current: float | None = None) -> dict:
    labels = pq.read_table(labels_path)
    resolved = resolve_labels(labels)
    own = {}
    if "ukf_score" in labels.column_names:
        own = {r["reconstruction_id"]: r["ukf_score"] for r in labels.select(
            ["reconstruction_id", "ukf_score"]).to_pylist() if r["ukf_score"] is not None}
    ids, scores, correct, unscored = [], [], [], []
    for rid, label in sorted(resolved.items()):
        score = own.get(rid, scores_by_id.get(rid))
        if score is None or not np.isfinite(score):
            unscored.append(rid)
            continue
        ids.append(rid)
        scores.append(float(score))
        correct.append(label == "correct")
    correct = np.array(correct, bool)
    if not correct.any() or correct.all():
        raise ValueError(f"{labels_path}: need both correct and incorrect labeled reconstructions "
                         f"with a UKF score (have {int(correct.sum())} correct, "
                         f"{int((~correct).sum())} incorrect, {len(unscored)} without score)")
    table = roc_table(np.array(scores), correct)
    chosen = choose_threshold(table)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot(table, chosen, current, out_dir / "calibration.png")
    report = {"labels": str(labels_path), "labeled": len(resolved), "scored": len(ids),
              "unscored": unscored, "correct": table["correct"], "incorrect": table["incorrect"],
              "auc": table["auc"], "threshold": chosen["threshold"], "precision": chosen["precision"],
              "recall": chosen["recall"], "incorrect_rejected": chosen["tpr"],
              "correct_rejected": chosen["fpr"], "youden_j": chosen["youden_j"],
              "previous_threshold": current,
              "rule": "max Youden J (TPR-FPR), ties to the larger threshold; midpoint to the next score",
              "curve": [{k: (None if not np.isfinite(v) else v) if isinstance(v, float) else v
                         for k, v in r.items()} for r in table["rows"]],
              "plot": str(out_dir / "calibration.png")}
    (out_dir / "calibration-report.json").write_text(json.dumps(report, indent=1))
    return report
