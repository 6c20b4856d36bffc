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

Metrics are bench/sfm.py's (``step_errors``) and sim/video.py's (``accuracy_against``),
fed a truth dict built from the GT (or, on TUM, from pycolmap's model).

    .venv/bin/python bench/sfm_real.py      # writes bench/results/sfm_real.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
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
from stages.sfm import MAX_INTERPOLATED_RUN, ClipFrames, SfmParams, run_ladder, trajectory_table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "sfm"
EUROC = DATA / "kimera_micro_euroc_static"
TUM = DATA / "tum_fr3_office_superglue_frames"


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


def run_default(seq: dict, work: Path) -> dict:
    import pyarrow.parquet as pq

    params = SfmParams(threads=1)
    cpu0, started = cpu_seconds(), time.perf_counter()
    frames = ImageFrames(seq["paths"], seq["times"], work / "scratch")
    ladder = run_ladder(params.rungs(), frames, work / "scratch", params, started)
    cpu = cpu_seconds() - cpu0
    attempts, chosen = ladder["attempts"], ladder["chosen"]
    out = {"method": "default (ladder)", "cpu_s": round(cpu, 1), "wall_s": round(time.perf_counter() - started, 1),
           "keyframes": frames.keyframes,
           "attempts": [{k: v for k, v in a.items() if k in ("rung", "outcome", "detail", "mapped", "map_registered",
                                                              "localised", "registered", "mapper", "matcher")}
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
               mapper=result["mapper"], reproj_error_px=round(result["reproj_error"], 3),
               points=result["points"], focal_px=round(result["focal_px"], 1),
               image_height=result["height"], camera_model=result["camera_model"],
               camera_params=[round(p, 4) for p in result["camera_params"]],
               suspect_reasons=result["suspect_reasons"],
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
    result = {"models": len(models), "database": database_stats(db)}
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


def run_defaults(seq: dict, work: Path, timeout_s: float) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    spec, out = work / "spec.json", work / "result.json"
    image_dir = seq["paths"][0].parent
    spec.write_text(json.dumps({"work": str(work), "image_dir": str(image_dir), "out": str(out),
                                "names": [p.name for p in seq["paths"]]}))
    cpu0, wall0 = cpu_seconds(), time.perf_counter()
    proc = subprocess.run([sys.executable, __file__, "--defaults-child", str(spec)], capture_output=True,
                          text=True, timeout=timeout_s, env={"OMP_NUM_THREADS": "1", **__import__("os").environ})
    cpu, wall = cpu_seconds() - cpu0, time.perf_counter() - wall0
    entry = {"method": "pycolmap defaults", "cpu_s": round(cpu, 1), "wall_s": round(wall, 1)}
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
    return {"ate_pct": round(acc["ate_pct"], 3), "ate_mm": round(1000 * acc["ate_rmse"], 3),
            "rot_err_deg": round(acc["rot_err_deg"], 4), "sim3_scale": round(float(acc["scale"]), 6),
            **step_errors(entry["trajectory"], truth, acc["scale"])}


def focal_check(entry: dict, seq: dict) -> dict:
    """The one truth the TUM frames have: the calibrated focal length. Each method's focal
    length (and mean reprojection error) in pixels of the original image size (ours maps
    frames scaled to 360 rows), and its error against the calibration."""
    true = (seq["K"][0][0] + seq["K"][1][1]) / 2
    scale = seq["height"] / entry["image_height"]
    focals = np.atleast_1d(np.asarray(entry["focal_px"], float)) * scale
    return {"focal_px_full_res": [round(float(f), 1) for f in focals] if len(focals) > 1 else round(float(focals[0]), 1),
            "focal_error_pct": round(float(100 * (np.mean(focals) / true - 1)), 2),
            "focal_error_pct_worst": round(float(100 * np.max(np.abs(focals / true - 1))), 2),
            "reproj_error_px_full_res": round(entry["reproj_error_px"] * scale, 3)}


RATIO_KEYS = ("ate_mm", "rot_err_deg", "rot_err_deg_per_step", "rpe_trans_rel_median", "rpe_dir_deg_median")


def ratios(mine: dict, ref: dict) -> dict:
    """Our default's numbers over pycolmap defaults' (below 1: ours is smaller): CPU-s,
    mean reprojection error and |focal error| where both have a model, ATE and RPE where
    there is ground truth."""
    def ratio(a, b):
        return round(a / b, 2) if a is not None and b else None

    out = {"cpu_s": ratio(mine.get("cpu_s"), ref.get("cpu_s"))}
    if "reproj_error_px_full_res" in mine and "reproj_error_px_full_res" in ref:
        out["reproj_error_px_full_res"] = ratio(mine["reproj_error_px_full_res"], ref["reproj_error_px_full_res"])
        out["abs_focal_error"] = ratio(abs(mine["focal_error_pct"]), abs(ref["focal_error_pct"]))
    if "accuracy" in mine and "accuracy" in ref:
        out.update({k: ratio(mine["accuracy"].get(k), ref["accuracy"].get(k)) for k in RATIO_KEYS})
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "sfm_real.json"))
    parser.add_argument("--sequences", default="euroc,tum")
    parser.add_argument("--timeout-s", type=float, default=1800.0)
    parser.add_argument("--defaults-child", metavar="SPEC", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.defaults_child:
        return defaults_child(args.defaults_child)
    import pycolmap

    run_started = time.perf_counter()
    loaders = {"euroc": euroc_sequence, "tum": tum_sequence}
    report = {"command": [Path(sys.executable).name, *sys.argv], "pycolmap_version": pycolmap.__version__,
              "stages_sfm_sha256": hashlib.sha256((ROOT / "stages" / "sfm.py").read_bytes()).hexdigest(),
              "ladder": list(SfmParams().ladder), "cpu_note": "CPU-s on a loaded 2-core machine, one thread",
              "sequences": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for key in args.sequences.split(","):
            seq = loaders[key]()
            entry = {"frames": len(seq["paths"]), "duration_s": round(seq["times"][-1], 3)}
            if seq["truth"]:
                entry["motion"] = motion(seq["truth"], seq["K"][0][0])
                entry["motion_original_gt"] = original_gt_motion(seq["times_abs"])
            entry["true_focal_px"] = round((seq["K"][0][0] + seq["K"][1][1]) / 2, 2)
            methods = {"default": run_default(seq, Path(tmp) / key / "default"),
                       "pycolmap_defaults": run_defaults(seq, Path(tmp) / key / "defaults", args.timeout_s)}
            for name, m in methods.items():
                if "trajectory" not in m:
                    continue
                m.update(focal_check(m, seq))
                if seq["truth"]:
                    m["accuracy"] = measure(m, seq["truth"])
            ours, ref = methods["default"], methods["pycolmap_defaults"]
            if not seq["truth"] and "trajectory" in ours and "trajectory" in ref:
                # no GT: how far ours agrees with pycolmap's (not accuracy)
                agreement = measure(ours, truth_from_poses(ref["_poses"], ref["_records"]))
                agreement.pop("ate_mm")  # pycolmap's model has no metric scale: ate_pct only
                entry["agreement_default_vs_pycolmap"] = agreement
            entry["ratio_default_over_pycolmap"] = ratios(ours, ref)
            for m in methods.values():
                for k in ("_poses", "_records", "trajectory"):
                    m.pop(k, None)
            entry["methods"] = methods
            report["sequences"][seq["name"]] = entry
            print(json.dumps({seq["name"]: entry}, indent=1, default=str), flush=True)
    report["wall_s"] = round(time.perf_counter() - run_started, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1, default=str))
    print_table(report)
    return 0


def print_table(report: dict) -> None:
    cols = ("status", "registered", "reproj_error_px_full_res", "focal_error_pct", "cpu_s")
    acc_cols = ("ate_mm", "rot_err_deg", "rot_err_deg_per_step", "rpe_trans_rel_median", "rpe_dir_deg_median")
    print("\nsequence | method | " + " | ".join(cols + acc_cols))
    for name, entry in report["sequences"].items():
        for method, m in entry["methods"].items():
            acc = m.get("accuracy") or {}
            values = [str(m.get(c)) for c in cols] + [str(acc.get(c)) for c in acc_cols]
            print(f"{name} | {method} | " + " | ".join(values))
        if "motion" in entry:
            mo = entry["motion"]
            print(f"{name} | true motion | largest baseline {mo['max_baseline_mm']} mm, rotation at most "
                  f"{mo['rotation_max_from_first_deg']}° from the first frame; parallax of that baseline "
                  f"{mo['parallax_of_max_baseline']['3m']['px']} px at 3 m")
        if "agreement_default_vs_pycolmap" in entry:
            a = entry["agreement_default_vs_pycolmap"]
            print(f"{name} | default vs pycolmap (agreement, not accuracy) | ATE {a['ate_pct']} % of path, "
                  f"rotation per step {a['rot_err_deg_per_step']}°, step direction {a['rpe_dir_deg_median']}°")
        print(f"{name} | ratio default / pycolmap defaults | {json.dumps(entry['ratio_default_over_pycolmap'])}")


if __name__ == "__main__":
    sys.exit(main())
