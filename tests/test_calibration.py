"""How labels become a verdict per reconstruction, and a verdict set becomes a threshold."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from quality.calibration import choose_threshold, resolve_labels, roc_table


def labels(*rows):
    return pa.Table.from_pylist([{"reconstruction_id": r, "label": l, "annotator": a, "labeled_at": t}
                                 for r, l, a, t in rows])


def test_each_annotators_latest_label_counts_then_the_majority():
    table = labels(("r1", "incorrect", "ann", "2026-01-01T10:00"),  # changed her mind later
                   ("r1", "correct", "ann", "2026-01-01T11:00"),
                   ("r1", "correct", "bob", "2026-01-01T09:00"),
                   ("r1", "incorrect", "cat", "2026-01-01T09:30"))
    assert resolve_labels(table) == {"r1": "correct"}  # 2 correct (ann's latest, bob) : 1


def test_ties_and_skips_leave_a_reconstruction_out():
    table = labels(("tie", "correct", "ann", "2026-01-01T10:00"),
                   ("tie", "incorrect", "bob", "2026-01-01T10:00"),
                   ("skipped", "skip", "ann", "2026-01-01T10:00"),
                   ("kept", "skip", "ann", "2026-01-01T10:00"),
                   ("kept", "incorrect", "bob", "2026-01-01T10:00"))
    assert resolve_labels(table) == {"kept": "incorrect"}


def test_unknown_labels_and_missing_columns_are_errors_naming_them():
    with pytest.raises(ValueError, match="'maybe' of r1"):
        resolve_labels(labels(("r1", "maybe", "ann", "2026-01-01T10:00")))
    with pytest.raises(ValueError, match="reconstruction_id"):
        resolve_labels(pa.table({"label": ["correct"]}))


def test_the_threshold_is_the_midpoint_above_the_best_separating_score():
    scores = np.array([0.05, 0.10, 0.15, 0.30, 0.40])
    correct = np.array([True, True, True, False, False])
    chosen = choose_threshold(roc_table(scores, correct))
    assert chosen["threshold"] == pytest.approx((0.15 + 0.30) / 2)
    assert chosen["youden_j"] == 1.0 and chosen["precision"] == 1.0 and chosen["recall"] == 1.0


def test_a_tie_in_youdens_j_goes_to_the_larger_threshold():
    # keeping up to 0.1 or up to 0.3 scores the same J = 0.5: keep more data
    scores = np.array([0.1, 0.2, 0.3, 0.4])
    correct = np.array([True, False, True, False])
    table = roc_table(scores, correct)
    js = {r["score"]: round(r["tpr"] - r["fpr"], 9) for r in table["rows"]}
    assert js[0.1] == js[0.3] == max(js.values()) == 0.5
    assert choose_threshold(table)["threshold"] == pytest.approx((0.3 + 0.4) / 2)
