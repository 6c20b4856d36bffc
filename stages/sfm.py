"""sfm: one clip → camera poses of its frames (pycolmap).

The clip's time range is decoded once (seek to its start, no full-video re-decode) and
sampled at 15 fps. COLMAP runs in a child process (``python -m stages.sfm SPEC``) so that
a per-clip wall-time limit can stop it (``failed: timeout``) and a segfault in C++ cannot
take the worker down. SIFT extraction, sequential matching, then mapping; the largest
model is kept. If the first round gives no model, a second round runs the incremental
mapper with relaxed thresholds (``RELAXED``).

Presets (``PRESETS``): ``paper`` is the paper's configuration; ``fast`` (default) is what
measured as accurate for far less CPU (see README, bench/sfm.py). A reconstruction that
registers every frame can still be wrong (seen: focal 40 % off, k1 ≈ 0.5, a bent path);
``suspect_reasons`` flags the signs, a suspect result is cross-checked by the other mapper
on the same matches, and one still suspect is a ``dropped`` row that keeps its files for
review.

Files per clip (under the item's key folder): ``model/`` (COLMAP), ``trajectory.parquet``
(``poses.io.trajectory_schema``: one row per 15-fps frame, gaps explicit) and
``trajectory.tum``. Scratch frames and the database live in a per-attempt scratch folder.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa

from manifests.hashing import sha256_file, sha256_json
from pipeline.config import bounded, execution_only
from pipeline.stage import Context, Result, Stage, dropped, fail, ok
from pipeline.worker import die_with_parent
from poses import FPS
from poses.align import trajectory_error
from poses.io import trajectory_schema, write_tum
from poses.path import interpolate
from poses.quaternion import camera_from_colmap, colmap_from_camera, to_matrix
from poses.video import CorruptVideo, iter_frames_at


@dataclass(frozen=True)
class Preset:
    name: str
    max_height: int
    """Frames are downscaled to at most this height before SIFT."""
    max_num_features: int
    estimate_affine_shape: bool
    domain_size_pooling: bool
    first_octave: int
    """-1 doubles the image first (COLMAP default); 0 starts at full size (≈2× cheaper)."""
    frame_step: int
    """Reconstruct every n-th 15-fps frame; the rest are interpolated (slerp / linear)."""
    mapper: str  # "incremental" | "global"
    overlap: int
    """Sequential matching window, in 15-fps frames (so subsampled clips match as far in
    time as full ones: ⌈overlap / step⌉ neighbours, at least 3)."""
    quadratic_overlap: bool = True
    guided_matching: bool = True
    global_ba_rounds: int = 3
    """Global mapper: rounds of bundle adjustment with outlier filtering (COLMAP default 3)."""
    global_retriangulate: bool = True
    """Global mapper: re-triangulate and bundle-adjust once more at the end (default on)."""
    min_frames: int = 30
    """Subsample no further than this many reconstructed frames (short clips use all)."""
    focal_prior: float = 1.2
    """Initial focal length as a multiple of the image width (COLMAP's default 1.2). Drone
    cameras are ~24 mm-equivalent (≈0.67); a prior near it avoids a wrong-focal basin."""

    def step_for(self, frames: int) -> int:
        return max(1, min(self.frame_step, frames // self.min_frames))


PRESETS = {
    "paper": Preset("paper", 1080, 512, True, True, -1, 1, "incremental", 10),
    # Chosen on bench/sfm.py clips (README: "SfM presets"): 360p, 384 plain DoG features,
    # every 4th frame, unguided matching 20 frames (1.3 s) deep, global mapper.
    "fast": Preset("fast", 360, 384, False, False, 0, 4, "global", 20, guided_matching=False,
                   focal_prior=0.7),
}

# Second round when the first gives no model: COLMAP's defaults in brackets.
RELAXED = {"init_min_num_inliers": 50,   # [100]
           "init_min_tri_angle": 4.0,     # [16°]: forward flight rarely triangulates 16°
           "abs_pose_min_num_inliers": 15,  # [30]
           "abs_pose_min_inlier_ratio": 0.15,  # [0.25]
           "init_max_forward_motion": 0.99}  # [0.95]


# Signs of a wrong reconstruction that registered every frame (README "SfM presets").
MAX_ABS_K1 = 0.15
"""Radial distortion beyond this: drone lenses are rectified or nearly so."""
FOCAL_RANGE = (0.3, 3.0)
"""Focal length, as a multiple of the larger image side, outside this range."""
MAX_REPROJ_ERROR_PX = 2.0
"""Mean reprojection error above this (pixels)."""
MIN_TRACK_LENGTH = 2.5
"""Mean observations per 3-D point below this."""
CROSS_CHECK_MIN_REGISTERED = 0.9
"""The other mapper's result replaces a suspect one only if it registers this share of its frames."""


@dataclass
class SfmParams:
    preset: Literal["fast", "paper"] = "fast"
    """``fast`` (default) or ``paper`` (exactly the paper's COLMAP settings)."""
    fps: float = bounded(float(FPS), gt=0)
    """Frame rate at which the clip is sampled (the paper: 15 fps)."""
    threads: int = execution_only(1, ge=1)
    """COLMAP threads per clip. COLMAP's default (all cores) oversubscribes under a pool:
    set workers × threads ≈ cores."""
    timeout_s: float = execution_only(1800.0, gt=0)
    """Wall-time limit per clip; past it the clip is a ``failed: timeout`` row."""
    keep_scratch: bool = execution_only(False)
    """Keep the extracted frames and COLMAP database (in the item's output folder)."""
    min_registered: float = bounded(0.5, ge=0, le=1)
    """A model registering fewer of the clip's frames than this is a failure."""


# -- frames ------------------------------------------------------------------------------
def extract_frames(video: str, start_s: float, end_s: float, fps: float, out_dir: Path,
                   max_height: int, step: int = 1) -> list[dict]:
    """The frame nearest each 1/fps tick of [start_s, end_s), from one decode pass; every
    ``step``-th (and the last) written as JPEG. One record per tick (written or not)."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    ticks = np.arange(start_s, end_s - 1e-6, 1.0 / fps)
    records = []
    for k, t, frame, rate in iter_frames_at(video, ticks, hold_last=False):
        name = f"{k:05d}.jpg"
        written = k % step == 0 or k == len(ticks) - 1
        if written:
            image = frame.to_ndarray(format="bgr24")
            if image.shape[0] > max_height:
                scale = max_height / image.shape[0]
                image = cv2.resize(image, (round(image.shape[1] * scale), max_height),
                                   interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(out_dir / name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        records.append({"frame": k, "t": t, "video_frame": int(round(t * rate)), "name": name,
                        "written": written})
    return records


# -- COLMAP (runs in the child process) ---------------------------------------------------
def run_colmap(image_dir: Path, work: Path, preset: Preset, threads: int,
               image_names: list[str] | None = None, step: int = 1) -> dict:
    import pycolmap

    # Fixed seeds: the same clip gives the same poses run after run (RANSAC and mappers
    # draw random samples; COLMAP's default seed is "random").
    pycolmap.set_random_seed(0)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    db.unlink(missing_ok=True)
    timings = {}
    started = time.process_time()
    wall = time.perf_counter()

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.max_image_size = -1  # frames are already at the preset's size
    extraction.sift.max_num_features = preset.max_num_features
    extraction.sift.estimate_affine_shape = preset.estimate_affine_shape
    extraction.sift.domain_size_pooling = preset.domain_size_pooling
    extraction.sift.first_octave = preset.first_octave
    reader = pycolmap.ImageReaderOptions()
    reader.default_focal_length_factor = preset.focal_prior
    pycolmap.extract_features(db, image_dir, image_names=image_names or [],
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    timings["extract_cpu_s"] = time.process_time() - started

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.guided_matching = preset.guided_matching
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = max(3, -(-preset.overlap // step))
    pairing.quadratic_overlap = preset.quadratic_overlap
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                              verification_options=verification, device=pycolmap.Device.cpu)
    timings["match_cpu_s"] = time.process_time() - started - timings["extract_cpu_s"]

    def incremental(relaxed: bool, out: Path):
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = threads
        options.mapper.num_threads = threads
        options.random_seed = options.mapper.random_seed = 0
        if relaxed:
            for key, value in RELAXED.items():
                setattr(options.mapper, key, value)
        return pycolmap.incremental_mapping(db, image_dir, out, options=options)

    def global_(out: Path):
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = threads
        options.mapper.num_threads = threads
        options.random_seed = options.mapper.random_seed = 0
        options.mapper.ba_num_iterations = preset.global_ba_rounds
        options.mapper.skip_retriangulation = not preset.global_retriangulate
        return pycolmap.global_mapping(db, image_dir, out, options=options)

    out = work / "sparse"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    round_used, mapper_used = 1, preset.mapper
    models = dict(global_(out) if preset.mapper == "global" else incremental(False, out))
    if not models:
        round_used, mapper_used = 2, "incremental-relaxed"
        models = dict(incremental(True, out))
    result = {"models": len(models), "round": round_used, "mapper": mapper_used}
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        result.update(summarise(best))
        suspect = suspect_reasons(result)
        if suspect:
            # Cross-check: map the same matches with the other mapper; keep whichever looks sound.
            other_name = "incremental" if mapper_used == "global" else "global"
            cross = dict(incremental(False, work / "sparse-check") if other_name == "incremental"
                         else global_(work / "sparse-check"))
            if cross:
                other = max(cross.values(), key=lambda r: r.num_reg_images())
                check = summarise(other)
                result["cross_check"] = {
                    "first_mapper": mapper_used, "first_suspect_reasons": suspect,
                    "mapper": other_name, "registered": check["registered"],
                    "suspect_reasons": suspect_reasons(check),
                    "disagreement_pct": pose_disagreement(result["poses"], check["poses"])}
                if (not suspect_reasons(check)
                        and check["registered"] >= CROSS_CHECK_MIN_REGISTERED * result["registered"]):
                    best, result["mapper"] = other, f"{other_name} (cross-check)"
                    result.update(check)
        result["suspect_reasons"] = suspect_reasons(result)
        model_dir = work / "model"
        shutil.rmtree(model_dir, ignore_errors=True)
        model_dir.mkdir()
        best.write(model_dir)
        result["model_dir"] = str(model_dir)
    timings["map_cpu_s"] = time.process_time() - started - timings["extract_cpu_s"] - timings["match_cpu_s"]
    timings["wall_s"] = time.perf_counter() - wall
    result["timings"] = timings
    return result


def summarise(rec) -> dict:
    poses = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        x, y, z, w = pose.rotation.quat  # pycolmap gives [x, y, z, w]
        poses[image.name] = {"qvec": [float(w), float(x), float(y), float(z)],
                             "tvec": [float(v) for v in pose.translation]}
    camera = next(iter(rec.cameras.values()))
    params = [float(p) for p in camera.params]
    return {"registered": len(poses), "points": rec.num_points3D(),
            "reproj_error": float(rec.compute_mean_reprojection_error()),
            "track_length": float(rec.compute_mean_track_length()),
            "camera_model": camera.model_name, "camera_params": params,
            "width": camera.width, "height": camera.height,
            "focal_px": float(camera.mean_focal_length()), "poses": poses}


def pose_disagreement(a: dict, b: dict) -> float | None:
    """ATE (% of path) between two reconstructions of the same frames, after Sim(3)."""
    common = sorted(set(a) & set(b))
    if len(common) < 3:
        return None

    def centers_rots(poses):
        centers, q_c2w = camera_from_colmap([poses[n]["qvec"] for n in common],
                                            [poses[n]["tvec"] for n in common])
        return centers, to_matrix(q_c2w)

    (ca, ra), (cb, rb) = centers_rots(a), centers_rots(b)
    return round(trajectory_error(ca, ra, cb, rb)["ate_pct"], 4)


def suspect_reasons(summary: dict) -> list[str]:
    reasons = []
    if summary.get("camera_model") in ("SIMPLE_RADIAL", "RADIAL") and len(summary["camera_params"]) > 3:
        k1 = summary["camera_params"][3]
        if abs(k1) > MAX_ABS_K1:
            reasons.append(f"radial distortion k1={k1:.2f} beyond ±{MAX_ABS_K1}")
    ratio = summary["focal_px"] / max(summary["width"], summary["height"])
    low, high = FOCAL_RANGE
    if not low <= ratio <= high:
        reasons.append(f"focal {ratio:.2f}× image size outside [{low}, {high}]")
    if summary["reproj_error"] > MAX_REPROJ_ERROR_PX:
        reasons.append(f"mean reprojection error {summary['reproj_error']:.2f} px > {MAX_REPROJ_ERROR_PX}")
    if summary["track_length"] < MIN_TRACK_LENGTH:
        reasons.append(f"mean track length {summary['track_length']:.1f} < {MIN_TRACK_LENGTH}")
    return reasons


def reconstruct_images(image_dir: Path, work: Path, preset: Preset, threads: int = 1,
                       timeout_s: float = 1800.0, image_names: list[str] | None = None,
                       step: int = 1) -> dict:
    """Run COLMAP on a folder of images in a child process; raises TimeoutError."""
    work.mkdir(parents=True, exist_ok=True)
    spec = work / "spec.json"
    out = work / "result.json"
    out.unlink(missing_ok=True)
    spec.write_text(json.dumps({"image_dir": str(image_dir), "work": str(work), "preset": asdict(preset),
                                "threads": threads, "image_names": image_names, "step": step,
                                "out": str(out)}))
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    try:
        proc = subprocess.run([sys.executable, "-m", "stages.sfm", str(spec)], env=env,
                              capture_output=True, text=True, timeout=timeout_s,
                              preexec_fn=die_with_parent)
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"COLMAP did not finish within {timeout_s:g} s") from None
    if proc.returncode != 0 or not out.exists():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"COLMAP process exited with {proc.returncode}: {' | '.join(tail)[:300]}")
    return json.loads(out.read_text())


# -- the stage -----------------------------------------------------------------------------
class Sfm(Stage):
    name = "sfm"
    upstream = "caption-filter"
    # A preset is code: editing one must re-run the clips it made.
    code_version = "6-" + sha256_json({"presets": {k: asdict(v) for k, v in PRESETS.items()},
                                       "relaxed": RELAXED})[:12]
    Params = SfmParams
    libraries = ("pycolmap", "av", "opencv-python-headless")
    resources = {"sfm": 1}
    carry = ("video_id", "title", "video_path", "video_sha256", "width", "height", "clip_id",
             "start_s", "end_s", "duration_s")
    columns = {
        "preset": pa.string(), "pycolmap_version": pa.string(), "frames": pa.int32(),
        "reconstructed": pa.int32(), "registered": pa.int32(), "registered_fraction": pa.float64(),
        "frame_gaps": pa.string(), "models": pa.int32(), "round": pa.int32(), "mapper": pa.string(),
        "points": pa.int32(), "reproj_error": pa.float64(), "track_length": pa.float64(),
        "focal_px": pa.float64(), "camera_model": pa.string(), "camera_params": pa.string(),
        "suspect_reasons": pa.string(), "cross_check": pa.string(), "timings": pa.string(),
        "model_dir": pa.string(), "trajectory_path": pa.string(), "trajectory_sha256": pa.string(),
        "tum_path": pa.string(),
    }
    unversioned = frozenset({"timings", "model_dir", "trajectory_path", "tum_path"})

    def process(self, row: dict, params: SfmParams, ctx: Context) -> Result:
        import pyarrow.parquet as pq
        import pycolmap

        if params.preset not in PRESETS:
            return fail("ValueError", f"unknown sfm preset {params.preset!r}; choose {sorted(PRESETS)}")
        preset = PRESETS[params.preset]
        scratch = ctx.staging_dir() / "scratch" if params.keep_scratch else ctx.scratch_dir()
        started = time.perf_counter()
        ticks = len(np.arange(row["start_s"], row["end_s"] - 1e-6, 1.0 / params.fps))
        step = preset.step_for(ticks)
        try:
            records = extract_frames(row["video_path"], row["start_s"], row["end_s"], params.fps,
                                     scratch / "images", preset.max_height, step)
        except CorruptVideo as exc:
            return fail("CorruptVideo", f"{row['clip_id']}: {exc}")
        decode_s = time.perf_counter() - started
        names = [r["name"] for r in records if r["written"]]
        if len(names) < 3:
            return fail("NoReconstruction", f"{row['clip_id']}: only {len(names)} frames decoded")
        try:
            result = reconstruct_images(scratch / "images", scratch, preset, params.threads,
                                        params.timeout_s, names, step)
        except TimeoutError as exc:
            return fail("timeout", f"{row['clip_id']}: {exc}")
        except RuntimeError as exc:
            return fail("ColmapError", f"{row['clip_id']}: {exc}")
        registered = len(result.get("poses", {}))
        if not result["models"] or registered / len(names) < params.min_registered:
            what = "no model" if not result["models"] else f"only {registered} of {len(names)} frames registered"
            return fail("NoReconstruction",
                        f"{row['clip_id']}: {what} after {result['round']} round(s) ({result['mapper']})")
        table, gaps = trajectory_table(records, result["poses"], step)
        staging, out_dir = ctx.staging_dir(), ctx.output_dir
        pq.write_table(table, staging / "trajectory.parquet")
        has_pose = np.asarray(table["qw"].is_valid())
        arrays = {c: table[c].to_numpy(zero_copy_only=False)[has_pose] for c in ("t", "qw", "qx", "qy", "qz", "cx", "cy", "cz")}
        q_c2w = np.stack([arrays["qw"], -arrays["qx"], -arrays["qy"], -arrays["qz"]], 1)
        write_tum(staging / "trajectory.tum", arrays["t"], np.stack([arrays[c] for c in ("cx", "cy", "cz")], 1),
                  q_c2w, "camera→world; from COLMAP world→camera")
        shutil.move(result["model_dir"], staging / "model")
        timings = {**result["timings"], "decode_s": decode_s}
        payload = {"preset": preset.name, "pycolmap_version": pycolmap.__version__,
                   "frames": len(records), "reconstructed": len(names), "registered": registered,
                   "registered_fraction": round(registered / len(names), 4),
                   "frame_gaps": json.dumps(gaps), "models": result["models"],
                   "round": result["round"], "mapper": result["mapper"], "points": result["points"],
                   "reproj_error": result["reproj_error"], "track_length": result["track_length"],
                   "focal_px": result["focal_px"], "camera_model": result["camera_model"],
                   "camera_params": json.dumps(result["camera_params"]),
                   "suspect_reasons": json.dumps(result["suspect_reasons"]),
                   "cross_check": json.dumps(result.get("cross_check")),
                   "timings": json.dumps({k: round(v, 3) for k, v in timings.items()}),
                   "model_dir": str(out_dir / "model"),
                   "trajectory_path": str(out_dir / "trajectory.parquet"),
                   "trajectory_sha256": sha256_file(staging / "trajectory.parquet"),
                   "tum_path": str(out_dir / "trajectory.tum")}
        if result["suspect_reasons"]:
            # kept for review (annotator, calibration), but not passed on as a good path
            return ok([dropped(payload, "suspect reconstruction: " + "; ".join(result["suspect_reasons"]))])
        return ok([payload])


def trajectory_table(records: list[dict], poses: dict, step: int) -> tuple[pa.Table, list]:
    """One row per 15-fps frame. Frames not reconstructed (subsampled) are interpolated
    between registered neighbours at most ``step`` apart; anything else is a gap."""
    known = [(r, poses[r["name"]]) for r in records if r["written"] and r["name"] in poses]
    t_known = np.array([r["t"] for r, _ in known])
    centers, q_c2w = camera_from_colmap(np.array([p["qvec"] for _, p in known]),
                                        np.array([p["tvec"] for _, p in known]))
    index_known = np.array([r["frame"] for r, _ in known])
    rows, gaps, gap_start = [], [], None
    for r in records:
        pos = np.searchsorted(index_known, r["frame"])
        exact = pos < len(index_known) and index_known[pos] == r["frame"]
        inside = 0 < pos < len(index_known) and index_known[pos] - index_known[pos - 1] <= step
        if exact or inside:
            if exact:
                c, q = centers[pos], q_c2w[pos]
            else:
                c, q = (a[0] for a in interpolate(t_known[pos - 1:pos + 1], centers[pos - 1:pos + 1],
                                                  q_c2w[pos - 1:pos + 1], [r["t"]]))
            q_w2c, tvec = colmap_from_camera(c, q)
            q_w2c = q_w2c if q_w2c[0] >= 0 else -q_w2c
            rows.append({"frame": r["frame"], "t": r["t"], "video_frame": r["video_frame"],
                         "registered": bool(exact), "interpolated": not exact,
                         "qw": q_w2c[0], "qx": q_w2c[1], "qy": q_w2c[2], "qz": q_w2c[3],
                         "tx": tvec[0], "ty": tvec[1], "tz": tvec[2], "cx": c[0], "cy": c[1], "cz": c[2]})
            if gap_start is not None:
                gaps.append([gap_start, r["frame"]])
                gap_start = None
        else:
            rows.append({"frame": r["frame"], "t": r["t"], "video_frame": r["video_frame"],
                         "registered": False, "interpolated": False})
            gap_start = r["frame"] if gap_start is None else gap_start
    if gap_start is not None:
        gaps.append([gap_start, records[-1]["frame"] + 1])
    return pa.Table.from_pylist(rows, schema=trajectory_schema()), gaps


def _child_main(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    result = run_colmap(Path(spec["image_dir"]), Path(spec["work"]), Preset(**spec["preset"]),
                        spec["threads"], spec.get("image_names"), spec.get("step", 1))
    tmp = Path(spec["out"] + ".tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, spec["out"])
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1]))
