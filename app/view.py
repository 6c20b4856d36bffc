"""``pipeline view CLIP --workdir W``: one reconstruction in 3-D, as a Rerun recording.

    pipeline view <clip_id> --workdir w              # → w/views/<clip_id, / as -->.rrd
    rerun w/views/<clip_id>.rrd                      # the viewer (pip install rerun-sdk)

It reads the clip's sfm row (the newest for that clip id or sfm row id), its COLMAP
model folder, its ``trajectory.parquet`` and its video, and writes one ``.rrd`` file
(``rerun-sdk``, the ``view`` extra). Entities, in the model's own units and axes
(COLMAP's: camera x right, y down, z forward; the world is the model's)::

    /clip                     TextDocument: clip, video, time range, rung, preset, numbers;
                              AnyValues: clip_id, row_id, sfm_rung, preset, status (static)
    /world                    ViewCoordinates RIGHT_HAND_Y_DOWN (static)
    /world/points             Points3D: the model's sparse points, in their colours (static)
    /world/path               LineStrips3D: the camera path through every posed frame (static)
    /world/path/measured      Points3D: camera centres SfM registered itself (green, static)
    /world/path/interpolated  Points3D: centres filled in between them (orange, static)
    /world/camera             Transform3D (camera → world) and Pinhole per posed frame,
                              the frustum green or orange like the centre; cleared in gaps
    /video                    EncodedImage (JPEG): the clip's frame at each path time

Timelines: ``frame`` (the 15-fps path index) and ``video_time`` (seconds in the video).
The frames are decoded at the path's times with one seek and one pass
(``poses.video.frames_at``), at most ``--max-height`` rows.
"""
from __future__ import annotations

import json
import math
import os
import uuid
from pathlib import Path

import numpy as np

MEASURED = (40, 200, 90)
INTERPOLATED = (255, 150, 30)
PATH = (170, 170, 170)


def add_parsers(sub) -> None:
    view = sub.add_parser("view", help="one reconstruction in 3-D: a Rerun recording (frames, "
                                       "camera path, sparse points, rung)")
    view.add_argument("clip", help="the clip id (or the sfm row id) to show")
    view.add_argument("--workdir", default="work")
    view.add_argument("--out", help="the .rrd file to write (default WORKDIR/views/CLIP.rrd)")
    view.add_argument("--max-height", type=int, default=360, help="rows of the frames stored (aspect kept)")
    view.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    import sys

    if args.max_height < 16:
        raise ValueError(f"--max-height must be at least 16, got {args.max_height}")
    try:
        import rerun  # noqa: F401
    except ImportError:
        print("pipeline view: error: it needs rerun-sdk, the `view` extra: pip install 'dronemotion[view]' "
              "(or pip install rerun-sdk)", file=sys.stderr)
        return 2
    workdir = Path(args.workdir)
    row = find_reconstruction(workdir, args.clip)
    # clip ids hold a "/" (video/shot): one file per clip, not a folder per video
    out = Path(args.out) if args.out else workdir / "views" / f"{row['clip_id'].replace('/', '--')}.rrd"
    summary = write_recording(row, out, args.max_height)
    print(json.dumps(summary))
    return 0


def find_reconstruction(workdir: Path, clip: str) -> dict:
    """The newest sfm row of ``clip`` (a clip id or an sfm row id) that has a camera path."""
    from manifests.store import read

    if not (workdir / "manifests" / "sfm").is_dir():
        raise FileNotFoundError(f"{workdir}: no sfm manifest (run the pipeline through sfm first)")
    rows = sorted(read(workdir, "sfm").to_pylist(), key=lambda r: r.get("finished_at") or "")
    mine = [r for r in rows if clip in (r.get("clip_id"), r.get("row_id"))]
    if not mine:
        known = sorted({r["clip_id"] for r in rows if r.get("clip_id")})
        listed = ", ".join(known[:10]) + (f", … ({len(known) - 10} more)" if len(known) > 10 else "")
        raise ValueError(f"{workdir}: no sfm row for clip {clip!r} (clips: {listed or 'none'})")
    usable = [r for r in mine if r.get("trajectory_path") and r.get("model_dir")]
    if not usable:
        r = mine[-1]
        why = r.get("reason") or (f"{r.get('error_class')}: {r.get('error_message')}" if r.get("error_class") else "")
        raise ValueError(f"{workdir}: clip {clip!r} has no reconstruction to show (sfm {r['status']}: {why})")
    row = usable[-1]
    for column in ("trajectory_path", "model_dir", "video_path"):
        if not row.get(column) or not Path(row[column]).exists():
            raise FileNotFoundError(f"{workdir}: clip {clip!r}: sfm row's {column} {row.get(column)!r} is missing")
    return row


def sparse_points(model_dir: str) -> tuple[np.ndarray, np.ndarray, dict]:
    """The model's 3-D points (N, 3), their colours (N, 3) uint8, and its first camera
    (width, height, focal length in pixels, principal point)."""
    import pycolmap

    model = pycolmap.Reconstruction(str(model_dir))
    points = list(model.points3D.values())
    xyz = np.array([p.xyz for p in points], float).reshape(-1, 3)
    rgb = np.array([p.color for p in points], np.uint8).reshape(-1, 3)
    camera = next(iter(model.cameras.values()))
    fx, fy = camera.focal_length_x, camera.focal_length_y
    return xyz, rgb, {"width": camera.width, "height": camera.height, "focal": (fx, fy),
                      "principal": (camera.principal_point_x, camera.principal_point_y)}


def _text(row: dict, summary: dict) -> str:
    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else v

    lines = [f"# {row['clip_id']}", "",
             f"- video: `{row.get('video_path')}` {fmt(row.get('start_s'))}–{fmt(row.get('end_s'))} s",
             f"- sfm: **{row['status']}**" + (f" ({row['reason']})" if row.get("reason") else ""),
             f"- rung: **{row.get('sfm_rung') or '–'}** (preset {row.get('preset')}, mapper {row.get('mapper')})",
             f"- path: {summary['measured']} measured, {summary['interpolated']} interpolated, "
             f"{summary['gaps']} without a pose; {summary['points']} sparse points"]
    for column in ("registered_fraction", "reproj_error", "track_length", "focal_px", "translation_observable"):
        if row.get(column) is not None:
            lines.append(f"- {column}: {fmt(row[column])}")
    return "\n".join(lines) + "\n"


def write_recording(row: dict, out: Path, max_height: int = 360) -> dict:
    """Write the recording of one sfm row to ``out`` (a temporary file renamed over it:
    a reader sees the old recording or the whole new one); returns what it holds."""
    import cv2
    import rerun as rr

    from poses.io import read_trajectory_table
    from poses.video import CorruptVideo, frames_at

    table = read_trajectory_table(row["trajectory_path"])
    xyz, rgb, camera = sparse_points(row["model_dir"])
    posed, interpolated = table["has_pose"], table["interpolated"] & table["has_pose"]
    measured = posed & ~interpolated
    try:
        frames = frames_at(row["video_path"], table["t"], max_height=max_height)  # BGR arrays
    except CorruptVideo as exc:
        raise ValueError(f"clip {row['clip_id']}: {exc}") from None
    summary = {"recording": str(out), "clip_id": row["clip_id"], "row_id": row["row_id"],
               "sfm_rung": row.get("sfm_rung"), "frames": len(frames), "measured": int(measured.sum()),
               "interpolated": int(interpolated.sum()), "gaps": int((~posed).sum()), "points": len(xyz)}

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".tmp-{uuid.uuid4().hex}-{out.name}")
    rec = rr.RecordingStream("dronemotion-view", recording_id=row["row_id"])
    rec.save(str(tmp))
    try:
        rec.log("clip", rr.TextDocument(_text(row, summary), media_type="text/markdown"), static=True)
        rec.log("clip", rr.AnyValues(clip_id=row["clip_id"], row_id=row["row_id"], sfm_rung=row.get("sfm_rung") or "",
                                     preset=row.get("preset") or "", status=row["status"]), static=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        rec.log("world/points", rr.Points3D(xyz, colors=rgb, radii=-1.5), static=True)  # radius in pixels
        centres = table["centers"]
        rec.log("world/path", rr.LineStrips3D([centres[posed]], colors=[PATH]), static=True)
        rec.log("world/path/measured", rr.Points3D(centres[measured], colors=[MEASURED], radii=-3.0), static=True)
        rec.log("world/path/interpolated", rr.Points3D(centres[interpolated], colors=[INTERPOLATED], radii=-3.0),
                static=True)
        (fx, fy), (cx, cy) = camera["focal"], camera["principal"]
        for k, image in enumerate(frames):
            rec.set_time("frame", sequence=int(table["frame"][k]))
            rec.set_time("video_time", duration=float(table["t"][k]))
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
            if not ok:
                raise ValueError(f"{row['video_path']}: frame at {table['t'][k]:.3f} s could not be encoded as JPEG")
            rec.log("video", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
            if not posed[k]:
                rec.log("world/camera", rr.Clear(recursive=True))
                continue
            w, x, y, z = table["quats"][k]  # camera → world, (w, x, y, z); Rerun wants (x, y, z, w)
            rec.log("world/camera", rr.Transform3D(translation=centres[k], quaternion=rr.Quaternion(xyzw=[x, y, z, w])))
            # the frustum at the model camera's intrinsics, scaled to the stored frame
            s = image.shape[1] / camera["width"]
            rec.log("world/camera", rr.Pinhole(focal_length=[fx * s, fy * s], principal_point=[cx * s, cy * s],
                                               width=image.shape[1], height=image.shape[0],
                                               camera_xyz=rr.ViewCoordinates.RDF,
                                               color=INTERPOLATED if interpolated[k] else MEASURED,
                                               image_plane_distance=_plane_distance(centres[posed])))
        rec.flush()
    finally:
        rec.disconnect()  # closes the file sink
    os.replace(tmp, out)
    summary["bytes"] = out.stat().st_size
    return summary


def _plane_distance(centres: np.ndarray) -> float:
    """How far from the camera its image is drawn: a fifth of the path's extent, so the
    frustum is seen beside the path whatever the model's scale."""
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) if len(centres) > 1 else 0.0
    return extent / 5 if math.isfinite(extent) and extent > 0 else 1.0
