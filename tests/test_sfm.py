"""The sfm stage on real frames and on rendered clips with ground truth."""
import json
from fractions import Fraction
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from stages import default_stages
from sim.video import accuracy_against
from stages.sfm import PRESETS, reconstruct_images
from tests.conftest import shared


def run_sfm(tmp_path, sources, **sfm):
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(s) for s in sources], workers=1,
                       stages={"sfm": {"threads": 1, **sfm}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(until="sfm", progress=False, log=lambda *a: None)
    return pipe.current_view("sfm").to_pylist()


def test_real_tum_office_frames_all_register():
    folder = shared("sfm", "tum_fr3_office_superglue_frames", "rgb")
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        result = reconstruct_images(folder, Path(tmp), PRESETS["fast"], threads=1, timeout_s=600)
    assert result["models"] >= 1 and result["registered"] == 17
    assert result["suspect_reasons"] == []


def test_rendered_flight_registers_every_frame_and_matches_ground_truth(tmp_path, flight):
    video, truth = flight
    [row] = run_sfm(tmp_path, [video])
    assert row["status"] == "ok", row["error_message"]
    assert row["frames"] == 45 and row["registered"] == row["reconstructed"]
    assert json.loads(row["frame_gaps"]) == []
    table = pq.read_table(row["trajectory_path"])
    assert table.num_rows == 45 and table["qw"].null_count == 0
    accuracy = accuracy_against(row["trajectory_path"], truth)
    assert accuracy["ate_pct"] < 1.0 and accuracy["rot_err_deg"] < 1.0, accuracy
    tum = Path(row["tum_path"]).read_text().splitlines()
    assert len(tum) == 46 and len(tum[1].split()) == 8
    assert (Path(row["model_dir"]) / "images.bin").exists()
    assert not any((tmp_path / "w" / "scratch" / "sfm").glob("*"))  # scratch removed
    assert Path(row["trajectory_path"]).parent.name == row["item_key"]  # files live under the item key
    timings = json.loads(row["timings"])
    assert {"extract_cpu_s", "match_cpu_s", "map_cpu_s"} <= set(timings)


def test_paper_preset_runs_the_papers_settings_on_the_same_clip(tmp_path, flight):
    """The paper's settings were applied (every 15-fps frame, no keyframe subsampling), and
    the row is either ok and right or flagged suspect, never wrong and ok. SIFT and bundle
    adjustment floats differ across CPUs: on one AMD EPYC this clip's paper-preset model
    came out with k1 = 0.96 and was rightly dropped as suspect."""
    video, truth = flight
    [row] = run_sfm(tmp_path, [video], preset="paper")
    assert row["preset"] == "paper" and row["frames"] == 45
    assert row["status"] in ("ok", "dropped"), row["error_message"]
    cross = json.loads(row["cross_check"])
    print("paper:", row["status"], row["mapper"], row["suspect_reasons"], cross)
    if row["status"] == "dropped":
        assert row["reason"].startswith("suspect reconstruction")
        assert json.loads(row["suspect_reasons"])
        return
    # incremental, unless its result looked wrong and the global mapper's was kept instead
    assert row["mapper"] == "incremental" or (row["mapper"] == "global (cross-check)" and cross["first_suspect_reasons"])
    assert row["reconstructed"] == 45  # every 15-fps frame, no subsampling
    accuracy = accuracy_against(row["trajectory_path"], truth)
    assert accuracy["ate_pct"] < 1.0, accuracy


def test_a_static_clip_is_measured_as_not_turning_and_never_becomes_a_path(tmp_path):
    """Real frames of a drone standing still (EuRoC V1_01's first 1.5 s: 2 mm and 0.18° of
    true motion). No mapper can start (every pair is PLANAR_OR_PANORAMIC), but its pairs say
    how it turned: nothing. So the first rung gives a rotation-only row (stages.sfm
    ``rotation_averaged_model``) whose every step turns less than 0.1°, centres at the
    origin, and ukf-threshold drops it as static: it never becomes a path."""
    import av
    import numpy as np

    frames = sorted(shared("sfm", "kimera_micro_euroc_static", "mav0", "cam0", "data").glob("*.png"))
    video = tmp_path / "static.mp4"
    with av.open(str(video), "w") as out:
        stream = out.add_stream("libx264", rate=Fraction(15, 1))
        first = cv2.imread(str(frames[0]))
        stream.width, stream.height, stream.pix_fmt = first.shape[1], first.shape[0], "yuv420p"
        for i, path in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(cv2.imread(str(path)), format="bgr24")
            frame.pts = i
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    # the two cheap rungs (the whole ladder would also try dense and paper: minutes here)
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(video)], workers=1,
                       stages={"sfm": {"threads": 1, "ladder": ["keyframes", "fast"]}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(until="ukf-threshold", progress=False, log=lambda *a: None)
    [row] = pipe.current_view("sfm").to_pylist()
    attempts = json.loads(row["rung_attempts"])
    print(row["status"], row["mapper"], [(a["rung"], a["outcome"], a["detail"]) for a in attempts])
    assert row["status"] == "ok" and "rotation only" in row["mapper"]
    assert row["translation_observable"] is False and row["interpolated_share"] <= 0.05
    table = pq.read_table(row["trajectory_path"]).to_pandas()
    measured = table[table["registered"]]
    assert np.allclose(measured[["cx", "cy", "cz"]].to_numpy(), 0.0)
    q = measured[["qw", "qx", "qy", "qz"]].to_numpy()
    turn = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1)))
    assert turn.max() < 0.1, turn.max()
    [verdict] = pipe.current_view("ukf-threshold").to_pylist()
    assert verdict["status"] == "dropped" and verdict["drop_rule"] == "static"


def test_wall_time_limit_becomes_a_timeout_row(tmp_path, flight):
    video, _ = flight
    [row] = run_sfm(tmp_path, [video], timeout_s=0.05)
    assert row["status"] == "failed" and row["error_class"] == "timeout"
    assert "0.05 s" in row["error_message"]


def test_kill_9_during_sfm_then_resume_recomputes_nothing_finished(tmp_path, flight):
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    video, _ = flight
    sources = []
    for i in range(3):
        copy = tmp_path / f"flight{i}.mp4"
        shutil.copy(video, copy)
        sources.append(str(copy))
    config = tmp_path / "cfg.toml"
    config.write_text(f"sources = {json.dumps(sources)}\nworkers = 1\npart_items = 1\n"
                      "[stages.sfm]\nthreads = 1\n")
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "app.cli", "run", "--until", "sfm", "--no-progress",
           "--workdir", str(tmp_path / "w"), "--config", str(config)]
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = tmp_path / "w" / "manifests" / "sfm"
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if parts.exists() and list(parts.glob("*.commit")):
            break
        time.sleep(0.05)
    time.sleep(1.0)  # into the next clip's COLMAP run
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = len(list(parts.glob("*.commit")))
    assert 1 <= finished < 3
    resumed = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"sfm              items: {3 - finished} run, {finished} cached" in resumed.stdout
    rows = Pipeline(default_stages(), RunConfig(workdir=str(tmp_path / "w"), sources=sources,
                                                stages={"sfm": {"threads": 1}})).current_view("sfm").to_pylist()
    assert len(rows) == 3 and len({r["row_id"] for r in rows}) == 3
    assert all(r["status"] == "ok" and r["registered"] == r["reconstructed"] for r in rows)


def test_trajectory_table_interpolates_subsampled_frames_and_marks_gaps():
    from stages.sfm import trajectory_table

    records = [{"frame": k, "t": k / 15, "video_frame": 2 * k, "name": f"{k:05d}.jpg",
                "written": k % 2 == 0 or k == 10} for k in range(11)]
    # frames 0..10; every 2nd reconstructed; frame 6 failed to register -> 5..7 is a gap
    poses = {f"{k:05d}.jpg": {"qvec": [1, 0, 0, 0], "tvec": [-float(k), 0, 0]}
             for k in (0, 2, 4, 8, 10)}
    table, gaps = trajectory_table(records, poses, step=2)
    rows = table.to_pylist()
    assert [r["registered"] for r in rows] == [k in (0, 2, 4, 8, 10) for k in range(11)]
    assert rows[1]["interpolated"] and rows[1]["cx"] == pytest.approx(1.0)
    assert rows[3]["cx"] == pytest.approx(3.0)
    assert gaps == [[5, 8]] and all(rows[k]["qw"] is None for k in (5, 6, 7))
    assert rows[9]["interpolated"] and rows[9]["cx"] == pytest.approx(9.0)
