"""A rendered flight through every stage to the final manifest, then calibrate and re-run."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from sim.corrupt import inject_jump, inject_noise, real_windows
from stages import default_stages
from poses.quaternion import from_matrix as rotmat_to_qvec
from poses.quaternion import to_matrix as qvec_to_rotmat
from poses.path import relative_to_first
from quality.rules import ScoreParams, evaluate_path
from tests.conftest import shared

QUIET = {"progress": False, "log": lambda *a: None}


def cli(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def finished(tmp_path_factory, flight):
    video, truth = flight
    workdir = tmp_path_factory.mktemp("final") / "w"
    config = RunConfig(workdir=str(workdir), sources=[str(video)], workers=1,
                       stages={"sfm": {"threads": 1}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(**QUIET)
    pipe.remember()  # as `pipeline run` does: `show`/`status` then describe this run
    return pipe, truth


def test_final_manifest_matches_the_ground_truth_path(finished):
    pipe, truth = finished
    [ukf] = pipe.current_view("ukf-threshold").to_pylist()
    assert ukf["status"] == "ok" and ukf["ukf_score"] < 0.1 and ukf["drop_rule"] is None
    [row] = pipe.current_view("normalize").to_pylist()
    assert row["status"] == "ok", row["error_message"]
    frames = pq.read_table(row["frames_path"]).to_pylist()
    assert row["num_frames"] == len(frames) >= 44 and row["num_images"] == len(range(0, len(frames), 5))
    # normalised: first pose at the origin with identity rotation, mean speed 1 per frame
    p = np.array([[f["x"], f["y"], f["z"]] for f in frames])
    assert np.allclose(p[0], 0) and frames[0]["qw"] == pytest.approx(1.0)
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).mean() == pytest.approx(1.0, abs=1e-6)
    assert frames[-1]["vx"] is None and all(f["vx"] is not None for f in frames[:-1])
    # SfM's gauge (scale, rotation, origin) is gone: it equals the normalised ground truth
    gt = [truth["frames"][round(f["video_time_s"] * 15)] for f in frames]  # a 15-fps render
    centers = np.array([g["center"] for g in gt])
    quats = np.array([rotmat_to_qvec(qvec_to_rotmat(g["qvec"]).T) for g in gt])
    gt_p, _ = relative_to_first(centers, quats)
    gt_p /= np.linalg.norm(np.diff(gt_p, axis=0), axis=1).mean()
    error = np.linalg.norm(p - gt_p, axis=1)
    print(f"normalised path vs ground truth: max {error.max():.3f}, path length {len(p) - 1}")
    # relative to the first frame, that frame's orientation error (~1°) turns the whole path:
    # the error grows linearly along it
    assert error.max() < 0.03 * (len(p) - 1)
    speed, gt_speed = (np.linalg.norm(np.diff(x, axis=0), axis=1) for x in (p, gt_p))
    assert np.abs(speed - gt_speed).max() < 0.05
    # images at 3 fps, stored once by content hash, at the configured size
    import cv2
    images = [f for f in frames if f["image_sha256"]]
    assert [f["frame"] for f in images] == list(range(0, len(frames), 5))
    first = pipe.workdir / "media" / images[0]["image_path"]
    assert cv2.imread(str(first)).shape == (168, 294, 3)


def test_dataset_export_loads_with_hf_datasets(finished):
    pipe, _ = finished
    root = pipe.workdir / "dataset"
    stats = json.loads((root / "stats.json").read_text())
    assert stats["trajectories"] == 1 and len(stats["motion_std"]) == 6 and stats["hours"] > 0
    assert (root / "tum").is_dir() and len(list((root / "tum").iterdir())) == 1
    datasets = pytest.importorskip("datasets")
    # two tables, two loads (a dataset's splits share one schema)
    trajectories = datasets.load_dataset("parquet", data_files=str(root / "trajectories.parquet"), split="train")
    frames = datasets.load_dataset("parquet", data_files=str(root / "frames" / "*.parquet"), split="train")
    assert trajectories.num_rows == 1 and frames.num_rows == stats["frames"]
    frame = frames[0]
    assert (root / frame["image_path"]).is_file()  # images travel with the export
    show = cli("show", "normalize", "--workdir", pipe.workdir).stdout
    assert "after filtering" in show and "motion std" in show
    assert "clip_id=" in show  # carried columns are shown too, not only the stage's own


def test_score_trajectory_on_its_tum_file_and_colmap_model(finished):
    pipe, _ = finished
    [sfm] = pipe.current_view("sfm").to_pylist()
    [ukf] = pipe.current_view("ukf-threshold").to_pylist()
    tum = json.loads(cli("score-trajectory", sfm["tum_path"]).stdout)
    assert tum["verdict"] == "keep" and tum["score"] == pytest.approx(ukf["ukf_score"], abs=0.02)
    model = json.loads(cli("score-trajectory", sfm["model_dir"], "--fps", 15).stdout)
    assert model["verdict"] == "keep" and model["frames"] >= 40
    bad = cli("score-trajectory", Path(sfm["tum_path"]).parent / "nope.txt", check=False)
    assert bad.returncode == 2 and "nope.txt" in bad.stderr


def labeled_set(rng):
    """Real windows labeled correct, the same with known corruptions labeled incorrect."""
    params = ScoreParams()
    rows = []
    for name, centers, quats in real_windows(shared("trajectories"))[::2]:
        if np.linalg.norm(np.diff(centers, axis=0), axis=1).mean() * 15 < 0.25:
            continue
        bad = inject_jump(centers, rng, size=1.0) if len(rows) % 4 else inject_noise(centers, rng, sigma=0.3)
        for rid, path, label in ((name, centers, "correct"), (name + "+corrupt", bad, "incorrect")):
            rows.append({"reconstruction_id": rid, "label": label, "annotator": "test",
                         "labeled_at": "2026-12-13T10:00:00+00:00",
                         "ukf_score": evaluate_path(path, quats, params)["score"]})
    return rows


def test_calibrate_picks_a_threshold_and_the_rerun_touches_only_the_filter(finished, tmp_path):
    pipe, _ = finished
    [ukf] = pipe.current_view("ukf-threshold").to_pylist()
    [sfm] = pipe.current_view("sfm").to_pylist()  # labels name the reconstruction: its sfm row
    rows = labeled_set(np.random.default_rng(3))
    # the pipeline's own reconstruction of the rendered flight, labeled without a score
    # (looked up in the manifest), and the same path with known corruptions
    rows.append({"reconstruction_id": sfm["row_id"], "label": "correct", "annotator": "test",
                 "labeled_at": "2026-12-13T10:01:00+00:00", "ukf_score": None})
    from poses.io import read_path_table
    _, centers, quats, _ = read_path_table(ukf["segment_path"])
    rng = np.random.default_rng(11)
    for k, bad in enumerate([inject_jump(centers, rng, size=1.0), inject_jump(centers, rng, size=2.0, length=3),
                             inject_noise(centers, rng, sigma=0.4)]):
        rows.append({"reconstruction_id": f"{sfm['row_id']}+corrupt{k}", "label": "incorrect",
                     "annotator": "test", "labeled_at": "2026-12-13T10:02:00+00:00",
                     "ukf_score": evaluate_path(bad, quats)["score"]})
    labels = tmp_path / "labels.parquet"
    pq.write_table(pa.Table.from_pylist(rows), labels)
    out = cli("calibrate", "--labels", labels, "--workdir", pipe.workdir).stdout
    print(out)
    assert "precision" in out and "recall" in out and "AUC" in out
    report = json.loads((pipe.workdir / "calibration" / "calibration-report.json").read_text())
    assert report["scored"] == len(rows) and report["auc"] > 0.99
    assert report["precision"] > 0.95 and report["recall"] > 0.95
    assert 0.1 < report["threshold"] < 0.5
    png = pipe.workdir / "calibration" / "calibration.png"
    assert png.stat().st_size > 10_000
    artifacts = Path(__file__).parent / "artifacts"
    artifacts.mkdir(exist_ok=True)
    (artifacts / "calibration.png").write_bytes(png.read_bytes())  # for a person to look at
    # the next run: the new threshold; only the rules (ukf-threshold) re-run: not the
    # filter (ukf-score), and not normalize, whose input row did not change (still kept)
    again = Pipeline(default_stages(), pipe.config)
    assert again.params(again.by_name["ukf-threshold"]).threshold == pytest.approx(report["threshold"])
    ran = {s.name: s.ran for s in again.run(**QUIET)}
    assert ran["ukf-threshold"] == 1
    [rerun] = again.current_view("ukf-threshold").to_pylist()
    assert rerun["ukf_score"] == ukf["ukf_score"] and rerun["row_id"] != ukf["row_id"]
    assert ran["scrape"] == ran["shot-split"] == ran["caption-filter"] == ran["sfm"] == 0
    assert ran["ukf-score"] == 0 and ran["normalize"] == 0


def test_bad_inputs_to_the_last_stages_are_failed_rows_naming_the_clip(finished, tmp_path):
    from pipeline.worker import Task, run_item
    from quality.rules import ScoreParams
    from stages.normalize import Normalize, NormalizeParams
    from stages.ukf_score import UkfScore

    pipe, _ = finished
    [ukf] = pipe.current_view("ukf-threshold").to_pylist()
    gone = {**ukf, "video_path": str(tmp_path / "deleted.mp4")}
    [row] = run_item(Task(Normalize(), NormalizeParams(), "k1", gone, str(tmp_path), max_attempts=1))
    assert row["status"] == "failed" and row["error_class"] == "CorruptVideo"
    assert ukf["clip_id"] in row["error_message"] and "deleted.mp4" in row["error_message"]
    [sfm] = pipe.current_view("sfm").to_pylist()
    broken = tmp_path / "trajectory.parquet"
    broken.write_bytes(b"not parquet")
    [row] = run_item(Task(UkfScore(), ScoreParams(), "k2", {**sfm, "trajectory_path": str(broken)},
                          str(tmp_path), max_attempts=1))
    assert row["status"] == "failed" and sfm["clip_id"] in row["error_message"]
    assert "trajectory.parquet" in row["error_message"]
