"""The demo's last step: a final manifest → a tiny trained DVGFormer → flown in the
simulator beside the heuristics, with a report (app.demo.train_and_fly)."""
from __future__ import annotations

import json

from app.demo import train_and_fly
from train.testing import make_tiny_manifest


def test_a_manifest_trains_a_model_that_flies_beside_the_heuristics(tmp_path):
    dataset = make_tiny_manifest(tmp_path / "work", videos=2, per_video=1, frames=(45, 40))
    report = train_and_fly(dataset, tmp_path / "runs", steps=3)
    assert report.is_file() and "straight" in report.read_text()
    data = json.loads((report.parent / "report.json").read_text())
    policies = data["summary"]["policies"]
    assert len(policies) == 4 and all(p["episodes"] == 2 for p in policies.values())
    assert "constant" in policies and data["constant"]["source"] == "the statistics of dvgformer's checkpoint"
    starts = {}
    for r in data["episodes"]:
        starts.setdefault((r["scene"], r["start"]), set()).add(tuple(r["start_center"]))
        assert r["steps"] > 0 and r["distance_m"] > 0, r["policy"]  # every policy flew
    assert all(len(centers) == 1 for centers in starts.values())  # from the same starts
