"""SfM on real photographs: our default (the ladder) against pycolmap's own defaults.

Issue 21 item 5. Two real image sequences from ``../shared/data/sfm`` (read-only):

- ``kimera_micro_euroc_static``: 30 EuRoC V1_01_easy cam0 frames (752×480 grey, 20 Hz,
  1.45 s) with ground truth (``groundtruth_window_from_openvins_V1_01_easy.txt``: TUM
  format, world←body at each frame's timestamp). The camera pose is body pose × the cam0
  extrinsic ``T_BS`` (``mav0/cam0/sensor.yaml``). The GT says how far the camera moves
  (``motion``): millimetres, so translation accuracy cannot be measured here (said in the
  output, with the numbers); rotation per step can.
- ``tum_fr3_office_superglue_frames``: 17 TUM fr3 long_office_household frames at ~1 Hz,
  no ground truth. Only what needs none: frames registered, mean reprojection error, and
  how far the two methods agree (ATE of ours against pycolmap's after Sim(3), per-step
  rotation between them). Agreement is not accuracy.

How "our default" runs on an image sequence (the stage takes videos at 15 fps): the
images go through the stage's own frame code as if decoded from a video (``ImageFrames``:
``ClipFrames._decode`` fed the images as ``av.VideoFrame``s, so each is scaled to the
rung's height by one swscale call, written as JPEG q95, and keyframes are chosen by the
same ``KeyframeSelector``), one record per image in time order, and then the stage's own
``run_ladder`` runs ``SfmParams()``'s default ladder on them, COLMAP children, suspect
checks, cross-checks and localisation included; the trajectory table is the stage's
``trajectory_table`` (``MAX_INTERPOLATED_RUN``). Not re-sampled to 15 fps: every image is
a frame (EuRoC's 20 Hz is near 15 fps; TUM's 1 Hz steps are far larger than any 15-fps
step, so the keyframe selector keeps every frame). Sequential-matching windows count in
these frames.

pycolmap's defaults: ``extract_features`` (default camera mode: a camera per image,
SIMPLE_RADIAL, focal 1.2 × the larger side), ``match_exhaustive`` and
``incremental_mapping``, every option at its default except one thread, the CPU device
and a fixed random seed; on the original images (full size, grey PNG for EuRoC); the
model registering most images is kept. Each method runs in its own child process;
CPU-s are this process's plus its children's (getrusage), measured on a loaded 2-core
machine (wall times are not comparable).

Our default maps frames scaled to its first rung's height (360 rows; a sequence shorter
than 75 images up to 624, ``Preset.for_clip``), pycolmap's
defaults the images as they are: on images taller than that, pycolmap's defaults also run
on copies scaled to it (``pycolmap_defaults_same_pixels``, area-averaged PNG), so the
ratios separate what the method does from what the resolution does.

Metrics are bench/sfm.py's (``step_errors``) and sim/video.py's (``accuracy_against``),
fed a truth dict built from the GT (or, on TUM, from pycolmap's model).

Three moving real sequences with true camera poses (``--realgt``, default
``../shared/data/sfm_gt``; where they come from and how to lay them out:
bench/real_gt.md):

- ``temple``: Middlebury templeRing, 47 images 640×480 of a plaster temple from a ring
  of a spherical gantry's viewpoints around it (≈7.7° and 7.5 cm between neighbours),
  GT ``templeR_par.txt`` (K, world→camera R, t; metres). The files are not in ring order
  (two gantry configurations): the sequence is ordered by the gantry's longitude from
  ``templeR_ang.txt``, a latitude +82° image taken as the view at (−lat, lon + 180°)
  (the Middlebury README), starting after the largest gap in longitude so the walk does
  not cross it. The images are used as published: the +82° ones are turned 180° in the
  image plane against the −82° ones, and the GT describes them so.
- ``herzjesu`` / ``castle``: Strecha et al. 2008 Herz-Jesus-P25 (25) and castle-P30 (30),
  the 1152×768 copies (3/8 of 3072×2048) and their scaled GT
  (``gt_world_to_cam_1152x768.txt``), in file (capture) order. Herz-Jesu's 0013→0014 is a
  30 m jump between two walks along the same façade; castle's 0000→0001 a 24 m one.

The images have no capture times: image k is put at k / 15 s (only the order matters:
keyframes and matching windows count frames). Both methods get the same images
(pycolmap's defaults at that size, the ladder scaling them to each rung's height). With
poses as truth each method is measured on the frames it registers (mapped or localised;
``accuracy``) and on the frames both register (``accuracy_common``): ATE after Sim(3) (%
of the true path, metres), rotation error after alignment, per-step RPE (rotation,
translation relative to the step, direction) between consecutive images that both have
a pose; and the ratios ours / pycolmap's of each.

    .venv/bin/python bench/sfm_real.py      # writes bench/results/sfm_real.json
    .venv/bin/python bench/sfm_real.py --sequences temple,herzjesu,castle --realgt DIR
        # merges: the sequences run replace theirs in the file, the others are kept
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bench.sfm import cpu_seconds, step_errors  # noqa: E402
from poses.quaternion import camera_from_colmap, from_matrix, to_matrix  # noqa: E402
from stages.sfm import (MAX_INTERPOLATED_RUN, PRESETS, ClipFrames, SfmParams, run_ladder,  # noqa: E402
                        trajectory_table)

DATA = ROOT.parent / "shared" / "data" / "sfm"
EUROC = DATA / "kimera_micro_euroc_static"
TUM = DATA / "tum_fr3_office_superglue_frames"
REAL_GT = ROOT.parent / "shared" / "data" / "sfm_gt"
"""Where the moving sequences with true poses are (``--realgt``; bench/real_gt.md)."""
SAME_PIXELS = "pycolmap_defaults_same_pixels"
"""The methods' key of pycolmap's defaults on images scaled to our first rung's height."""
SEQUENCE_RATE = 15.0
"""Images without capture times are put this many per second (a frame per image)."""


# -- the sequences ------------------------------------------------------------------------
def euroc_sequence() -> dict:
    """Frames (paths, seconds from the first) and the true camera poses (COLMAP world→camera)."""
    import yaml

    cam = EUROC / "mav0" / "cam0"
    stamps = [int(line.split(",")[0]) for line in (cam / "data.csv").read_text().splitlines()
              if line and not line.startswith("#")]
    sensor = yaml.safe_load((cam / "sensor.yaml").read_text().replace("%YAML:1.0", ""))
    T_BS = np.array(sensor["T_BS"]["data"], float).reshape(4, 4)
    gt = np.loadtxt(EUROC / "groundtruth_window_from_openvins_V1_01_easy.txt", comments="#")
    frames = []
    for k, ns in enumerate(stamps):
        i = int(np.argmin(np.abs(gt[:, 0] - ns * 1e-9)))
        if abs(gt[i, 0] - ns * 1e-9) > 1e-3:
            raise SystemExit(f"no GT within 1 ms of frame {ns}")
        R_WB = to_matrix(np.r_[gt[i, 7], gt[i, 4:7]])  # file: qx qy qz qw
        R_WC, c = R_WB @ T_BS[:3, :3], gt[i, 1:4] + R_WB @ T_BS[:3, 3]
        R_cw = R_WC.T
        frames.append({"frame": k, "qvec": from_matrix(R_cw).tolist(), "tvec": (-R_cw @ c).tolist(),
                       "center": c.tolist()})
    fu, fv, cu, cv = sensor["intrinsics"]
    return {"name": "euroc_V1_01_static", "paths": [cam / "data" / f"{ns}.png" for ns in stamps],
            "times": [(ns - stamps[0]) * 1e-9 for ns in stamps], "height": sensor["resolution"][1],
            "K": [[fu, 0, cu], [0, fv, cv], [0, 0, 1]], "distortion": sensor["distortion_coefficients"],
            "truth": {"frames": frames}, "times_abs": [ns * 1e-9 for ns in stamps]}


def tum_sequence() -> dict:
    stamps = [line.strip() for line in (TUM / "timestamps.txt").read_text().splitlines() if line.strip()]
    intrinsics = json.loads((TUM / "intrinsics_tum_fr3.json").read_text())
    return {"name": "tum_fr3_office_1hz", "paths": [TUM / "rgb" / f"{s}.png" for s in stamps],
            "times": [float(s) - float(stamps[0]) for s in stamps], "truth": None, "height": intrinsics["height"],
            "K": [[intrinsics["fx"], 0, intrinsics["cx"]], [0, intrinsics["fy"], intrinsics["cy"]], [0, 0, 1]]}


def truth_frame(k: int, R_cw: np.ndarray, t: np.ndarray) -> dict:
    """One truth entry (``accuracy_against``, ``step_errors``) from a world→camera R, t."""
    R_cw, t = np.asarray(R_cw, float), np.asarray(t, float)
    return {"frame": k, "qvec": from_matrix(R_cw).tolist(), "tvec": t.tolist(), "center": (-R_cw.T @ t).tolist()}


def temple_sequence(root: Path) -> dict:
    """Middlebury templeRing ordered along the ring by the gantry's longitude
    (``templeR_ang.txt``: lat, lon, image). A +82° image is the view of (−lat, lon + 180°)
    (the set's README), so the longitude of the −82° configuration orders all 47; ties
    (0001 and 0030 are the same viewpoint, lon −180° and 180°) by file name. The ring is
    cut at its largest gap in longitude, so the sequence starts after it."""
    d = root / "templeRing"
    gt = {}
    for line in (d / "templeR_par.txt").read_text().split("\n")[1:]:
        if line.strip():
            name, *v = line.split()
            v = np.array(v, float)
            gt[name] = (v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21])
    longitude = {}
    for line in (d / "templeR_ang.txt").read_text().splitlines():
        if line.strip():
            lat, lon, name = line.split()
            longitude[name] = (float(lon) + (180.0 if float(lat) > 0 else 0.0)) % 360.0
    ring = sorted(gt, key=lambda n: (longitude[n], n))
    lon = np.array([longitude[n] for n in ring])
    gaps = np.diff(np.r_[lon, lon[0] + 360.0])
    cut = int(np.argmax(gaps)) + 1
    order = ring[cut:] + ring[:cut]
    K = np.mean([gt[n][0] for n in order], axis=0)
    return {"name": "middlebury_templeRing", "paths": [d / "images" / n for n in order],
            "times": [k / SEQUENCE_RATE for k in range(len(order))], "height": 480, "K": K.tolist(),
            "truth": {"frames": [truth_frame(k, gt[n][1], gt[n][2]) for k, n in enumerate(order)]},
            "ordering": {"by": "gantry longitude (templeR_ang.txt), +82° images at lon + 180°, "
                               "cut at the largest longitude gap",
                         "largest_gap_deg": round(float(gaps.max()), 2),
                         "longitude_step_deg_median": round(float(np.median(np.diff(lon))), 2),
                         "images": order}}


def strecha_sequence(root: Path, scene: str, name: str) -> dict:
    """A Strecha 2008 scene's 1152×768 copies in file order with their scaled GT
    (``gt_world_to_cam_1152x768.txt``: name fx fy cx cy R(9) t(3), world→camera, metres)."""
    d = root / scene
    rows = [line.split() for line in (d / "gt_world_to_cam_1152x768.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    rows.sort(key=lambda r: r[0])
    frames, Ks = [], []
    for k, r in enumerate(rows):
        v = np.array(r[1:], float)
        Ks.append([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1]])
        frames.append(truth_frame(k, v[4:13].reshape(3, 3), v[13:16]))
    return {"name": name, "paths": [d / "images_1152x768" / r[0] for r in rows],
            "times": [k / SEQUENCE_RATE for k in range(len(rows))], "height": 768,
            "K": np.mean(Ks, axis=0).tolist(), "truth": {"frames": frames},
            "ordering": {"by": "file name (capture order)", "images": [r[0] for r in rows]}}


def true_motion(truth: dict) -> dict:
    """How the true camera moves in a moving sequence (metres, degrees): path, steps
    between consecutive images, the jumps (steps over 3× the median), rotation per step."""
    centers, q_c2w = camera_from_colmap([f["qvec"] for f in truth["frames"]], [f["tvec"] for f in truth["frames"]])
    R = to_matrix(q_c2w)
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    turns = np.array([angle_deg(R[k].T @ R[k + 1]) for k in range(len(R) - 1)])
    jumps = [{"from": int(k), "to": int(k) + 1, "m": round(float(steps[k]), 3), "deg": round(float(turns[k]), 1)}
             for k in np.flatnonzero(steps > 3 * np.median(steps))]
    return {"path_length_m": round(float(steps.sum()), 3), "step_m_median": round(float(np.median(steps)), 4),
            "step_m_min": round(float(steps.min()), 4), "step_m_max": round(float(steps.max()), 4),
            "extent_m": round(float(max(np.linalg.norm(a - b) for a in centers for b in centers)), 3),
            "rotation_per_step_deg_median": round(float(np.median(turns)), 2),
            "rotation_per_step_deg_max": round(float(turns.max()), 2), "jumps": jumps}


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def motion(truth: dict, focal_px: float) -> dict:
    """How much the true camera moves: path length, largest distance between any two
    centres, rotation per step and overall; and the parallax such a baseline gives at
    1, 3 and 10 m (degrees, and pixels at ``focal_px``)."""
    centers, q_c2w = camera_from_colmap([f["qvec"] for f in truth["frames"]], [f["tvec"] for f in truth["frames"]])
    R = to_matrix(q_c2w)
    span = max(np.linalg.norm(a - b) for a in centers for b in centers)
    steps = [angle_deg(R[k].T @ R[k + 1]) for k in range(len(R) - 1)]
    overall = max(angle_deg(R[0].T @ r) for r in R)
    return {"path_length_mm": round(1000 * float(np.linalg.norm(np.diff(centers, axis=0), axis=1).sum()), 2),
            "max_baseline_mm": round(1000 * float(span), 2),
            "rotation_per_step_deg_mean": round(float(np.mean(steps)), 4),
            "rotation_max_from_first_deg": round(overall, 4),
            "parallax_of_max_baseline": {f"{d}m": {"deg": round(float(np.degrees(span / d)), 4),
                                                   "px": round(float(focal_px * span / d), 3)} for d in (1, 3, 10)}}


def original_gt_motion(times_abs: list[float]) -> dict:
    """A cross-check of the window GT's motion with the other GT file shipped beside it
    (``..._original.txt``, 200 Hz, which starts 1.04 s into the 1.45-s window): how far
    the body moves there over the frames it covers."""
    gt = np.loadtxt(EUROC / "groundtruth_window_from_openvins_V1_01_easy_original.txt", comments="#")
    inside = gt[(gt[:, 0] >= times_abs[0] - 1e-3) & (gt[:, 0] <= times_abs[-1] + 1e-3)]
    if len(inside) < 2:
        return {"samples": int(len(inside))}
    R = to_matrix(np.c_[inside[:, 7], inside[:, 4:7]])
    span = max(np.linalg.norm(a - b) for a in inside[:, 1:4] for b in inside[:, 1:4])
    return {"samples": int(len(inside)), "from_s": round(float(inside[0, 0] - times_abs[0]), 3),
            "to_s": round(float(inside[-1, 0] - times_abs[0]), 3),
            "body_max_baseline_mm": round(1000 * float(span), 2),
            "rotation_max_from_first_deg": round(max(angle_deg(R[0].T @ r) for r in R), 4)}


# -- our default ------------------------------------------------------------------------
class ImageFrames(ClipFrames):
    """``ClipFrames`` over image files: the stage's own ``_decode`` (one swscale call per
    frame to the rung's height, JPEG q95, keyframes by ``KeyframeSelector`` on grey frames
    ≤ ``TRACK_HEIGHT``) fed with the images as video frames, one per image in time order."""

    def __init__(self, paths: list[Path], times: list[float], scratch: Path):
        super().__init__(video="", ticks=np.asarray(times, float), scratch=scratch, track=True)
        self.paths = paths

    def _frames(self, video, ticks, hold_last=False, skip_unneeded=False):
        """What ``iter_frames_at`` yields (index, time, frame, rate), from the image files."""
        import av
        import cv2

        for k, (path, t) in enumerate(zip(self.paths, ticks)):
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)  # a grey PNG gives three equal channels
            yield k, float(t), av.VideoFrame.from_ndarray(image, format="bgr24"), 1.0

    def _decode(self, max_height: int) -> None:
        import stages.sfm as stage

        decode, stage.iter_frames_at = stage.iter_frames_at, self._frames
        try:
            super()._decode(max_height)
        finally:
            stage.iter_frames_at = decode
        for r in self.records:
            r["video_frame"] = r["frame"]  # the image's index: what the truth is keyed by


def database_stats(db: Path) -> dict:
    """What the matches say before mapping: SIFT keypoints per image (grey input works if
    these are in the hundreds), verified pairs by COLMAP's two-view configuration, their
    inliers (PLANAR_OR_PANORAMIC: a homography explains the matches as well as epipolar
    geometry does: pure rotation, no baseline, or a plane)."""
    import pycolmap

    names = {int(v): k for k, v in pycolmap.TwoViewGeometryConfiguration.__members__.items()}
    database = pycolmap.Database.open(db)
    try:
        images = database.read_all_images()
        keypoints = [database.num_keypoints_for_image(im.image_id) for im in images]
        _, geometries = database.read_two_view_geometries()
        configs, inliers = {}, []
        for g in geometries:
            name = names.get(int(g.config), str(g.config))
            configs[name] = configs.get(name, 0) + 1
            inliers.append(len(g.inlier_matches))
    finally:
        database.close()
    return {"images": len(images), "keypoints_per_image_mean": round(float(np.mean(keypoints)), 1) if keypoints else 0,
            "keypoints_per_image_min": int(min(keypoints)) if keypoints else 0,
            "pairs_verified": len(geometries), "pair_configs": configs,
            "inliers_per_pair_median": float(np.median(inliers)) if inliers else None}


def run_default(seq: dict, work: Path, timeout_s: float = 1800.0) -> dict:
    import pyarrow.parquet as pq

    params = SfmParams(threads=1, timeout_s=timeout_s)
    cpu0, started = cpu_seconds(), time.perf_counter()
    frames = ImageFrames(seq["paths"], seq["times"], work / "scratch")
    ladder = run_ladder(params.rungs(), frames, work / "scratch", params, started)
    cpu = cpu_seconds() - cpu0
    attempts, chosen = ladder["attempts"], ladder["chosen"]
    out = {"method": "default (ladder)", "cpu_s": round(cpu, 1), "wall_s": round(time.perf_counter() - started, 1),
           "keyframes": frames.keyframes,
           "attempts": [{k: v for k, v in a.items() if k in ("rung", "outcome", "detail", "mapped", "map_registered",
                                                              "localised", "registered", "mapper", "matcher",
                                                              "focal_calibration", "fixed_intrinsics", "revisits",
                                                              "refinement", "sift", "upsampled",
                                                              "joint_adjustment")}
                        for a in attempts]}
    for a in out["attempts"]:
        db = work / "scratch" / f"colmap-{a['rung']}" / "database.db"
        if db.exists():
            a["database"] = database_stats(db)
    if chosen is None:
        out.update(status="failed", registered=0, frames=len(frames.records))
        return out
    result = chosen["result"]
    poses = {**result["poses"], **(result.get("localised") or {})}
    records = [{**r, "written": r["frame"] in set(chosen["selected"])} for r in frames.records]
    table, gaps = trajectory_table(records, poses, max_run=MAX_INTERPOLATED_RUN)
    path = work / "default.parquet"
    pq.write_table(table, path)
    obs = result.get("observability") or {}
    out.update(status="dropped (suspect)" if result["suspect_reasons"] else "ok", rung=chosen["rung"],
               frames=len(records), registered=len(poses), map_registered=len(result["poses"]),
               localised=len(result.get("localised") or {}),
               interpolated=int(np.sum(table["interpolated"].to_numpy(zero_copy_only=False))),
               models=result["models"], mapper=result["mapper"], reproj_error_px=round(result["reproj_error"], 3),
               points=result["points"], focal_px=round(result["focal_px"], 1),
               image_height=result["height"], camera_model=result["camera_model"],
               camera_params=[round(p, 4) for p in result["camera_params"]],
               suspect_reasons=result["suspect_reasons"], cross_check=result.get("cross_check"),
               translation_observable=obs.get("translation_observable"),
               observability={k: v for k, v in obs.items() if isinstance(v, (int, float, bool))},
               trajectory=str(path), _poses=poses, _records=records)
    return out


# -- pycolmap's defaults (child process) -----------------------------------------------------
def defaults_child(spec_path: str) -> int:
    import pycolmap

    from stages.sfm import summarise

    spec = json.loads(Path(spec_path).read_text())
    work, image_dir = Path(spec["work"]), Path(spec["image_dir"])
    pycolmap.set_random_seed(0)
    db = work / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    pycolmap.extract_features(db, image_dir, image_names=spec["names"], extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1
    out_dir = work / "sparse"
    out_dir.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(db, image_dir, out_dir, options=options)
    result = {"models": len(models), "database": database_stats(db),
              "model_sizes": sorted((r.num_reg_images() for r in models.values()), reverse=True)}
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        summary = summarise(best)
        result.update({k: summary[k] for k in ("registered", "points", "reproj_error", "track_length", "poses",
                                                "camera_model", "width", "height")})
        result["focal_px"] = [round(float(c.mean_focal_length()), 1) for c in best.cameras.values()]
        result["cameras"] = len(best.cameras)
        result["extra_params"] = [[round(float(p), 4) for p in c.params[3:]] for c in best.cameras.values()]
        result["observability"] = {k: v for k, v in (summary.get("observability") or {}).items()
                                   if isinstance(v, (int, float, bool))}
    Path(spec["out"]).write_text(json.dumps(result))
    return 0


def scaled_images(paths: list[Path], out_dir: Path, max_height: int) -> Path:
    """Copies of ``paths`` at most ``max_height`` rows high (area-averaged, lossless PNG
    under the same names): the pixels our default maps, for pycolmap's defaults too."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        height, width = image.shape[:2]
        if height > max_height:
            size = (round(width * max_height / height), max_height)
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out_dir / path.name), image)
    return out_dir


def run_defaults(seq: dict, work: Path, timeout_s: float, max_height: int | None = None) -> dict:
    """pycolmap's defaults on the sequence's images, or with ``max_height`` on copies
    scaled to that height (what our default's first rung sees)."""
    work.mkdir(parents=True, exist_ok=True)
    spec, out = work / "spec.json", work / "result.json"
    image_dir = seq["paths"][0].parent
    if max_height is not None:
        image_dir = scaled_images(seq["paths"], work / f"images-{max_height}", max_height)
    spec.write_text(json.dumps({"work": str(work), "image_dir": str(image_dir), "out": str(out),
                                "names": [p.name for p in seq["paths"]]}))
    cpu0, wall0 = cpu_seconds(), time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, __file__, "--defaults-child", str(spec)], capture_output=True,
                              text=True, timeout=timeout_s,
                              env={"OMP_NUM_THREADS": "1", **__import__("os").environ})
    except subprocess.TimeoutExpired:  # the child is killed; its CPU is not counted
        return {"method": "pycolmap defaults", "status": "timeout", "wall_s": round(time.perf_counter() - wall0, 1),
                "detail": f"stopped after {timeout_s:.0f} s wall", "registered": 0, "frames": len(seq["paths"])}
    cpu, wall = cpu_seconds() - cpu0, time.perf_counter() - wall0
    entry = {"method": "pycolmap defaults" + (f" at {max_height}p" if max_height else ""),
             "cpu_s": round(cpu, 1), "wall_s": round(wall, 1)}
    if proc.returncode != 0 or not out.exists():
        entry.update(status="error", detail=(proc.stderr or proc.stdout)[-500:])
        return entry
    result = json.loads(out.read_text())
    entry["database"] = result["database"]
    if not result["models"]:
        entry.update(status="failed", detail="no model", registered=0, frames=len(seq["paths"]))
        return entry
    import pyarrow.parquet as pq

    index = {p.name: k for k, p in enumerate(seq["paths"])}
    records = [{"frame": k, "t": float(t), "video_frame": k, "name": f"{k:05d}", "written": True}
               for k, t in enumerate(seq["times"])]
    poses = {f"{index[name]:05d}": pose for name, pose in result["poses"].items()}
    table, _ = trajectory_table(records, poses)  # every image was mapped: no interpolation
    path = work / "defaults.parquet"
    pq.write_table(table, path)
    entry.update(status="ok", frames=len(records), registered=result["registered"], models=result["models"],
                 model_sizes=result["model_sizes"],
                 reproj_error_px=round(result["reproj_error"], 3), points=result["points"],
                 cameras=result["cameras"], focal_px=result["focal_px"], image_height=result["height"],
                 camera_model=result["camera_model"], extra_params=result["extra_params"],
                 translation_observable=result["observability"].get("translation_observable"),
                 observability=result["observability"], trajectory=str(path), _poses=poses, _records=records)
    return entry


# -- measuring -------------------------------------------------------------------------------
def truth_from_poses(poses: dict, records: list[dict]) -> dict:
    """A method's poses as a truth dict (``accuracy_against``, ``step_errors``): to compare two methods."""
    frames = []
    for r in records:
        if r["name"] in poses:
            p = poses[r["name"]]
            center, _ = camera_from_colmap(p["qvec"], p["tvec"])
            frames.append({"frame": r["video_frame"], "qvec": p["qvec"], "tvec": p["tvec"], "center": center.tolist()})
    return {"frames": frames}


def measure(entry: dict, truth: dict) -> dict:
    """ATE (after Sim(3), % of path and mm in the truth's units) and per-step RPE."""
    from sim.video import accuracy_against

    acc = accuracy_against(entry["trajectory"], truth)
    out = {"ate_pct": round(acc["ate_pct"], 3), "ate_mm": round(1000 * acc["ate_rmse"], 3),
           "rot_err_deg": round(acc["rot_err_deg"], 4), "sim3_scale": round(float(acc["scale"]), 6),
           **step_errors(entry["trajectory"], truth, acc["scale"])}
    if "rotation only" in (entry.get("mapper") or ""):
        # every centre held at the origin: positions, steps and directions are not measured
        out.update({k: None for k in out if k.startswith(("ate", "sim3", "rpe_trans", "rpe_dir"))})
        out["rpe_by_step"] = {k: [v[0], None, None] for k, v in out["rpe_by_step"].items()}
    return out


def focal_check(entry: dict, seq: dict) -> dict:
    """The one truth the TUM frames have: the calibrated focal length. Each method's focal
    length (and mean reprojection error) in pixels of the original image size (ours maps
    frames scaled to its first rung's height), and its error against the calibration."""
    true = (seq["K"][0][0] + seq["K"][1][1]) / 2
    scale = seq["height"] / entry["image_height"]
    focals = np.atleast_1d(np.asarray(entry["focal_px"], float)) * scale
    return {"focal_px_full_res": [round(float(f), 1) for f in focals] if len(focals) > 1 else round(float(focals[0]), 1),
            "focal_error_pct": round(float(100 * (np.mean(focals) / true - 1)), 2),
            "focal_error_pct_worst": round(float(100 * np.max(np.abs(focals / true - 1))), 2),
            "reproj_error_px_full_res": round(entry["reproj_error_px"] * scale, 3)}


def measure_on(entry: dict, truth: dict, frames: set[int]) -> dict:
    """``measure`` on the truth's frames in ``frames`` only (a method's registered frames,
    or those both methods register): ATE and rotation error over those frames, RPE over the
    steps between consecutive images that are both among them. Adds the ATE in metres and
    the true path it is a share of (the GT here is metric)."""
    from poses.align import path_length

    sub = {"frames": [f for f in truth["frames"] if f["frame"] in frames]}
    if len(sub["frames"]) < 3:
        return {"frames": len(sub["frames"]), "note": "fewer than 3 frames: no Sim(3) alignment"}
    m = measure(entry, sub)
    path = path_length(np.array([f["center"] for f in sorted(sub["frames"], key=lambda f: f["frame"])]))
    ate_m = None if m["ate_mm"] is None else round(m["ate_mm"] / 1000, 4)  # None: a rotation-only row
    return {"frames": len(sub["frames"]), "ate_m": ate_m, "path_length_m": round(path, 3), **m}


def registered_frames(entry: dict) -> set[int]:
    """The images a method registered (mapped or localised), by index in the sequence."""
    index = {r["name"]: r["video_frame"] for r in entry["_records"]}
    return {index[name] for name in entry["_poses"] if name in index}


RATIO_KEYS = ("ate_pct", "ate_mm", "rot_err_deg", "rot_err_deg_per_step", "rpe_trans_rel_median",
              "rpe_dir_deg_median")


def ratios(mine: dict, ref: dict, key: str = "accuracy") -> dict:
    """Our default's numbers over pycolmap defaults' (below 1: ours is smaller): CPU-s,
    mean reprojection error and |focal error| where both have a model, ATE and RPE where
    there is ground truth (``key``: on each method's own frames, ``accuracy``, or on the
    frames both register, ``accuracy_common``)."""
    def ratio(a, b):
        return round(a / b, 2) if a is not None and b else None

    out = {"cpu_s": ratio(mine.get("cpu_s"), ref.get("cpu_s"))}
    if "reproj_error_px_full_res" in mine and "reproj_error_px_full_res" in ref:
        out["reproj_error_px_full_res"] = ratio(mine["reproj_error_px_full_res"], ref["reproj_error_px_full_res"])
        out["abs_focal_error"] = ratio(abs(mine["focal_error_pct"]), abs(ref["focal_error_pct"]))
    if key in mine and key in ref:
        out.update({k: ratio(mine[key].get(k), ref[key].get(k)) for k in RATIO_KEYS})
    return out


PAIRED_KEYS = ("rot_err_deg_per_step", "rpe_trans_rel_mean", "rpe_dir_deg_mean")
PAIRED_BLOCK = 4
"""Steps per block in the paired bootstrap: neighbouring steps share a frame (and a
localised frame's error), so they are drawn together."""


def step_pairs(a: dict, b: dict, column: int) -> np.ndarray:
    """(ours, theirs) per step both measured, from two ``rpe_by_step`` dicts' ``column``;
    empty when too few steps for the block bootstrap or the reference's mean is 0."""
    steps = sorted(set(a) & set(b), key=int)
    pairs = np.array([(a[k][column], b[k][column]) for k in steps
                      if a[k][column] is not None and b[k][column] is not None]).reshape(-1, 2)
    return pairs if len(pairs) >= 2 * PAIRED_BLOCK and pairs[:, 1].mean() > 0 else pairs[:0]


def block_draws(rng, n: int, rounds: int) -> np.ndarray:
    """``rounds`` moving-block bootstrap resamples of ``n`` steps (``PAIRED_BLOCK`` long)."""
    starts = rng.integers(0, n - PAIRED_BLOCK + 1, (rounds, math.ceil(n / PAIRED_BLOCK)))
    return (starts[:, :, None] + np.arange(PAIRED_BLOCK)).reshape(rounds, -1)[:, :n]


def paired_steps(mine: dict, ref: dict, rounds: int = 4000, seed: int = 0) -> dict:
    """Our default against pycolmap's defaults step by step, over the steps both measured
    (``rpe_by_step`` of each one's ``accuracy_common``: both aligned on the frames both
    register): per measure (rotation, relative translation, direction) the ratio of the
    means and its 95 % interval by a paired moving-block bootstrap over the steps
    (``PAIRED_BLOCK``), the ratio of the medians, and how many steps ours has the smaller
    error. An interval that holds 1: the two cannot be told apart on these steps. Not
    resampled: each method's one Sim(3) scale, which every translation step shares."""
    a, b = mine.get("rpe_by_step") or {}, ref.get("rpe_by_step") or {}
    out = {"steps": len(set(a) & set(b)), "block": PAIRED_BLOCK}
    rng = np.random.default_rng(seed)
    for i, key in enumerate(PAIRED_KEYS):
        pairs = step_pairs(a, b, i)
        if not len(pairs):
            continue
        n = len(pairs)
        draws = block_draws(rng, n, rounds)
        ratio = pairs[draws, 0].mean(axis=1) / np.maximum(pairs[draws, 1].mean(axis=1), 1e-12)
        low, high = np.percentile(ratio, [2.5, 97.5])
        out[key] = {"steps": n, "ratio_of_means": round(float(pairs[:, 0].mean() / pairs[:, 1].mean()), 3),
                    "ratio_ci95": [round(float(low), 3), round(float(high), 3)],
                    "ratio_of_medians": round(float(np.median(pairs[:, 0]) / max(np.median(pairs[:, 1]), 1e-12)), 3),
                    "steps_ours_smaller": int(np.sum(pairs[:, 0] < pairs[:, 1]))}
    return out


def pooled_over_sequences(sequences: dict, rounds: int = 4000, seed: int = 0) -> dict:
    """Our default against pycolmap's defaults over every moving sequence with true poses
    at once: per measure, the geometric mean over the sequences of each one's ratio of
    means (``paired_steps``), so each sequence counts once whatever its length or its
    error's size, with a 95 % interval from the same moving-block bootstrap drawn within
    each sequence; the per-sequence ratios, the worst one, and how many are below 1; and
    which ``stages/sfm.py`` the entries ran with (``one_code_version``: all the same)."""
    pairs_by_set = {}
    for name, entry in sequences.items():
        methods = entry.get("methods") or {}
        a = ((methods.get("default") or {}).get("accuracy_common") or {}).get("rpe_by_step")
        b = ((methods.get("pycolmap_defaults") or {}).get("accuracy_common") or {}).get("rpe_by_step")
        if a and b:
            pairs_by_set[name] = (a, b)
    # which stages/sfm.py each pooled entry ran with: more than one, and the pool mixes versions
    versions = sorted({(sequences[name].get("run") or {}).get("stages_sfm_sha256_after", "unknown")
                       for name in pairs_by_set})
    out = {"sequences": sorted(pairs_by_set), "block": PAIRED_BLOCK, "stages_sfm_sha256": versions,
           "one_code_version": len(versions) == 1}
    rng = np.random.default_rng(seed)
    for i, key in enumerate(PAIRED_KEYS):
        logs, draws_log, per_set = [], [], {}
        for name, (a, b) in sorted(pairs_by_set.items()):
            pairs = step_pairs(a, b, i)
            if not len(pairs):
                continue
            draws = block_draws(rng, len(pairs), rounds)
            ratio = max(pairs[:, 0].mean(), 1e-12) / pairs[:, 1].mean()
            per_set[name] = float(ratio)
            logs.append(math.log(ratio))
            draws_log.append(np.log(np.maximum(pairs[draws, 0].mean(axis=1), 1e-12)
                                    / np.maximum(pairs[draws, 1].mean(axis=1), 1e-12)))
        if not logs:
            continue
        low, high = np.exp(np.percentile(np.mean(draws_log, axis=0), [2.5, 97.5]))
        out[key] = {"sequences": len(logs), "geometric_mean_ratio": round(math.exp(float(np.mean(logs))), 3),
                    "ratio_ci95": [round(float(low), 3), round(float(high), 3)],
                    "per_sequence": {k: round(v, 3) for k, v in per_set.items()},
                    "worst": round(max(per_set.values()), 3),
                    "sequences_ours_smaller": sum(v < 1 for v in per_set.values())}
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "sfm_real.json"))
    parser.add_argument("--sequences", default="euroc,tum",
                        help="comma-separated: euroc, tum (../shared/data/sfm); temple, herzjesu, castle, fountain, "
                             "entry (--realgt)")
    parser.add_argument("--realgt", default=str(REAL_GT),
                        help="folder holding templeRing/, strecha_Herz-Jesus-P25/, strecha_castle-P30/, "
                             "strecha_fountain-P11/, strecha_entry-P10/ "
                             "(bench/real_gt.md)")
    parser.add_argument("--fresh", action="store_true",
                        help="write --out anew instead of merging into it (default: the sequences run replace "
                             "their entries, the others are kept)")
    parser.add_argument("--timeout-s", type=float, default=1800.0,
                        help="wall-time limit per method and sequence (pycolmap's child; the ladder's timeout_s)")
    parser.add_argument("--pool", action="store_true",
                        help="only recompute --out's pooled summary over its sequences (pooled_over_sequences)")
    parser.add_argument("--defaults-child", metavar="SPEC", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.defaults_child:
        return defaults_child(args.defaults_child)
    if args.pool:  # the pooled summary of --out's sequences, recomputed in place
        out = Path(args.out)
        written = json.loads(out.read_text())
        written["pooled"] = pooled_over_sequences(written["sequences"])
        out.write_text(json.dumps(written, indent=1, default=str))
        print(json.dumps(written["pooled"], indent=1))
        return 0
    import cv2
    import pycolmap

    run_started = time.perf_counter()
    realgt = Path(args.realgt)
    loaders = {"euroc": euroc_sequence, "tum": tum_sequence,
               "temple": lambda: temple_sequence(realgt),
               "herzjesu": lambda: strecha_sequence(realgt, "strecha_Herz-Jesus-P25", "strecha_herzjesu_P25"),
               "castle": lambda: strecha_sequence(realgt, "strecha_castle-P30", "strecha_castle_P30"),
               "fountain": lambda: strecha_sequence(realgt, "strecha_fountain-P11", "strecha_fountain_P11"),
               "entry": lambda: strecha_sequence(realgt, "strecha_entry-P10", "strecha_entry_P10")}
    keys = args.sequences.split(",")
    unknown = [k for k in keys if k not in loaders]
    if unknown:
        parser.error(f"unknown sequence(s) {unknown}; choose from {list(loaders)}")
    report = {"command": [Path(sys.executable).name, *sys.argv], "pycolmap_version": pycolmap.__version__,
              "stages_sfm_sha256": hashlib.sha256((ROOT / "stages" / "sfm.py").read_bytes()).hexdigest(),
              "ladder": list(SfmParams().ladder), "cpu_note": "CPU-s on a loaded 2-core machine, one thread",
              "date": time.strftime("%Y-%m-%d", time.gmtime()), "sequences": {}}
    run = {k: report[k] for k in ("command", "pycolmap_version", "stages_sfm_sha256", "ladder", "date")}
    with tempfile.TemporaryDirectory() as tmp:
        for key in keys:
            seq = loaders[key]()
            entry = {"frames": len(seq["paths"]), "duration_s": round(seq["times"][-1], 3)}
            moving = "ordering" in seq  # the moving sequences with true poses
            if moving:
                entry["image_size"] = list(cv2.imread(str(seq["paths"][0])).shape[1::-1])  # width, height
                entry["ordering"] = seq["ordering"]
                entry["true_motion"] = true_motion(seq["truth"])
            elif seq["truth"]:
                entry["motion"] = motion(seq["truth"], seq["K"][0][0])
                entry["motion_original_gt"] = original_gt_motion(seq["times_abs"])
            entry["true_focal_px"] = round((seq["K"][0][0] + seq["K"][1][1]) / 2, 2)
            methods = {"default": run_default(seq, Path(tmp) / key / "default", args.timeout_s),
                       "pycolmap_defaults": run_defaults(seq, Path(tmp) / key / "defaults", args.timeout_s)}
            # a short sequence's frames are larger (Preset.for_clip): the height our first rung maps here
            first_rung_height = PRESETS[SfmParams().ladder[0]].for_clip(len(seq["paths"])).max_height
            if seq["height"] > first_rung_height:
                # the same method on the pixels our first rung maps: what resolution alone costs
                methods[SAME_PIXELS] = run_defaults(seq, Path(tmp) / key / "defaults-scaled", args.timeout_s,
                                                    max_height=first_rung_height)
            for name, m in methods.items():
                if "trajectory" not in m:
                    continue
                m.update(focal_check(m, seq))
                if moving:
                    m["registered_frames"] = sorted(registered_frames(m))
                    m["accuracy"] = measure_on(m, seq["truth"], registered_frames(m))
                    if m.get("interpolated"):  # the trajectory table's interpolated frames too
                        m["accuracy_with_interpolated"] = measure(m, seq["truth"])
                elif seq["truth"]:
                    m["accuracy"] = measure(m, seq["truth"])
            ours, ref = methods["default"], methods["pycolmap_defaults"]
            if moving and "trajectory" in ours and "trajectory" in ref:
                common = registered_frames(ours) & registered_frames(ref)
                entry["common_frames"] = len(common)
                for m in (ours, ref):
                    m["accuracy_common"] = measure_on(m, seq["truth"], common)
                entry["ratio_default_over_pycolmap_common"] = ratios(ours, ref, "accuracy_common")
                entry["paired_steps"] = paired_steps(ours["accuracy_common"], ref["accuracy_common"])
                # how far the two methods' steps differ from each other (on the frames both
                # register), beside how far each is from the truth. Much the smaller: the two
                # share most of their error against the truth, which is the truth's own or
                # one both methods make (same images, SIFT, COLMAP's adjustment)
                between = measure_on(ours, truth_from_poses(ref["_poses"], ref["_records"]), common)
                entry["agreement_default_vs_pycolmap"] = {
                    k: between[k] for k in ("ate_pct", "rot_err_deg", "rot_err_deg_per_step", "rot_err_deg_per_step_median",
                                            "rpe_trans_rel_median", "rpe_dir_deg_median")}
            if not seq["truth"] and "trajectory" in ours and "trajectory" in ref:
                # no GT: how far ours agrees with pycolmap's (not accuracy)
                agreement = measure(ours, truth_from_poses(ref["_poses"], ref["_records"]))
                agreement.pop("ate_mm")  # pycolmap's model has no metric scale: ate_pct only
                entry["agreement_default_vs_pycolmap"] = agreement
            entry["ratio_default_over_pycolmap"] = ratios(ours, ref)
            scaled = methods.get(SAME_PIXELS)
            if scaled is not None:
                entry["ratio_default_over_pycolmap_same_pixels"] = ratios(ours, scaled)
                if moving and "trajectory" in ours and "trajectory" in scaled:
                    common = registered_frames(ours) & registered_frames(scaled)
                    entry["common_frames_same_pixels"] = len(common)
                    entry["ratio_default_over_pycolmap_same_pixels_common"] = ratios(
                        {**ours, "accuracy_common": measure_on(ours, seq["truth"], common)},
                        {**scaled, "accuracy_common": measure_on(scaled, seq["truth"], common)}, "accuracy_common")
            for m in methods.values():
                for k in ("_poses", "_records", "trajectory"):
                    m.pop(k, None)
            entry["methods"] = methods
            # the COLMAP children load stages/sfm.py when they start: an edit during the run
            # would mix versions, so each entry says which file its run ended with
            entry["run"] = {**run, "stages_sfm_sha256_after": hashlib.sha256(
                (ROOT / "stages" / "sfm.py").read_bytes()).hexdigest(),
                "bench_sfm_real_sha256": hashlib.sha256(Path(__file__).read_bytes()).hexdigest()}
            report["sequences"][seq["name"]] = entry
            print(json.dumps({seq["name"]: entry}, indent=1, default=str), flush=True)
    report["wall_s"] = round(time.perf_counter() - run_started, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    written = report if args.fresh or not out.exists() else merge_report(json.loads(out.read_text()), report)
    written["pooled"] = pooled_over_sequences(written["sequences"])
    out.write_text(json.dumps(written, indent=1, default=str))
    print_table(report)
    print(f"pooled over {written['pooled']['sequences']} | {json.dumps(written['pooled'])}")
    return 0


def merge_report(old: dict, new: dict) -> dict:
    """``new``'s sequences replace theirs in ``old``; the others are kept, each with the
    provenance of the run that made it (``run``: an entry from before per-entry
    provenance gets the old file's top-level command, versions and hash). The top level
    describes the latest run."""
    old_run = {k: old[k] for k in ("command", "pycolmap_version", "stages_sfm_sha256", "ladder", "date", "wall_s")
               if k in old}
    sequences = {}
    for name, entry in old.get("sequences", {}).items():
        sequences[name] = entry if "run" in entry else {**entry, "run": old_run}
    sequences.update(new["sequences"])
    return {**{k: v for k, v in new.items() if k != "sequences"},
            "note": "top-level fields describe the latest run; each sequence's ``run`` says which run made it",
            "sequences": sequences}


def print_table(report: dict) -> None:
    cols = ("status", "registered", "reproj_error_px_full_res", "focal_error_pct", "cpu_s")
    acc_cols = ("ate_pct", "ate_mm", "rot_err_deg", "rot_err_deg_per_step", "rpe_trans_rel_median",
                "rpe_dir_deg_median")
    print("\nsequence | method | frames measured | " + " | ".join(cols + acc_cols))
    for name, entry in report["sequences"].items():
        for method, m in entry["methods"].items():
            for key in ("accuracy", "accuracy_common") if "accuracy_common" in m else ("accuracy",):
                acc = m.get(key) or {}
                which = {"accuracy": "own", "accuracy_common": "common"}[key] + f" ({acc.get('frames', '-')})"
                values = [str(m.get(c)) for c in cols] + [str(acc.get(c)) for c in acc_cols]
                print(f"{name} | {method} | {which} | " + " | ".join(values))
        if "motion" in entry:
            mo = entry["motion"]
            print(f"{name} | true motion | largest baseline {mo['max_baseline_mm']} mm, rotation at most "
                  f"{mo['rotation_max_from_first_deg']}° from the first frame; parallax of that baseline "
                  f"{mo['parallax_of_max_baseline']['3m']['px']} px at 3 m")
        if "true_motion" in entry:
            mo = entry["true_motion"]
            print(f"{name} | true motion | path {mo['path_length_m']} m, step median {mo['step_m_median']} m, "
                  f"{mo['rotation_per_step_deg_median']}°/step median; jumps {mo['jumps']}")
        if "agreement_default_vs_pycolmap" in entry:
            a = entry["agreement_default_vs_pycolmap"]
            print(f"{name} | default vs pycolmap (agreement, not accuracy) | ATE {a['ate_pct']} % of path, "
                  f"rotation per step {a['rot_err_deg_per_step']}°, step direction {a['rpe_dir_deg_median']}°")
        print(f"{name} | ratio default / pycolmap defaults | {json.dumps(entry['ratio_default_over_pycolmap'])}")
        if "ratio_default_over_pycolmap_common" in entry:
            print(f"{name} | ratio on the {entry['common_frames']} common frames | "
                  f"{json.dumps(entry['ratio_default_over_pycolmap_common'])}")
        if "ratio_default_over_pycolmap_same_pixels" in entry:
            print(f"{name} | ratio default / pycolmap defaults on the same (scaled) pixels | "
                  f"{json.dumps(entry['ratio_default_over_pycolmap_same_pixels'])}")
        if "paired_steps" in entry:
            print(f"{name} | step by step, ratio of means [95 % interval] | {json.dumps(entry['paired_steps'])}")


if __name__ == "__main__":
    sys.exit(main())
