"""`pipeline view CLIP --workdir W` (app/view.py): a real reconstruction written as a Rerun
recording and read back with the SDK's own reader (rerun.chunk.RrdReader).

The clip: a rendered 3-s flyover at 320×180 with three frames blurred beyond recognition,
through the real pipeline to sfm (one thread, the ladder keyframes → fast → dense): the
blurred frames get no measured pose, so the path has interpolated ones to colour apart.
Whether this CPU's SfM calls the model sound or suspect does not matter here: the
recording must hold what the row, its COLMAP model and its trajectory.parquet hold. The
ladder, not keyframes alone: on one CI machine's CPU keyframes registered only 3 of this
clip's 19 keyframes (a failed row, so no recording to test), where here it registers all."""
import json
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

rerun = pytest.importorskip("rerun", reason="rerun-sdk is not installed (the `view` extra; `dev` installs it)")

BLURRED = range(20, 23)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    import av
    import cv2

    from pipeline.config import RunConfig
    from pipeline.runner import Pipeline
    from sim.paths import Shot
    from sim.video import DemoVideo, render_video
    from stages import default_stages

    root = tmp_path_factory.mktemp("view")
    spec = DemoVideo("flyover", "flyover", fps=15, width=320, height=180, seed=1,
                     shots=[Shot("flyover", 3.0, "meadow", origin=(-150, -100), heading_deg=30)])
    render_video(spec, root / "site", root / "truth")
    video = root / "blurred.mp4"
    with av.open(str(root / "site" / "flyover.mp4")) as src, av.open(str(video), "w") as dst:
        stream = src.streams.video[0]
        out = dst.add_stream("libx264", rate=stream.average_rate)
        out.width, out.height, out.pix_fmt = stream.width, stream.height, "yuv420p"
        for k, frame in enumerate(src.decode(stream)):
            image = frame.to_ndarray(format="bgr24")
            if k in BLURRED:
                image = cv2.GaussianBlur(image, (0, 0), 12)
            for packet in out.encode(av.VideoFrame.from_ndarray(image, format="bgr24")):
                dst.mux(packet)
        for packet in out.encode():
            dst.mux(packet)
    config = RunConfig(workdir=str(root / "w"), sources=[str(video)], workers=1,
                       stages={"sfm": {"threads": 1, "ladder": ["keyframes", "fast", "dense"]}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(until="sfm", progress=False, log=lambda *a: None)
    [row] = pipe.current_view("sfm").to_pylist()
    assert row["trajectory_path"] and row["model_dir"], (row["status"], row["reason"], row["error_message"])
    return pipe.workdir, row


def read_back(path):
    """entity path → list of (static, record batch as a dict of columns)."""
    from rerun.chunk import RrdReader

    entities = {}
    for chunk in RrdReader(str(path)).store().stream():
        entities.setdefault(chunk.entity_path, []).append((chunk.is_static, chunk.to_record_batch().to_pydict()))
    return entities


def column(entities, entity, name):
    """Every value of one component of an entity, in frame order when it has a timeline."""
    rows = []
    for _, batch in entities.get(entity, []):
        if name in batch:
            frames = batch.get("frame", [None] * len(batch[name]))
            rows += [(f, v) for f, v in zip(frames, batch[name]) if v is not None]
    return [v for _, v in sorted(rows, key=lambda fv: -1 if fv[0] is None else fv[0])]


def test_the_recording_holds_frames_path_points_and_rung(workdir, tmp_path, capsys):
    import cv2
    import pycolmap

    from app.cli import main
    from poses.video import frames_at

    workdir, row = workdir
    out = tmp_path / "clip.rrd"
    assert main(["view", row["clip_id"], "--workdir", str(workdir), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    entities = read_back(out)

    # the path, as trajectory.parquet has it: measured and interpolated centres apart
    trajectory = pq.read_table(row["trajectory_path"]).to_pydict()
    centres = np.array([trajectory[c] for c in ("cx", "cy", "cz")], float).T
    interpolated = np.array(trajectory["interpolated"], bool)
    posed = ~np.isnan(centres).any(1)
    assert interpolated[list(BLURRED)].any(), "the blurred frames were measured: nothing to colour apart"
    measured_xyz = np.array(column(entities, "/world/path/measured", "Points3D:positions")[0])
    interpolated_xyz = np.array(column(entities, "/world/path/interpolated", "Points3D:positions")[0])
    assert measured_xyz == pytest.approx(centres[posed & ~interpolated], abs=1e-4)
    assert interpolated_xyz == pytest.approx(centres[interpolated], abs=1e-4)
    measured_colour = column(entities, "/world/path/measured", "Points3D:colors")[0]
    interpolated_colour = column(entities, "/world/path/interpolated", "Points3D:colors")[0]
    assert measured_colour != interpolated_colour
    assert (summary["measured"], summary["interpolated"]) == (int((posed & ~interpolated).sum()),
                                                              int(interpolated.sum()))

    # the camera per frame: at the trajectory's centres, its frustum coloured like its centre
    translations = np.array([t[0] for t in column(entities, "/world/camera", "Transform3D:translation")])
    assert translations == pytest.approx(centres[posed], abs=1e-4)
    frustum = [c[0] for c in column(entities, "/world/camera", "Pinhole:color")]
    assert [c == interpolated_colour[0] for c in frustum] == list(interpolated[posed])

    # the sparse points of the COLMAP model, in their colours
    model = pycolmap.Reconstruction(row["model_dir"])
    points = np.array(column(entities, "/world/points", "Points3D:positions")[0])
    want = np.array([p.xyz for p in model.points3D.values()])
    assert len(points) == len(want) == summary["points"] > 0
    assert np.sort(points, axis=0) == pytest.approx(np.sort(want, axis=0), abs=1e-3)

    # the clip's frames: one JPEG per path time, the video's picture
    blobs = column(entities, "/video", "EncodedImage:blob")
    assert len(blobs) == len(trajectory["t"]) == summary["frames"] == 45
    decoded = frames_at(row["video_path"], trajectory["t"])
    for k in (0, 21, 44):
        image = cv2.imdecode(np.frombuffer(bytes(blobs[k][0]), np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == decoded[k].shape == (180, 320, 3)
        assert np.abs(image.astype(float) - decoded[k]).mean() < 6  # JPEG at quality 85

    # the rung that made it, readable and as a value
    assert column(entities, "/clip", "sfm_rung")[0] == [row["sfm_rung"]]
    assert row["sfm_rung"] in ("keyframes", "fast", "dense")
    text = column(entities, "/clip", "TextDocument:text")[0][0]
    assert f"rung: **{row['sfm_rung']}**" in text and row["clip_id"] in text and f"sfm: **{row['status']}**" in text


def test_a_clip_that_is_not_there_is_named(workdir, capsys):
    from app.cli import main

    workdir, row = workdir
    assert main(["view", "no-such-clip", "--workdir", str(workdir)]) == 2
    err = capsys.readouterr().err
    assert "no sfm row for clip 'no-such-clip'" in err and row["clip_id"] in err
    # the default file: WORKDIR/views/<clip id with / as -->.rrd
    assert main(["view", row["row_id"], "--workdir", str(workdir)]) == 0
    assert (workdir / "views" / (row["clip_id"].replace("/", "--") + ".rrd")).is_file()
    assert not list((workdir / "views").glob(".tmp-*"))


def test_without_rerun_sdk_it_says_which_extra(workdir, capsys, monkeypatch):
    from app.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)  # what `import rerun` meets without the package
    assert main(["view", workdir[1]["clip_id"], "--workdir", str(workdir[0])]) == 2
    assert "dronemotion[view]" in capsys.readouterr().err
