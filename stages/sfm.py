"""sfm: one clip → camera poses of its frames (pycolmap).

The clip's time range is decoded once per frame size (seek to its start, no full-video
re-decode, frames no 15-fps tick needs not decoded, each frame scaled and converted by
one swscale call: ``ClipFrames``) and sampled at 15 fps. COLMAP runs in a child process
(``python -m stages.sfm SPEC``) so that a per-clip wall-time limit can stop it
(``failed: timeout``) and a segfault in C++ cannot take the worker down. SIFT
extraction, matching, a focal-length estimate (``calibrate_focal``), then mapping; the
largest model is kept. If the first round gives no model, a second round runs the
incremental mapper with relaxed thresholds (``RELAXED``).

Configurations (``PRESETS``): ``paper`` is the paper's; ``fast`` was measured as accurate
for far less CPU (README, bench/sfm.py); ``keyframes`` reconstructs the frames chosen by
overlap (``KeyframeSelector``: KLT tracks at low resolution) and ``dense`` every frame
with more features. The default runs them as a ladder (``run_ladder``): cheapest first,
the next one only when a clip fails or comes out suspect; the row says which rung it
holds (``sfm_rung``) and what each rung tried did (``rung_attempts``). A reconstruction
that registers every frame can still be wrong (seen: focal 40 % off, k1 ≈ 0.5, a bent
path); ``suspect_reasons`` flags the signs, a suspect result is cross-checked by the
other mapper on the same matches, and one still suspect after the whole ladder is a
``dropped`` row that keeps its files for review. A model suspect only for having no 3-D
structure whose frames' pairs show no parallax and agree with its rotations (a hover:
``rotation_only_check``; ``rotation_averaged_model`` when no mapper starts) is a
rotation-only row: rotations measured at every frame, centres at the origin,
``translation_observable`` false.

A rung that maps only some frames (keyframes, a stride) then localises every other
frame in its map (``localise_frames``): the map's points are followed into it by optical
flow, or, where that fails, matched by SIFT; absolute pose; then the frames are
bundle-adjusted with the map (``adjust_with_localised``). Only a frame neither way can
pose is interpolated, and flagged.

Files per clip (under the item's key folder): ``model/`` (COLMAP), ``trajectory.parquet``
(``poses.io.trajectory_schema``: one row per 15-fps frame, gaps explicit) and
``trajectory.tum``. Scratch frames and the database live in a per-attempt scratch folder.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa

from manifests.hashing import sha256_file, sha256_json
from pipeline.config import bounded, execution_only
from pipeline.stage import Context, Result, Stage, dropped, fail, failed, ok
from pipeline.worker import die_with_parent
from poses import FPS
from poses.align import trajectory_error
from poses.io import trajectory_schema, write_tum
from poses.path import interpolate
from poses.quaternion import camera_from_colmap, colmap_from_camera, from_matrix, to_matrix
from poses.video import CorruptVideo, frame_to_array, iter_frames_at
from quality import consistency, observability


SHORT_CLIP_FRAMES = 75
"""15-fps frames of a 5-s clip: what a shorter clip's frames share (``Preset.for_clip``).
The 1080p cost target (forward flights of 5 s) is measured at this length, unchanged."""
MAX_SHORT_CLIP_SCALE = 3.0
"""At most this many times the pixels per frame (√ of it the height) for a short clip."""
FEW_FEATURES_SHARE = 0.75
"""Fewer SIFT keypoints per frame than this share of the cap (the median frame): too
little texture at the first octave (``Preset.upsample_few_features``). The Middlebury
temple's plaster gave 0.69 of its cap (422 of 611); the stress clips reach it. COLMAP
counts a keypoint per orientation (up to 2 per detection) and keeps whole DoG levels up
to the one that crosses the cap, so a frame at the cap may hold somewhat fewer
detections. Only the ``keyframes`` rung: ``dense``'s cap (1024 at 360 rows) is more than
ordinary footage gives, and on the real clip its doubled images cost 355 CPU-s instead of
100 for the same result."""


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
    frames: str = "stride"
    """Which 15-fps frames are reconstructed: ``stride`` (every ``frame_step``-th, see
    ``step_for``), ``keyframes`` (chosen by overlap, ``select_keyframes``) or ``all``."""
    calibrate_focal: bool = False
    """Estimate the focal length from the verified pairs before mapping (``calibrate_focal``)
    and start the mappers from it, where the motion lets it be estimated, instead of
    always from ``focal_prior``."""
    exhaustive_below: int = 0
    """Match every pair of frames, not a sequential window, when fewer than this many are
    reconstructed (cheap there; finds the loop and the far pairs a window misses)."""
    fixed_intrinsics_fallback: bool = False
    """A result still suspect for its lens (focal, distortion) after the cross-check is
    mapped once more from the same matches with focal length and distortion held fixed."""
    refine: bool = False
    """A sound model is bundle-adjusted once more with a robust loss (``refine_model``) and
    kept so if it stays sound."""
    path_prior: bool = False
    """In that refinement a model whose translation is not observable (a pan) has its
    camera centres held near one constant-velocity line (``path_line_priors``), so the
    path the mapper invented does not bend its rotations."""

    upsample_few_features: bool = False
    """Frames that yield fewer than ``FEW_FEATURES_SHARE`` of ``max_num_features`` (the
    median frame; little texture: plaster, water, snow) are extracted once more from the doubled image
    (``first_octave`` -1, COLMAP's default), which finds the finer-scale features."""
    short_clip_budget: bool = False
    """A clip shorter than ``SHORT_CLIP_FRAMES`` may map larger frames, with the features
    in proportion to their pixels (``for_clip``)."""

    def for_clip(self, frames: int, frame_height: int | None = None) -> "Preset":
        """This preset for a clip of ``frames`` frames (``short_clip_budget``). Fewer than
        ``SHORT_CLIP_FRAMES`` share that many frames' pixels: with scale = that count /
        ``frames`` (at most ``MAX_SHORT_CLIP_SCALE``), frames up to √scale times
        ``max_height``. The feature cap follows the pixels there are: ``frame_height``, the
        height the frames were decoded to (never enlarged: a 360-row source stays 360), gives
        (frame_height / max_height)² times ``max_num_features``, the same features per
        pixel. Not more features on the same pixels: on the rendered FPV roll (2-s clips at
        360 rows) a cap of 640 or more, where 384 and 480 keep the coarser scales, gave
        wrong models that passed every check (1.04° per step off, not 0.03°). Frames ×
        pixels and frames × features stay those of a 5-s clip; matching grows with the
        features per frame (the 25-image Strecha set: 2.4× the CPU-s)."""
        if not self.short_clip_budget or not 0 < frames < SHORT_CLIP_FRAMES:
            return self
        scale = min(MAX_SHORT_CLIP_SCALE, SHORT_CLIP_FRAMES / frames)
        height = 2 * round(self.max_height * math.sqrt(scale) / 2)
        used = height if frame_height is None else min(height, frame_height)
        features = round(self.max_num_features * max(1.0, used / self.max_height) ** 2)
        return replace(self, max_height=height, max_num_features=features)

    def step_for(self, frames: int) -> int:
        return max(1, min(self.frame_step, frames // self.min_frames))


PRESETS = {
    "paper": Preset("paper", 1080, 512, True, True, -1, 1, "incremental", 10),
    # Chosen on bench/sfm.py clips (README: "SfM presets"): 360p, 384 plain DoG features,
    # every 4th frame, unguided matching 20 frames (1.3 s) deep, global mapper.
    "fast": Preset("fast", 360, 384, False, False, 0, 4, "global", 20, guided_matching=False,
                   focal_prior=0.7),
    # The ladder's first rung: fast's SIFT on the frames that keep the overlap between
    # neighbours within OVERLAP_BOUNDS (fewer on slow shots, more on fast pans), the focal
    # length estimated before mapping. Sequential matching even on short clips: exhaustive
    # matching (exhaustive_below=40) verified false pairs between views of repetitive
    # trees that do not overlap, and a 4-s 60°/s pan's rotation error went from 0.07° to
    # 0.36–1.45° per step (README "SfM presets").
    "keyframes": Preset("keyframes", 360, 384, False, False, 0, 1, "global", 20,
                        guided_matching=False, focal_prior=0.7, frames="keyframes",
                        calibrate_focal=True, fixed_intrinsics_fallback=True, refine=True,
                        path_prior=True, short_clip_budget=True, upsample_few_features=True),
    # Every 15-fps frame, 2.7x the features, guided matching, estimated focal length: for
    # clips the cheap rungs lose (large steps, little texture); same 360p frames.
    "dense": Preset("dense", 360, 1024, False, False, 0, 1, "global", 20, focal_prior=0.7,
                    frames="all", calibrate_focal=True, fixed_intrinsics_fallback=True, refine=True,
                    path_prior=True, short_clip_budget=True),
}
RungName = Literal["keyframes", "fast", "dense", "paper"]
"""A configuration the ladder can try (a key of ``PRESETS``)."""
DEFAULT_LADDER: tuple[str, ...] = ("keyframes", "fast", "dense", "paper")
"""Cheapest first. ``fast`` and ``paper`` are rungs as they are, so the ladder reconstructs
every clip either of them reconstructs alone (their seeds are fixed: same input, same
result); README "SfM presets" gives each rung's cost."""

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
MAX_PRINCIPAL_POINT_OFFSET = 0.05
"""Principal point further than this share of the image's width (height) from its centre:
the calibrated lenses of bench/sfm_real.py have it 0.5 % / 0.9 % (the Strecha sets), 2.8 %
/ 1.4 % (the Middlebury temple) and 0.0 % / 1.6 % (TUM) off, so more is a refinement that
slid along the principal point's ambiguity with the rotations."""
MIN_TRACK_LENGTH = 2.5
"""Mean observations per 3-D point below this."""
MIN_OBSERVATIONS_PER_FRAME = 30.0
"""Mean 3-D points seen per registered frame below this: poses held by a handful of points
(a rendered hover registered 16 frames on 2 points, track length 15). Sound models of the
stress clips: 120–660."""
CROSS_CHECK_MIN_REGISTERED = 0.9
"""The other mapper's result replaces a suspect one only if it registers this share of its frames."""


@dataclass
class SfmParams:
    preset: Literal["ladder", "keyframes", "fast", "dense", "paper"] = "ladder"
    """``ladder`` (default): the rungs of ``ladder`` in turn until one gives a
    reconstruction that is neither failed nor suspect; or one configuration alone:
    ``fast`` (the previous default), ``paper`` (exactly the paper's COLMAP settings),
    ``keyframes``, ``dense`` (README "SfM presets")."""
    ladder: tuple[RungName, ...] = DEFAULT_LADDER
    """Rungs that ``preset = "ladder"`` tries, in order (cheapest first). Part of the item
    key: another ladder can give another result."""
    fps: float = bounded(float(FPS), gt=0)
    """Frame rate at which the clip is sampled (the paper: 15 fps)."""
    threads: int = execution_only(1, ge=1)
    """COLMAP threads per clip. COLMAP's default (all cores) oversubscribes under a pool:
    set workers × threads ≈ cores."""
    timeout_s: float = execution_only(1800.0, gt=0)
    """Wall-time limit per clip, all rungs of the ladder together; past it the clip is a
    ``failed: timeout`` row."""
    keep_scratch: bool = execution_only(False)
    """Keep the extracted frames and COLMAP database (in the item's output folder)."""
    min_registered: float = bounded(0.5, ge=0, le=1)
    """A model registering fewer of the clip's frames than this is a failure."""

    def __post_init__(self):
        if not self.ladder:
            raise ValueError("[stages.sfm] ladder: name at least one rung, e.g. "
                             f"{list(DEFAULT_LADDER)}")

    def rungs(self) -> list[str]:
        """The configurations this run tries, in order."""
        return list(self.ladder) if self.preset == "ladder" else [self.preset]


# -- frames ------------------------------------------------------------------------------
TRACK_HEIGHT = 180
"""Keyframes are chosen from KLT tracks on frames at most this tall (the bounds are
fractions of the image, so resolution matters little; this keeps tracking ≈ 3 ms a frame)."""


@dataclass(frozen=True)
class OverlapBounds:
    """What consecutive keyframes must share (``select_keyframes``); README "Keyframes"."""

    min_survival: float = 0.6
    """At least this share of the corners found in a keyframe is still tracked in the next."""
    max_flow: float = 0.12
    """Median displacement of those tracks at most this share of the image width."""
    max_rotation_deg: float = 10.0
    """Camera rotation between them at most this (from the tracks' bearings, assuming a
    24-mm-equivalent lens: focal 0.7 × width)."""
    max_gap: int = 8
    """At most this many 15-fps steps between keyframes (0.53 s): what interpolation spans."""
    min_frames: int = 15
    """At least this many keyframes per clip (a short clip's gap shrinks to fit)."""
    min_tracks: int = 30
    """Fewer corners than this tracked (water, snow, dark): overlap unknown, keep the frame."""


OVERLAP_BOUNDS = OverlapBounds()
TRACK_FOCAL_FACTOR = 0.7
"""Focal length / image width assumed when turning tracks into a rotation (only for the
rotation bound; the flow and survival bounds need no focal length)."""


class KeyframeSelector:
    """Chooses keyframes from a stream of grey frames (one per 15-fps tick, same size).

    Corners found in the current keyframe are tracked frame to frame (pyramidal
    Lucas-Kanade, forward-backward checked). A frame whose tracks break a bound
    (``OverlapBounds``) makes the frame before it (the last one within bounds) the next
    keyframe, and tracking starts again from there; a single step that breaks a bound
    makes both frames keyframes. The first and last frames are always keyframes.
    ``add`` each frame, then ``finish()``."""

    def __init__(self, frames_total: int, bounds: OverlapBounds = OVERLAP_BOUNDS):
        self.bounds = bounds
        # a short clip keeps at least min_frames keyframes: the gap shrinks
        room = max(1, (frames_total - 1) // max(1, bounds.min_frames - 1))
        self.max_gap = max(1, min(bounds.max_gap, room))
        self.keyframes: list[int] = []
        self.overlaps: list[dict] = []
        """Per keyframe after the first: what it shares with the one before it."""
        self._index = -1
        self._prev = None
        self._prev_overlap = None

    # tracks of the current keyframe: origin (where found), points (where now)
    def _start(self, image: np.ndarray, index: int) -> None:
        import cv2

        self._key = index
        min_distance = max(3, round(image.shape[1] / 80))
        corners = cv2.goodFeaturesToTrack(image, maxCorners=300, qualityLevel=0.01,
                                          minDistance=min_distance, blockSize=7)
        corners = np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        self._origin, self._points = corners.copy(), corners.copy()
        self._found = len(corners)

    _LK_WINDOW, _LK_LEVELS = (15, 15), 3

    def _track(self, prev: np.ndarray, image: np.ndarray) -> None:
        """Move the tracks from ``prev`` to ``image``; keep those that track back to within
        a pixel of where they started and stay inside the image."""
        import cv2

        if len(self._points) == 0:
            return
        lk = {"winSize": self._LK_WINDOW, "maxLevel": self._LK_LEVELS,
              "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03)}
        p0 = self._points.reshape(-1, 1, 2)
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(prev, image, p0, None, **lk)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(image, prev, p1, None, **lk)
        h, w = image.shape[:2]
        p1 = p1.reshape(-1, 2)
        good = ((ok1.ravel() == 1) & (ok2.ravel() == 1)
                & (np.linalg.norm(back.reshape(-1, 2) - self._points, axis=1) < 1.0)
                & (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h))
        self._origin, self._points = self._origin[good], p1[good]

    def _overlap(self, shape) -> dict:
        h, w = shape[:2]
        tracked = len(self._points)
        survival = tracked / self._found if self._found else 0.0
        if tracked == 0:
            return {"tracks": 0, "survival": 0.0, "flow": float("inf"), "rotation_deg": float("inf")}
        flow = float(np.median(np.linalg.norm(self._points - self._origin, axis=1))) / w
        # rotation that best maps the keyframe's bearings onto the current ones (Kabsch)
        f = TRACK_FOCAL_FACTOR * w

        def bearings(p):
            b = np.c_[(p[:, 0] - w / 2) / f, (p[:, 1] - h / 2) / f, np.ones(len(p))]
            return b / np.linalg.norm(b, axis=1, keepdims=True)

        R = consistency.kabsch(bearings(self._origin), bearings(self._points))
        angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        return {"tracks": tracked, "survival": round(survival, 4), "flow": round(flow, 4),
                "rotation_deg": round(angle, 3)}

    def _within(self, overlap: dict, gap: int) -> bool:
        b = self.bounds
        return (gap <= self.max_gap and overlap["tracks"] >= b.min_tracks
                and overlap["survival"] >= b.min_survival and overlap["flow"] <= b.max_flow
                and overlap["rotation_deg"] <= b.max_rotation_deg)

    def _keep(self, index: int, overlap: dict | None) -> None:
        self.keyframes.append(index)
        if overlap is not None:
            self.overlaps.append({"frame": index, "gap": index - (self.keyframes[-2] if len(self.keyframes) > 1 else 0),
                                  **overlap})

    def add(self, image: np.ndarray) -> None:
        self._index += 1
        i, prev = self._index, self._prev
        if i == 0:
            self._start(image, 0)
            self._keep(0, None)
        else:
            self._track(prev, image)
            overlap = self._overlap(image.shape)
            if not self._within(overlap, i - self._key):
                if i - 1 > self._key:  # the previous frame was still within bounds
                    self._keep(i - 1, self._prev_overlap)
                    self._start(prev, i - 1)
                    self._track(prev, image)
                    overlap = self._overlap(image.shape)
                if not self._within(overlap, i - self._key):  # one step alone breaks a bound
                    self._keep(i, overlap)
                    self._start(image, i)
                    overlap = None
            self._prev_overlap = overlap
        self._prev = image

    def finish(self) -> tuple[list[int], list[dict]]:
        if self._index >= 0 and self.keyframes[-1] != self._index:
            self._keep(self._index, self._prev_overlap)
        return self.keyframes, self.overlaps


def select_keyframes(frames, bounds: OverlapBounds = OVERLAP_BOUNDS) -> tuple[list[int], list[dict]]:
    """Indices of the keyframes among ``frames`` (grey images, one per 15-fps tick, a
    sequence) and, per keyframe after the first, the overlap with its predecessor
    (``tracks``, ``survival``, ``flow``, ``rotation_deg``, ``gap``). See ``KeyframeSelector``."""
    frames = list(frames)
    selector = KeyframeSelector(len(frames), bounds)
    for image in frames:
        selector.add(image)
    return selector.finish()


class ClipFrames:
    """A clip's 15-fps frames, as JPEGs in ``scratch/images-<height>/``: every tick, decoded
    in one pass per frame size a rung asks for (rungs of the same size share the files),
    each frame converted straight to that size (``poses.video.frame_to_array``). The first
    pass also chooses the keyframes when ``track`` (``KeyframeSelector``)."""

    def __init__(self, video: str, ticks: np.ndarray, scratch: Path, track: bool):
        self.video, self.ticks, self.scratch, self.track = video, ticks, scratch, track
        self.records: list[dict] = []
        """One per tick: ``frame``, ``t`` (the decoded frame's time), ``video_frame``, ``name``."""
        self.keyframes: list[int] | None = None
        self.overlaps: list[dict] = []
        self.decode_s = self.decode_cpu_s = 0.0
        self._dirs: dict[int, Path] = {}
        self._heights: dict[int, int] = {}

    def images(self, max_height: int) -> Path:
        if max_height not in self._dirs:
            self._decode(max_height)
        return self._dirs[max_height]

    def frame_height(self, max_height: int) -> int:
        """The height of the frames decoded for ``max_height`` (a smaller source stays its
        size: frames are never enlarged)."""
        self.images(max_height)
        return self._heights.get(max_height, max_height)  # no frame decoded: as asked

    def _decode(self, max_height: int) -> None:
        import cv2

        out = self.scratch / f"images-{max_height}"
        out.mkdir(parents=True, exist_ok=True)
        selector = KeyframeSelector(len(self.ticks)) if self.track and self.keyframes is None else None
        records = []
        wall, cpu = time.perf_counter(), time.process_time()
        for k, t, frame, rate in iter_frames_at(self.video, self.ticks, hold_last=False,
                                                skip_unneeded=True):
            name = f"{k:05d}.jpg"
            image = frame_to_array(frame, max_height)
            self._heights.setdefault(max_height, image.shape[0])
            cv2.imwrite(str(out / name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
            if selector is not None:
                grey = (cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.shape[0] <= TRACK_HEIGHT
                        else frame_to_array(frame, TRACK_HEIGHT, "gray"))
                selector.add(grey)
            records.append({"frame": k, "t": t, "video_frame": int(round(t * rate)), "name": name})
        self.decode_s += time.perf_counter() - wall
        self.decode_cpu_s += time.process_time() - cpu
        if selector is not None:
            self.keyframes, self.overlaps = selector.finish()
        if not self.records:
            self.records = records
        self._dirs[max_height] = out

    def select(self, preset: Preset) -> list[int]:
        """The ticks a rung reconstructs (indices into ``records``)."""
        n = len(self.records)
        if preset.frames == "all" or n == 0:
            return list(range(n))
        if preset.frames == "keyframes":
            if self.keyframes is None:
                raise RuntimeError("keyframes were not chosen: ClipFrames(track=True) is needed")
            return list(self.keyframes)
        step = preset.step_for(n)
        return [k for k in range(n) if k % step == 0 or k == n - 1]


# -- COLMAP (runs in the child process) ---------------------------------------------------
def run_colmap(image_dir: Path, work: Path, preset: Preset, threads: int,
               image_names: list[str] | None = None, step: float = 1,
               clip_names: list[str] | None = None) -> dict:
    """Extract, match, (calibrate,) map, then, unless the map is suspect, localise in it
    every frame of ``clip_names`` (all the clip's 15-fps frames, in time order) that it did
    not register (``localise_frames``); ``step``: 15-fps frames per reconstructed frame (on average),
    so the matching window spans the same time whatever the subsampling."""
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
    features, upsampled = median_keypoints(db), None
    if (preset.upsample_few_features and extraction.sift.first_octave >= 0
            and features < FEW_FEATURES_SHARE * preset.max_num_features):
        # on the temple's plaster (0.69 of the cap) the doubled image took the per-step
        # rotation error from 0.37° to 0.24° (research runs of bench/sfm_real.py's sequence)
        extraction.sift.first_octave = -1  # also for the frames localised later
        db.unlink()
        pycolmap.extract_features(db, image_dir, image_names=image_names or [],
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        upsampled = {"features_before": round(features, 1), "features_after": round(median_keypoints(db), 1)}
    timings["extract_cpu_s"] = time.process_time() - started

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.guided_matching = preset.guided_matching
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    images = len(image_names) if image_names else len(os.listdir(image_dir))
    window = 0  # mapped frames apart that matching already paired (all, when exhaustive)
    if images < preset.exhaustive_below:
        matcher = "exhaustive"
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    else:
        matcher = "sequential"
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = window = max(3, math.ceil(preset.overlap / step))
        pairing.quadratic_overlap = preset.quadratic_overlap
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    focal = calibrate_focal(db) if preset.calibrate_focal else None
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

    def global_(out: Path, fixed_intrinsics: bool = False, hold_distortion: bool = False):
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = threads
        options.mapper.num_threads = threads
        options.random_seed = options.mapper.random_seed = 0
        options.mapper.ba_num_iterations = preset.global_ba_rounds
        options.mapper.skip_retriangulation = not preset.global_retriangulate
        options.mapper.bundle_adjustment.refine_focal_length = not fixed_intrinsics
        options.mapper.bundle_adjustment.refine_extra_params = not (fixed_intrinsics or hold_distortion)
        return pycolmap.global_mapping(db, image_dir, out, options=options)

    out = work / "sparse"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    round_used, mapper_used = 1, preset.mapper
    models = dict(global_(out) if preset.mapper == "global" else incremental(False, out))
    if not models:
        round_used, mapper_used = 2, "incremental-relaxed"
        models = dict(incremental(True, out))
    if not models:
        # no mapper could start: a camera that only turns gives it nothing to triangulate,
        # but its frames' pairs still say how it turned
        turned = rotation_averaged_model(db, image_names)
        if turned is not None:
            round_used, mapper_used, models = 3, "rotation averaging", {0: turned}
    result = {"models": len(models), "round": round_used, "mapper": mapper_used,
              "matcher": matcher, "focal_calibration": focal, "upsampled": upsampled,
              "sift": {"max_height": preset.max_height, "max_num_features": preset.max_num_features,
                       "first_octave": extraction.sift.first_octave}}
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        # exhaustive matching paired every two frames already: nothing to add, nothing to map again
        revisits = (match_revisits(db, work, best, window, matching, verification) if matcher == "sequential"
                    else {"pairs": 0, "verified": 0})
        if revisits["verified"] and mapper_used != "rotation averaging":  # no mapper started on these matches
            # map again with the views seen again after a turn: they tie the turn's ends
            # together, so the focal length can no longer drift (quality.consistency)
            again = dict(global_(work / "sparse-revisits") if mapper_used == "global"
                         else incremental(round_used == 2, work / "sparse-revisits"))
            if again:
                other = max(again.values(), key=lambda r: r.num_reg_images())
                revisits["remapped"] = other.num_reg_images() >= CROSS_CHECK_MIN_REGISTERED * best.num_reg_images()
                if revisits["remapped"]:
                    best = other
        result["revisits"] = revisits
        result.update(summarise(best, db, window))
        suspect = suspect_reasons(result)
        # Cross-check: map the same matches with the other mapper; keep whichever looks sound.
        if mapper_used == "rotation averaging":
            # rounds 1 and 2 tried the preset's mapper and the relaxed incremental one
            other_name = "global" if preset.mapper == "incremental" else None
        else:
            other_name = "incremental" if mapper_used == "global" else "global"
        if suspect and other_name:
            cross = dict(incremental(False, work / "sparse-check") if other_name == "incremental"
                         else global_(work / "sparse-check"))
            if cross:
                other = max(cross.values(), key=lambda r: r.num_reg_images())
                check = summarise(other, db, window)
                result["cross_check"] = {
                    "first_mapper": mapper_used, "first_suspect_reasons": suspect,
                    "mapper": other_name, "registered": check["registered"],
                    "suspect_reasons": suspect_reasons(check),
                    "disagreement_pct": pose_disagreement(result["poses"], check["poses"])}
                if (not suspect_reasons(check)
                        and check["registered"] >= CROSS_CHECK_MIN_REGISTERED * result["registered"]):
                    best, result["mapper"] = other, f"{other_name} (cross-check)"
                    result.update(check)
        if preset.fixed_intrinsics_fallback and _intrinsics_suspect(suspect_reasons(result)):
            # The mappers let focal length and distortion drift into a wrong basin (seen on
            # real hovers: focal 0.16× the image): map the same matches once more with the
            # lens held at the estimate or the prior and no distortion.
            start = (focal or {}).get("estimate_px") if (focal or {}).get("used") else None
            _set_camera(db, start or preset.focal_prior * max(result["width"], result["height"]))
            fixed = dict(global_(work / "sparse-fixed", fixed_intrinsics=True))
            if fixed:
                other = max(fixed.values(), key=lambda r: r.num_reg_images())
                check = {**summarise(other, db, window), "held_focal_freed_px": freed_focal(other)}
                result["fixed_intrinsics"] = {"first_mapper": result["mapper"], "registered": check["registered"],
                                              "focal_px": round(check["focal_px"], 2),
                                              "freed_focal_px": round(check["held_focal_freed_px"], 2),
                                              "suspect_reasons": suspect_reasons(check)}
                if (not suspect_reasons(check)
                        and check["registered"] >= CROSS_CHECK_MIN_REGISTERED * result["registered"]):
                    best, result["mapper"] = other, "global (fixed intrinsics)"
                    result.update(check)
                elif any("is contradicted" in r for r in suspect_reasons(check)):
                    # the held focal length was wrong (a long lens), not the freed one:
                    # map once more from the focal length the held model's own adjustment
                    # gives, free, with the distortion held at none (drone lenses are
                    # rectified or nearly so, MAX_ABS_K1)
                    _set_camera(db, check["held_focal_freed_px"])
                    freed_models = dict(global_(work / "sparse-freed", hold_distortion=True))
                    if freed_models:
                        other = max(freed_models.values(), key=lambda r: r.num_reg_images())
                        again = summarise(other, db, window)
                        result["fixed_intrinsics"]["distortion_held"] = {
                            "start_focal_px": round(check["held_focal_freed_px"], 2),
                            "registered": again["registered"], "focal_px": round(again["focal_px"], 2),
                            "suspect_reasons": suspect_reasons(again)}
                        # the mapping must go on the way the freed adjustment pointed, at
                        # least as far in log terms as that did half-way (temple: held 424,
                        # freed 1166, mapped 1424 px; rendered orbit: 0.35×, 0.70×, 1.05×)
                        pointed = math.log(check["held_focal_freed_px"] / check["focal_px"])
                        went = math.log(again["focal_px"] / check["focal_px"])
                        confirms = pointed * went > 0 and abs(went) >= 0.5 * abs(pointed)
                        result["fixed_intrinsics"]["distortion_held"]["confirms_freed_focal"] = confirms
                        if (confirms and not suspect_reasons(again)
                                and again["registered"] >= CROSS_CHECK_MIN_REGISTERED * result["registered"]):
                            best, result["mapper"] = other, "global (distortion held)"
                            result.update(again)
        result["suspect_reasons"] = suspect_reasons(result)
        if result["suspect_reasons"] and not suspect_reasons({**result, "track_length": math.inf,
                                                              "observations_per_frame": None}):
            # suspect only for having no 3-D structure: a camera that only turns (a hover)
            # has none to find, and its rotations can still be right
            result["rotation_only"] = rotation_only_check(db, best)
            if result["rotation_only"]["sound"]:
                result["suspect_reasons"] = []
                result["mapper"] += " (rotation only)"
                # no structure, so no translation: every centre is held at the origin (the
                # mapper's positions for such a model are noise, here 28× the true path)
                for pose in result["poses"].values():
                    pose["tvec"] = [0.0, 0.0, 0.0]
                for frame in best.frames.values():  # ... in the model written beside the row too
                    frame.rig_from_world = pycolmap.Rigid3d(frame.rig_from_world.rotation, np.zeros(3))
                for point_id in list(best.point3D_ids()):
                    best.delete_point3D(point_id)
                fit = result["rotation_only"]
                # translation was never measured: the pairs' own parallax is the verdict's
                # number, and the model's baselines and triangulation angles are not numbers
                result["observability"] = {**{k: float("nan") for k in result["observability"]},
                                           "translation_observable": False, "points_used": 0,
                                           "derotated_parallax_p90_deg": fit["parallax_p90_deg"],
                                           "derotated_parallax_median_deg": fit["parallax_median_deg"]}
        if preset.refine and not result["suspect_reasons"] and "rotation only" not in result["mapper"]:
            best = keep_refined(best, result, db, window, clip_names, path_prior=preset.path_prior,
                                threads=threads)
        model_dir = work / "model"
        shutil.rmtree(model_dir, ignore_errors=True)
        model_dir.mkdir()
        best.write(model_dir)
        result["model_dir"] = str(model_dir)
    timings["map_cpu_s"] = time.process_time() - started - timings["extract_cpu_s"] - timings["match_cpu_s"]
    if models and clip_names and not result["suspect_reasons"]:
        # a suspect map is not localised into: the ladder moves on or drops the row, and on
        # the rendered hover localising into paper's suspect map cost 26 CPU-s for nothing
        localise_started = time.process_time()
        rotation_only = bool((result.get("rotation_only") or {}).get("sound"))
        correspondences: dict = {}
        result["localised"], result["localisation"] = localise_frames(
            db, image_dir, work, best, extraction, clip_names, rotation_only=rotation_only,
            correspondences=correspondences)
        timings["localise_cpu_s"] = time.process_time() - localise_started
        # a map held to its line keeps the line: adjusted again without it, the path would
        # drift back (the priors are not part of the model)
        if (preset.refine and result["localised"] and not rotation_only
                and "(path prior)" not in result["mapper"]):
            joint_started = time.process_time()
            joint, result["joint_adjustment"] = adjust_with_localised(best, result, correspondences,
                                                                      clip_names, threads=threads)
            if joint is not None:  # the model beside the row: the map and its localised frames
                written = work / "model.joint"
                shutil.rmtree(written, ignore_errors=True)
                written.mkdir()
                joint.write(written)
                shutil.rmtree(model_dir)
                written.rename(model_dir)
            timings["joint_cpu_s"] = time.process_time() - joint_started
    timings["wall_s"] = time.perf_counter() - wall
    result["timings"] = timings
    return result


# -- localisation: a pose for every 15-fps frame the map left out (child process) -------
LOCALISE_NEIGHBOURS = 2
"""A frame is matched against this many map frames on each side of it (in time)."""
LOCALISE_RATIO = 0.8
"""Lowe's ratio test on SIFT descriptors (COLMAP's own matcher: 0.8)."""
LOCALISE_MAX_ERROR_PX = 4.0
"""RANSAC inlier threshold for the absolute pose (frames are ≤ 360 rows here, ≤ 624 for a
short clip, ``Preset.for_clip``; COLMAP's mapper uses 12 px at any size)."""
LOCALISE_MIN_INLIERS = 30
LOCALISE_MIN_INLIER_RATIO = 0.25
"""A frame is localised only with at least this many PnP inliers and this share of its
2-D–3-D matches (COLMAP's mapper registers an image on 30 and 0.25 alike)."""
MAX_INTERPOLATED_RUN = 3
"""More consecutive 15-fps frames than this without a measured pose are a gap, not an
interpolation (0.2 s: at most what ``fast``'s stride of 4 leaves between its frames)."""


FLOW_WINDOW_PX = 21
"""Lucas–Kanade window, pixels a side (OpenCV's default)."""
FLOW_LEVELS = 3
"""Pyramid levels above the frame (OpenCV's default): motions of tens of pixels a step."""
FLOW_MAX_FB_PX = 0.5
"""A point followed into the next frame and back must land this close to where it was."""
FLOW_MAX_DISAGREEMENT_PX = 1.0
"""A point both chains reach in a frame (forward from the map frame before it, backward
from the one after) must land this close in both, or it is dropped; else the mean."""
FLOW_ITERATIONS, FLOW_EPSILON = 30, 0.01
"""Lucas–Kanade stops after this many iterations or a step this small (OpenCV's defaults)."""
FLOW_MAX_VIEW_CHANGE = 0.05
"""The flow is used only when the camera moves less than this share of the scene's depth
from one 15-fps frame to the next (``view_change_per_frame``): a Lucas–Kanade patch
keeps its shape only while the viewpoint barely changes. Measured (the row's ``localisation.view_change_per_frame``): 0.002–0.012 on
every rendered video clip (the FPV roll and the 1080p forward flight at 20 m/s the most), where the flow gave
0.57–1.02× SIFT's per-step rotation error; 0.14 on the Middlebury temple's still images
(7.5 cm a step 0.6 m from the object), where it gave 1.15× on the steps it touched
(0.130° against 0.113°), and 0.12 on the castle's. The bound sits between the two; no
clip between them was measured."""


def view_change_per_frame(rec, clip_names: list[str]) -> float:
    """How far the map's camera moves from one 15-fps frame to the next, as a share of the
    scene's depth: the median over consecutive map frames (in ``clip_names`` order) of
    their centres' distance over the frames between them, divided by the median distance
    from a camera to the points it sees. NaN without two map frames or points."""
    order = {name: k for k, name in enumerate(clip_names)}
    images = sorted((order[image.name], image) for image in rec.images.values()
                    if image.has_pose and image.name in order)
    steps = [np.linalg.norm(b.projection_center() - a.projection_center()) / (j - i)
             for (i, a), (j, b) in zip(images, images[1:])]
    depths = [np.linalg.norm(rec.points3D[p.point3D_id].xyz - image.projection_center())
              for _, image in images for p in image.points2D if p.has_point3D()]
    if not steps or not depths or not np.median(depths) > 0:
        return float("nan")
    return float(np.median(steps) / np.median(depths))


def tracked_into_frames(image_dir: Path, rec, clip_names: list[str]) -> dict:
    """2-D–3-D matches by optical flow for each frame of ``clip_names`` the model ``rec``
    has no pose for: every map frame's keypoints that have a 3-D point are followed frame
    by frame (pyramidal Lucas–Kanade, kept where the flow back returns within
    ``FLOW_MAX_FB_PX``) forward to the next map frame and backward to the one before; a
    frame the points do not survive (fewer than ``LOCALISE_MIN_INLIERS``: black, noise) is
    stepped over, the chain going on from the frame before it, for at most
    ``MAX_INTERPOLATED_RUN`` frames in a row (then the chain ends: more would be a gap).
    A point that leaves the image is dropped. A point both chains reach is kept if they
    agree (``FLOW_MAX_DISAGREEMENT_PX``). Returns, by name, (pixels, point ids), each
    point once."""
    import cv2

    mapped = {image.name: image for image in rec.images.values() if image.has_pose}
    chains: dict[str, list[dict]] = {name: [] for name in clip_names if name not in mapped}
    flow = dict(winSize=(FLOW_WINDOW_PX, FLOW_WINDOW_PX), maxLevel=FLOW_LEVELS,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, FLOW_ITERATIONS, FLOW_EPSILON))

    def grey(name):
        return cv2.imread(str(image_dir / name), cv2.IMREAD_GRAYSCALE)

    def follow(order):
        source, stepped = None, 0  # the last frame the chain reached (image, pixels, point ids)
        for name in order:
            if name in mapped:
                seeds = [(p.xy, p.point3D_id) for p in mapped[name].points2D if p.has_point3D()]
                image = grey(name)
                source = None if image is None or len(seeds) < LOCALISE_MIN_INLIERS else (
                    image, np.array([xy for xy, _ in seeds], np.float32).reshape(-1, 2),
                    np.array([pid for _, pid in seeds], np.int64))
                stepped = 0
                continue
            if source is None:
                continue
            image = grey(name)
            before, xy, ids = source
            good = np.zeros(len(xy), bool)
            if image is not None and image.shape == before.shape:
                moved, found, _ = cv2.calcOpticalFlowPyrLK(before, image, xy, None, **flow)
                back, found_back, _ = cv2.calcOpticalFlowPyrLK(image, before, moved, None, **flow)
                height, width = image.shape
                good = ((found.ravel() == 1) & (found_back.ravel() == 1)
                        & (np.linalg.norm(back - xy, axis=1) < FLOW_MAX_FB_PX)
                        & (moved[:, 0] >= 0) & (moved[:, 0] <= width - 1)
                        & (moved[:, 1] >= 0) & (moved[:, 1] <= height - 1))
            if good.sum() < LOCALISE_MIN_INLIERS:
                stepped += 1
                source = None if stepped > MAX_INTERPOLATED_RUN else source
                continue
            chains[name].append(dict(zip(ids[good].tolist(), moved[good].astype(np.float64))))
            source, stepped = (image, moved[good], ids[good]), 0

    follow(clip_names)
    follow(clip_names[::-1])
    out = {}
    for name, reached in chains.items():
        merged = dict(reached[0]) if reached else {}
        for pid, xy in (reached[1].items() if len(reached) == 2 else ()):
            if pid not in merged:
                merged[pid] = xy
            elif np.linalg.norm(merged[pid] - xy) <= FLOW_MAX_DISAGREEMENT_PX:
                merged[pid] = (merged[pid] + xy) / 2
            else:
                del merged[pid]
        if merged:
            ids = np.array(sorted(merged), np.int64)
            out[name] = (np.array([merged[pid] for pid in ids]), ids)
    return out


def localise_frames(db: Path, image_dir: Path, work: Path, rec, extraction, clip_names: list[str],
                    rotation_only: bool = False, correspondences: dict | None = None) -> tuple[dict, dict]:
    """Register each frame of ``clip_names`` that the model ``rec`` has no pose for into
    the model, which stays fixed, by pycolmap's LO-RANSAC absolute pose (P3P) with
    non-linear refinement of the pose on the inliers (``estimate_and_refine_absolute_pose``),
    with the map's camera, from 2-D–3-D matches found in one of two ways:

    1. Optical flow (``tracked_into_frames``): the map frames' keypoints with a 3-D point,
       followed into the frames between them, when the camera moves little from frame to
       frame against the scene's depth (``FLOW_MAX_VIEW_CHANGE``: video, not still images). A flow point is the map's own observation
       carried along, so the pose agrees with the map's; and it is several times cheaper
       than new features (README "Localised by optical flow": the stress clips' per-step
       rotation error 0.57–0.78× what SIFT matching gave, localisation 0.2–0.4× its CPU).
    2. Where that gives no pose: SIFT features of the frame (``extraction``, as the map's),
       matched (``LOCALISE_RATIO``) against the keypoints with a 3-D point of the
       ``LOCALISE_NEIGHBOURS`` nearest registered map frames on either side.

    A frame without enough inliers either way (``LOCALISE_MIN_INLIERS``,
    ``LOCALISE_MIN_INLIER_RATIO``: a black or noise frame, a blur, no overlap) stays without
    a pose; the stage interpolates it or, in a long run, leaves a gap. Why not the
    incremental mapper's own image registration: it triangulates and bundle-adjusts as it
    goes, so the keyframe map (and its consistency checks) would change under the frames it
    localises, at several times the cost.
    ``rotation_only``: the map has no 3-D points (``rotation_only_check``), so each frame
    is turned, not placed: its SIFT matches with each neighbour's keypoints are filtered by a
    RANSAC homography (a turning camera's exact model; same threshold), the rotation
    between their bearings (Kabsch) is applied to the neighbour's, the neighbours'
    results are averaged (weighted by inliers), and the camera centre is the origin, as
    for the map's frames (the row's translation is not measured).
    ``correspondences``, when given, receives each localised frame's inliers (pixels and
    point ids, each point once) for ``adjust_with_localised``.
    Returns the poses (``qvec``/``tvec`` world→camera, ``inliers``, ``matches``, ``source``
    flow / sift / rotation) by name and a summary (``tried``, ``localised``, ``tracked``: by
    flow, ``method``, median inliers, the failures' reasons)."""
    import cv2
    import pycolmap

    mapped = {img.name: img for img in rec.images.values() if img.has_pose}
    order = {name: k for k, name in enumerate(clip_names)}
    todo = [n for n in clip_names if n not in mapped]
    summary = {"tried": len(todo), "localised": 0, "tracked": 0,
               "method": "rotation" if rotation_only else "absolute pose"}
    if not todo or not mapped:
        return {}, summary
    camera = model_camera(rec)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = LOCALISE_MAX_ERROR_PX
    estimation.ransac.random_seed = 0
    poses, inliers_seen, failures = {}, [], {}

    def absolute_pose(name: str, xy: np.ndarray, xyz: np.ndarray, point_ids: np.ndarray, source: str) -> str | None:
        # the pose from these matches, or why there is none
        found = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, camera, estimation)
        inliers = int(found["num_inliers"]) if found else 0
        if inliers < LOCALISE_MIN_INLIERS or inliers < LOCALISE_MIN_INLIER_RATIO * len(xy):
            return f"{inliers} inliers of {len(xy)} matches"
        if correspondences is not None:  # the inliers, each 3-D point once (adjust_with_localised)
            mask = np.asarray(found["inlier_mask"], bool)
            _, first = np.unique(point_ids[mask], return_index=True)
            correspondences[name] = (xy[mask][first], point_ids[mask][first])
        pose = found["cam_from_world"]
        x, y, z, w = pose.rotation.quat  # [x, y, z, w]
        poses[name] = {"qvec": [float(w), float(x), float(y), float(z)],
                       "tvec": [float(v) for v in pose.translation],
                       "inliers": inliers, "matches": len(xy), "source": source}
        inliers_seen.append(inliers)
        return None

    if not rotation_only:
        change = view_change_per_frame(rec, clip_names)
        summary["view_change_per_frame"] = round(change, 4) if np.isfinite(change) else None
        tracked = {}
        try:
            if change <= FLOW_MAX_VIEW_CHANGE:  # NaN: not
                tracked = tracked_into_frames(image_dir, rec, clip_names)
        except Exception as exc:  # noqa: BLE001 - the flow is a shortcut: SIFT localises every frame without it
            summary["flow_error"] = f"{type(exc).__name__}: {exc}"[:300]
        for name, (xy, point_ids) in tracked.items():
            if len(point_ids) >= LOCALISE_MIN_INLIERS:
                xyz = np.array([rec.points3D[int(pid)].xyz for pid in point_ids])
                absolute_pose(name, xy, xyz, point_ids, "flow")
        summary["tracked"] = len(poses)
        todo = [n for n in todo if n not in poses]
    if not todo:
        summary.update(localised=len(poses), median_inliers=float(np.median(inliers_seen)), failed={})
        return poses, summary
    local_db = work / "localise.db"
    local_db.unlink(missing_ok=True)
    pycolmap.extract_features(local_db, image_dir, image_names=todo, camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    keys = sorted((order[n], n) for n in mapped if n in order)
    key_index = np.array([k for k, _ in keys])
    map_features: dict[str, tuple] = {}

    def features_of(database, name):
        image = database.read_image_with_name(name)
        return (database.read_keypoints(image.image_id)[:, :2].astype(np.float64),
                np.asarray(database.read_descriptors(image.image_id).data, np.float32))

    def map_frame(name):
        # keypoints of a map frame that have a 3-D point: their descriptors and the points
        # (rotation only: every keypoint, and its pixel position instead of a point)
        if name not in map_features and rotation_only:
            keypoints, descriptors = features_of(main, name)
            map_features[name] = (descriptors, keypoints, None)
        if name not in map_features:
            image = mapped[name]
            with_point = [(j, p.point3D_id) for j, p in enumerate(image.points2D) if p.has_point3D()]
            _, descriptors = features_of(main, name)
            index = np.array([j for j, _ in with_point], int)
            xyz = np.array([rec.points3D[pid].xyz for _, pid in with_point]).reshape(-1, 3)
            map_features[name] = (descriptors[index], xyz, np.array([pid for _, pid in with_point], np.int64))
        return map_features[name]

    def turn_from_neighbours(name, keypoints, descriptors, neighbours):
        # rotation only: each neighbour's rotation turned by the rotation between the
        # bearings of the homography's inliers
        total, inliers, matched = np.zeros((3, 3)), 0, 0
        for neighbour in neighbours if len(descriptors) else []:
            map_desc, map_xy, _ = map_frame(neighbour)
            pairs = [p[0] for p in matcher.knnMatch(descriptors, map_desc, k=2)
                     if len(p) == 2 and p[0].distance < LOCALISE_RATIO * p[1].distance]
            matched += len(pairs)
            if len(pairs) < 8:
                continue
            here = keypoints[[m.queryIdx for m in pairs]]
            there = map_xy[[m.trainIdx for m in pairs]]
            cv2.setRNGSeed(0)
            _, mask = cv2.findHomography(there, here, cv2.RANSAC, LOCALISE_MAX_ERROR_PX)
            keep = np.flatnonzero(mask.ravel()) if mask is not None else []
            if len(keep) < 8:
                continue
            turn = consistency.kabsch(camera_bearings(camera, there[keep]), camera_bearings(camera, here[keep]))
            total += len(keep) * (turn @ mapped[neighbour].cam_from_world().rotation.matrix())
            inliers += len(keep)
        if inliers < LOCALISE_MIN_INLIERS or inliers < LOCALISE_MIN_INLIER_RATIO * max(matched, 1):
            return f"{inliers} inliers of {matched} matches"
        R = consistency.nearest_rotation(total)  # the inlier-weighted mean rotation (chordal)
        w, x, y, z = from_matrix(R)
        return {"qvec": [float(w), float(x), float(y), float(z)], "tvec": [0.0, 0.0, 0.0],  # centre at the origin
                "inliers": int(inliers), "matches": int(matched), "source": "rotation"}

    matcher = cv2.BFMatcher(cv2.NORM_L2)
    main, local = pycolmap.Database.open(db), pycolmap.Database.open(local_db)
    try:
        for name in todo:
            keypoints, descriptors = features_of(local, name)
            at = np.searchsorted(key_index, order[name])
            neighbours = [n for _, n in keys[max(0, at - LOCALISE_NEIGHBOURS):at + LOCALISE_NEIGHBOURS]]
            if rotation_only:
                found = turn_from_neighbours(name, keypoints, descriptors, neighbours)
                if isinstance(found, str):
                    failures[name] = found
                else:
                    poses[name] = found
                    inliers_seen.append(found["inliers"])
                continue
            best: dict[int, tuple] = {}  # query keypoint -> (distance, xyz, point id): each keypoint once
            for neighbour in neighbours if len(descriptors) else []:
                map_desc, xyz, point_ids = map_frame(neighbour)
                if len(map_desc) < 2:
                    continue
                for pair in matcher.knnMatch(descriptors, map_desc, k=2):
                    if len(pair) == 2 and pair[0].distance < LOCALISE_RATIO * pair[1].distance:
                        m = pair[0]
                        if m.queryIdx not in best or m.distance < best[m.queryIdx][0]:
                            best[m.queryIdx] = (m.distance, xyz[m.trainIdx], point_ids[m.trainIdx])
            if len(best) < LOCALISE_MIN_INLIERS:
                failures[name] = f"{len(best)} matches"
                continue
            query = np.array(sorted(best))
            why = absolute_pose(name, keypoints[query], np.array([best[q][1] for q in query]),
                                np.array([best[q][2] for q in query], np.int64), "sift")
            if why:
                failures[name] = why
    finally:
        main.close()
        local.close()
    summary.update(localised=len(poses),
                   median_inliers=float(np.median(inliers_seen)) if inliers_seen else None,
                   failed=dict(list(failures.items())[:20]))
    return poses, summary


FOCAL_SWEEP = (0.2, 2.5, 48)
"""Focal lengths tried by ``focal_from_fundamentals``: 48 log-spaced, 0.2–2.5 × width."""
FOCAL_SHARPNESS = 2.0
"""The sweep's best focal length is used only if 1.5× either side scores this much worse."""
FOCAL_MIN_PAIRS = 10
"""Fewer uncalibrated verified pairs than this: too little to estimate from."""


def focal_from_fundamentals(fundamentals, width: int, height: int) -> dict:
    """The focal length (pixels; principal point at the centre) that makes the pairs'
    fundamental matrices most nearly essential: for each candidate f, the median over
    pairs of (σ1 − σ2) / (σ1 + σ2) of Kᵀ F K (an essential matrix has σ1 = σ2; Mendonça &
    Cipolla 1999). ``sharp``: the minimum is interior and clearly lower than 1.5× either
    side. Motions degenerate for it (forward translation without rotation, orbits whose
    optical axes meet, pure rotation) give a flat curve: then it is not sharp and says
    nothing. Returns ``estimate_px``, ``sharp``, ``pairs`` and the curve's ``contrast``."""
    fundamentals = [np.asarray(F, float) for F in fundamentals]
    if len(fundamentals) < FOCAL_MIN_PAIRS:
        return {"estimate_px": None, "sharp": False, "pairs": len(fundamentals), "contrast": None}
    low, high, count = FOCAL_SWEEP
    grid = np.geomspace(low, high, count) * width
    F = np.stack(fundamentals)

    def score(f: float) -> float:
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
        return float(np.median((s[:, 0] - s[:, 1]) / (s[:, 0] + s[:, 1])))

    scores = np.array([score(f) for f in grid])
    best = int(np.argmin(scores))
    f = float(grid[best])
    contrast = min(score(f / 1.5), score(f * 1.5)) / max(scores[best], 1e-12)
    sharp = 0 < best < count - 1 and contrast >= FOCAL_SHARPNESS
    return {"estimate_px": round(f, 2), "sharp": bool(sharp), "pairs": len(fundamentals),
            "contrast": round(float(contrast), 2)}


def median_keypoints(db: Path) -> float:
    """SIFT keypoints per image in the database, the median image's (a few black or faded
    frames do not move it)."""
    import pycolmap

    database = pycolmap.Database.open(db)
    try:
        counts = [database.num_keypoints_for_image(image.image_id) for image in database.read_all_images()]
    finally:
        database.close()
    return float(np.median(counts)) if counts else 0.0


def _intrinsics_suspect(reasons: list[str]) -> bool:
    """A suspect verdict that names the lens (focal length or radial distortion)."""
    return any(r.startswith(("focal", "radial distortion")) for r in reasons)


def _set_camera(db: Path, focal_px: float) -> None:
    """The database's camera: this focal length, principal point at the centre, no distortion."""
    import pycolmap

    database = pycolmap.Database.open(db)
    try:
        camera = database.read_all_cameras()[0]
        params = np.zeros(len(camera.params))
        params[list(camera.focal_length_idxs())] = focal_px
        params[list(camera.principal_point_idxs())] = [camera.width / 2, camera.height / 2]
        camera.params = params
        database.update_camera(camera)
    finally:
        database.close()


def calibrate_focal(db: Path) -> dict:
    """Estimate the focal length before mapping: a sweep over the verified pairs'
    fundamental matrices (``focal_from_fundamentals``). When it is sharp and inside
    ``FOCAL_RANGE``, the camera in the database starts from it (the mappers still refine
    it); otherwise the prior stays. COLMAP's own view-graph calibration
    (``pycolmap.calibrate_view_graph``) was tried first and measured: its answer depended
    on where it started (FPV clip, true focal 107 px: 117, 225 or 102 px from priors of
    128, 224 and 384 px), so it is not used (README "SfM presets")."""
    import pycolmap

    UNCALIBRATED = 3  # pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    database = pycolmap.Database.open(db)
    try:
        camera = database.read_all_cameras()[0]
        prior = float(camera.mean_focal_length())
        _, geometries = database.read_two_view_geometries()
        fundamentals = [g.F for g in geometries if int(g.config) == UNCALIBRATED]
        found = focal_from_fundamentals(fundamentals, camera.width, camera.height)
        low, high = FOCAL_RANGE
        used = found["sharp"] and low <= found["estimate_px"] / max(camera.width, camera.height) <= high
        if used:
            params = np.array(camera.params, float)
            params[list(camera.focal_length_idxs())] = found["estimate_px"]
            camera.params = params
            database.update_camera(camera)
    finally:
        database.close()
    return {"prior_px": round(prior, 2), **found, "used": bool(used)}


def match_revisits(db: Path, work: Path, rec, window: int, matching, verification) -> dict:
    """Match (and verify) the pairs of ``rec``'s frames that look the same way again after
    a turn, more than ``window`` mapped frames apart (``consistency.revisit_pairs``): the
    pairs sequential matching left out. Returns ``pairs`` and ``verified`` (pairs with a
    two-view geometry now)."""
    import pycolmap

    a = observability.reconstruction_arrays(rec)
    pairs = consistency.revisit_pairs(a["rotations"], window)
    if not pairs:
        return {"pairs": 0, "verified": 0}
    listing = work / "revisit-pairs.txt"
    listing.write_text("".join(f"{a['names'][i]} {a['names'][j]}\n" for i, j in pairs))
    pycolmap.match_image_pairs(db, matching_options=matching, verification_options=verification,
                               pairing_options=pycolmap.ImportedPairingOptions(match_list_path=listing),
                               device=pycolmap.Device.cpu)
    database = pycolmap.Database.open(db)
    try:
        ids = [database.read_image_with_name(name).image_id for name in a["names"]]
        verified = sum(database.exists_two_view_geometry(ids[i], ids[j])
                       and len(database.read_two_view_geometry(ids[i], ids[j]).inlier_matches) > 0
                       for i, j in pairs)
    finally:
        database.close()
    return {"pairs": len(pairs), "verified": int(verified)}


def camera_bearings(camera, pixels) -> np.ndarray:
    """Unit rays in ``camera``'s frame towards pixels (N, 2), undistorted by its model."""
    plane = np.asarray(camera.cam_from_img(np.asarray(pixels, np.float64)), float).reshape(-1, 2)
    ray = np.c_[plane, np.ones(len(plane))]
    return ray / np.linalg.norm(ray, axis=1, keepdims=True)


def verified_pair_bearings(db: Path, camera, names: list[str], pairs: list[tuple[int, int]]) -> dict:
    """Per pair (indices into ``names``) with a verified two-view geometry in the database:
    the unit bearings of its inlier matches in each image, through ``camera``."""
    import pycolmap

    found = {}
    database = pycolmap.Database.open(db)
    try:
        ids = {name: database.read_image_with_name(name).image_id for name in names}
        for i, j in pairs:
            id_i, id_j = ids[names[i]], ids[names[j]]
            if not database.exists_two_view_geometry(id_i, id_j):
                continue
            inliers = np.asarray(database.read_two_view_geometry(id_i, id_j).inlier_matches, int).reshape(-1, 2)
            if not len(inliers):
                continue
            found[(i, j)] = (camera_bearings(camera, database.read_keypoints(id_i)[inliers[:, 0], :2]),
                             camera_bearings(camera, database.read_keypoints(id_j)[inliers[:, 1], :2]))
    finally:
        database.close()
    return found


def model_camera(rec):
    """The clip's one camera (``CameraMode.SINGLE``)."""
    return next(iter(rec.cameras.values()))


ROTATION_AVERAGING_ROUNDS = 20
"""Sweeps of ``rotation_averaged_model``'s averaging (each frame to its pairs' mean)."""


def rotation_averaged_model(db: Path, names: list[str] | None):
    """A rotations-only model (a pycolmap ``Reconstruction`` of posed images, no points,
    every camera centre at the origin) from every verified pair of ``names`` in ``db``,
    or None when they do not describe a camera that only turns (a
    consecutive pair missing in more than ``1 − MIN_PAIR_COVERAGE`` of the steps, or
    ``observability.MIN_DEROTATED_PARALLAX_DEG`` of parallax left: the mapper failed for
    another reason). Each pair's rotation is the best one between its inliers' bearings
    (Kabsch, through the database's prior camera), averaged into the frames' rotations by
    ``consistency.average_rotations`` (``ROTATION_AVERAGING_ROUNDS`` sweeps)."""
    import pycolmap

    database = pycolmap.Database.open(db)
    try:
        images = sorted(database.read_all_images(), key=lambda image: image.name)
        if names:
            wanted = set(names)
            images = [image for image in images if image.name in wanted]
        camera = database.read_camera(images[0].camera_id) if images else None
    finally:
        database.close()
    if len(images) < 3:
        return None
    found = {pair: b for pair, b in verified_pair_bearings(
        db, camera, [image.name for image in images],
        [(i, j) for i in range(len(images)) for j in range(i + 1, len(images))]).items()
        if len(b[0]) >= consistency.MIN_SHARED_POINTS}
    turns = {pair: (consistency.kabsch(*found[pair]), len(found[pair][0])) for pair in found}  # camera i → j
    rotations = consistency.average_rotations(turns, len(images), ROTATION_AVERAGING_ROUNDS)
    if rotations is None:
        return None  # a break in the chain: nothing ties the frames after it to those before
    fit = consistency.pair_rotation_fit(rotations, found)
    if (fit["consecutive"] < consistency.MIN_PAIR_COVERAGE * (len(images) - 1)
            or not fit["parallax_p90_deg"] < observability.MIN_DEROTATED_PARALLAX_DEG):
        return None
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    for image, R in zip(images, rotations):
        posed = pycolmap.Image(name=image.name, camera_id=camera.camera_id, image_id=image.image_id)
        rec.add_image_with_trivial_frame(posed, pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.zeros(3)))
    return rec


def rotation_only_check(db: Path, rec) -> dict:
    """Is ``rec`` (suspect for having no 3-D structure) a sound rotation-only model? Its
    rotations against every verified pair of its frames in ``db`` (their inlier matches,
    read with ``rec``'s lens: ``consistency.pair_rotation_fit``). ``sound`` when a verified
    pair links at least ``consistency.MIN_PAIR_COVERAGE`` of its consecutive frames, the
    median disagreement is within the neighbours' bound (``MAX_ROTATION_DISAGREEMENT_DEG``),
    the widest pair shows less parallax than translation needs
    (``observability.MIN_DEROTATED_PARALLAX_DEG``), and the model's own tracks do not make
    its translation observable: it has no structure because the matches show none to find.
    (A pair COLMAP verified as PLANAR_OR_PANORAMIC keeps the homography's inliers only, so
    off-plane parallax above its 4-px threshold is cut from that pair; the pairs verified
    with a fundamental matrix and the model's tracks are the rest of the evidence.)"""
    arrays = observability.reconstruction_arrays(rec)
    count = len(arrays["names"])
    # every pair the database verified (the window's and sequential matching's quadratic
    # ones further apart): the widest pair decides whether there was parallax to find
    pairs = [(i, j) for i in range(count) for j in range(i + 1, count)]
    found = verified_pair_bearings(db, model_camera(rec), arrays["names"], pairs)
    fit = consistency.pair_rotation_fit(arrays["rotations"], found)
    coverage = fit["consecutive"] / max(count - 1, 1)
    why = []
    if coverage < consistency.MIN_PAIR_COVERAGE:
        why.append(f"{fit['consecutive']} of {count - 1} consecutive frames verified")
    if not fit["median_deg"] <= consistency.MAX_ROTATION_DISAGREEMENT_DEG:
        why.append(f"rotations {fit['median_deg']:.2f}° off the pairs' own")
    if not fit["parallax_p90_deg"] < observability.MIN_DEROTATED_PARALLAX_DEG:
        why.append(f"the pairs show {fit['parallax_p90_deg']:.2f}° of parallax: structure was there to find")
    if observability.reconstruction_observability(rec, arrays)["translation_observable"]:
        why.append("the model's own tracks make its translation observable")
    return {**{k: (None if not math.isfinite(v) else round(v, 4)) if isinstance(v, float) else v
               for k, v in fit.items()},  # NaN (no pair) is null in the row's JSON
            "pairs_tried": len(pairs), "sound": not why, "why_not": "; ".join(why) or None}


def summarise(rec, db: Path | None = None, window: int = 0) -> dict:
    """What the ladder judges a model by (``suspect_reasons``); with ``db``, also its
    rotations against the revisit pairs more than ``window`` frames apart matched there."""
    poses = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        x, y, z, w = pose.rotation.quat  # pycolmap gives [x, y, z, w]
        poses[image.name] = {"qvec": [float(w), float(x), float(y), float(z)],
                             "tvec": [float(v) for v in pose.translation]}
    camera = model_camera(rec)
    params = [float(p) for p in camera.params]
    arrays = observability.reconstruction_arrays(rec)  # read once for both checks below
    return {"registered": len(poses), "points": rec.num_points3D(),
            "reproj_error": float(rec.compute_mean_reprojection_error()),
            "track_length": float(rec.compute_mean_track_length()),
            "camera_model": camera.model_name, "camera_params": params,
            "principal_point": [float(camera.principal_point_x), float(camera.principal_point_y)],
            "width": camera.width, "height": camera.height,
            "focal_px": float(camera.mean_focal_length()), "poses": poses,
            "observations_per_frame": rec.compute_num_observations() / max(len(poses), 1),
            # the model's rotations against each pair of neighbouring frames' own geometry
            "rotation_disagreement": consistency.reconstruction_rotation_disagreement(rec, arrays),
            # ... and against the views seen again after a turn (matched in ``db``)
            "revisit_disagreement": (None if db is None else consistency.revisit_disagreement(
                arrays["rotations"], verified_pair_bearings(db, model_camera(rec), arrays["names"], consistency.revisit_pairs(
                    arrays["rotations"], window, most=None)), arrays["focal_px"])),
            # parallax and baseline: is the translation of this model observable at all?
            "observability": observability.reconstruction_observability(rec, arrays)}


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


HELD_FOCAL_CONTRADICTED = 1.5
"""A held focal length is contradicted when, freed, bundle adjustment moves it this many
times away (either way) to a value inside ``FOCAL_RANGE``: the matches prefer another,
plausible lens. (A drift out of the range is the wrong basin the lens was held against.)"""


REFINE_LOSS_SCALE_PX = 0.5
"""``refine_model``'s Cauchy loss scale on the reprojection errors (pixels of the mapped
frames). Over the keyframe maps of the 4-s stress clips and the Strecha sets, 0.5 px
bettered the per-step rotation of every one (0.25 px made the gimbal-jitter map worse,
1 px did less): README "A final robust adjustment"."""
PATH_PRIOR_STD = 0.01
"""``refine_model(hold_path=True)``: each centre's prior standard deviation, as a share of
the line's length. On the 4-s 60°/s pan (with a plain squared loss) a prior bent 2–10 % of
the path off the true line still gave 0.029–0.075° per map step (the mapper alone:
0.146°); a prior of 3 % or more was too weak to matter (0.13–0.14°)."""
REFINE_MAX_REPROJ_RATIO = 1.25
"""The refined model is kept only if its mean reprojection error stays within this
multiple of the mapper's: a path the matches do see (not a straight line) costs pixels to
hold, and a robust loss should not trade the bulk of the matches for a few."""
PATH_PRIOR_MAX_STEP_TURN_DEG = 0.5
"""A model held to a line is kept only if its rotation from one frame to the next (time
order, the median step) moved by at most this from the mapper's: holding a drift's path
corrects what its noise bent (the 4-s 60°/s pan: tenths of a degree a step), it does not
turn the cameras. On the Middlebury temple's ring around an object, a path no line fits,
the held model passed the reprojection bound (1.21×) with every camera turned (63° off
the truth after alignment)."""


PRINCIPAL_POINT_MIN_VIEW_CHANGE = 0.05
"""``refine_model`` adjusts the principal point too only in a map whose camera moves more
than this share of the scene's depth a frame (``view_change_per_frame``): still
photographs, not video. Measured (2026-12-25; README "Still photographs: the principal
point"): on the five real still sets of bench/sfm_real.py (0.12–0.21) the per-step
rotation error went to 0.41–0.69× and the step direction's (median) to 0.31–0.64× of what
the centred principal point gave (Strecha fountain: 0.280° → 0.086°; its true principal
point 5.0 / 5.6 px off centre, found 0.5 / 2.9 px from it). On TUM's office frames (0.13;
no true poses) the principal point found is further from the calibration's than the centre
is (5.0 / 9.6 px against 0.1 / 7.6 px). Freed on every map (a research
run), on the rendered 4-s video clips (0.004–0.013; rendered with it centred) it made the
orbit's per-step rotation 0.0074° → 0.068°, the gimbal jitter's 0.0077° → 0.016° and the
forward flight's step direction 1.34° → 4.44°: a few seconds of video turn the camera too
little to tell a shifted principal point from a turned camera. The same split as
``FLOW_MAX_VIEW_CHANGE``, and the bound sits in the same unmeasured gap between the two.
It is a rate, not the map's whole spread of views: a fast, low video (20 m/s at 20 m:
about 0.07) would be freed, a long slow orbit held; neither was measured."""


def frees_principal_point(rec, clip_names: list[str] | None) -> tuple[bool, float]:
    """Whether ``keep_refined`` frees the principal point of ``rec`` (its frames in
    ``clip_names`` order, else by name): ``view_change_per_frame`` above
    ``PRINCIPAL_POINT_MIN_VIEW_CHANGE`` (NaN: not). Also returns the view change."""
    names = clip_names or sorted(image.name for image in rec.images.values())
    change = view_change_per_frame(rec, names)
    return bool(change > PRINCIPAL_POINT_MIN_VIEW_CHANGE), change


def keep_refined(rec, result: dict, db: Path, window: int, clip_names: list[str] | None,
                 path_prior: bool, threads: int = 1):
    """``rec`` (sound, summarised in ``result``) refined by ``refine_model``, with its path
    held to a line when ``path_prior`` and its translation is not observable, and the lens
    held when the fixed-intrinsics fallback mapped it (the distortion alone when it was
    mapped with the distortion held). The refined model is returned, and ``result``
    updated to it, only if it is finite, still sound and stays within
    ``REFINE_MAX_REPROJ_RATIO`` of the mean reprojection error (an adjustment keeps every
    frame registered; it only drops observations, ``_filtered``), and, held to the line,
    if its per-step rotations moved at most ``PATH_PRIOR_MAX_STEP_TURN_DEG`` (``step_turn``);
    else ``rec``, and a refinement that raises leaves ``rec`` standing too. A refused line
    is followed by the plain robust adjustment (``refinement.path_prior_refused`` keeps the
    line's attempt). The principal point is adjusted too in a map of still photographs
    (``frees_principal_point``, not with the lens held; ``refinement.principal_point_freed``);
    a refinement so adjusted that is not kept (a principal point more than
    ``MAX_PRINCIPAL_POINT_OFFSET`` off centre is suspect) is done again with it held
    (``refinement.principal_point_refused`` keeps the first). A model held to the line, or
    refined after a refused one, keeps the mapper's observability verdict (translation not
    observable): the adjustment is no new measurement. ``result["refinement"]`` says what
    was tried and found, and ``why`` one was not kept."""
    hold = path_prior and result["observability"].get("translation_observable") is False
    hold_lens = result["mapper"].endswith("(fixed intrinsics)")
    free_point, change = frees_principal_point(rec, clip_names)
    free_point = free_point and not hold_lens

    def attempt(hold_path: bool, free_point: bool):
        refined, check = {"model": None, "held": False}, None
        try:
            refined = refine_model(rec, clip_names, hold_path=hold_path, threads=threads, hold_lens=hold_lens,
                                   hold_distortion=result["mapper"].endswith("(distortion held)"),
                                   free_principal_point=free_point)
            model = refined["model"]
            centres = [image.projection_center() for image in model.images.values() if image.has_pose]
            if not (np.isfinite(centres).all() and np.isfinite([p.xyz for p in model.points3D.values()]).all()):
                refined["why"] = "the adjustment diverged (non-finite poses or points)"
            else:
                check = summarise(refined["model"], db, window)
        except Exception as exc:  # noqa: BLE001 - a failed refinement must not lose the mapper's model
            refined["why"] = f"{type(exc).__name__}: {exc}"[:300]
        model = refined.pop("model")
        turned_ok = True
        if check and refined.get("held"):
            refined["step_turn_deg"] = round(step_turn(rec, model, clip_names), 4)
            turned_ok = refined["step_turn_deg"] <= PATH_PRIOR_MAX_STEP_TURN_DEG
        reasons = suspect_reasons(check) if check else []
        within = bool(check) and check["reproj_error"] <= REFINE_MAX_REPROJ_RATIO * result["reproj_error"]
        refined.update(path_prior=hold_path, principal_point_freed=free_point,
                       view_change_per_frame=round(change, 4) if np.isfinite(change) else None,
                       focal_before_px=round(result["focal_px"], 2),
                       reproj_before_px=round(result["reproj_error"], 4),
                       kept=bool(check and turned_ok and not reasons and within))
        if check and not refined["kept"]:  # added to what refine_model said (priors not applied)
            refined["why"] = "; ".join(([refined["why"]] if refined.get("why") else []) + reasons + (
                [] if within else [f"reprojection error beyond {REFINE_MAX_REPROJ_RATIO}× the mapper's"]) + (
                [] if turned_ok else [f"steps turned beyond {PATH_PRIOR_MAX_STEP_TURN_DEG}°"]))
        if check:
            refined.update(focal_px=round(check["focal_px"], 2), reproj_px=round(check["reproj_error"], 4))
            if free_point:
                refined["principal_point_px"] = [round(v, 2) for v in check["principal_point"]]
        return refined, check, model

    def attempts(free_point: bool):
        refined, check, model = attempt(hold, free_point)
        if refined["held"] and not refined["kept"]:
            # the line did not fit this path (a ring around an object is no line): the plain
            # robust adjustment instead, the line's attempt kept in the record
            line = {k: v for k, v in refined.items() if k not in ("focal_before_px", "reproj_before_px")}
            refined, check, model = attempt(False, free_point)
            refined["path_prior_refused"] = line
        return refined, check, model

    refined, check, model = attempts(free_point)
    if free_point and not refined["kept"]:
        freed = {k: v for k, v in refined.items() if k not in ("focal_before_px", "reproj_before_px")}
        refined, check, model = attempts(False)
        refined["principal_point_refused"] = freed
    mapper, verdict = result["mapper"], result["observability"]
    if refined["kept"]:
        result.update(check)
        mapper += " (path prior)" if refined["held"] else " (refined)"
        if refined["held"] or "path_prior_refused" in refined:
            result["observability"] = verdict  # the mapper's: the adjustment is no new measurement
    result.update(mapper=mapper, refinement=refined)
    return model if refined["kept"] else rec


JOINT_MIN_OBSERVATIONS = 30
"""A localised frame joins the joint adjustment with at least this many PnP inliers on
points the map still has (``LOCALISE_MIN_INLIERS`` alike)."""
JOINT_MAX_ITERATIONS = 3
"""Ceres iterations of the joint adjustment (its default: 100). The map is at its robust
optimum already and each localised frame at its PnP one, so few are needed: on the
Middlebury temple 3, 5, 10 and 100 gave 0.2044°, 0.2049°, 0.2047° and 0.2044° a step
(0.2151° without the adjustment); on the 1080p 20 m/s forward flight 0.0076° with 3 and
0.0079° with 100 (0.0099° without), at 0.35 CPU-s against 7 (research runs, 2026-12-24)."""


def adjust_with_localised(rec, result: dict, correspondences: dict, clip_names: list[str],
                          threads: int = 1) -> tuple:
    """The map ``rec`` and the frames localised in it bundle-adjusted together: each
    localised frame's PnP inliers (``correspondences``: keypoints and the map's 3-D point
    ids) become observations of those points, and one robust adjustment
    (``refine_model``'s loss and lens rules, the principal point held where the map's
    refinement left it; ``JOINT_MAX_ITERATIONS``) moves every pose and
    point; COLMAP holds the gauge at the first map frames, so a localised frame left out
    (fewer than ``JOINT_MIN_OBSERVATIONS`` inliers, or a name the model already has) keeps
    its PnP pose in the same frame. Why: a localised frame was posed against a map held
    fixed, so its own matches never corrected the map, and its pose carries the map's error
    near it; COLMAP's incremental mapper adjusts every image it registers. Kept only if
    finite, still sound (``suspect_reasons`` of the joint model, ``summarise``d), within
    ``REFINE_MAX_REPROJ_RATIO`` of the map's reprojection error, and if the map frames'
    rotation from one to the next moved by at most ``PATH_PRIOR_MAX_STEP_TURN_DEG`` (it
    refines, it does not turn). Then ``result``'s map and localised poses, lens, points,
    reprojection error and track statistics are the joint model's; its observability
    verdict stays the map's (the frames added see the same scene from between the map's).
    Anything that raises leaves ``result`` as it was. Returns (the joint model or None, a
    record: what was added, ``kept``, and ``why`` not)."""
    import pycolmap

    record: dict = {"frames_added": 0, "observations_added": 0, "reproj_before_px": round(result["reproj_error"], 4)}
    try:
        joint = pycolmap.Reconstruction(rec)
        camera_id = next(iter(joint.cameras))
        next_id = max(joint.images) + 1
        names = {image.name for image in joint.images.values()}
        added = {}
        for name in result["localised"]:
            xy, point_ids = correspondences.get(name, (np.zeros((0, 2)), np.zeros(0, np.int64)))
            keep = [j for j, pid in enumerate(point_ids) if joint.exists_point3D(int(pid))]
            if len(keep) < JOINT_MIN_OBSERVATIONS or name in names:
                continue
            image = pycolmap.Image(name=name, keypoints=np.ascontiguousarray(xy[keep], np.float64),
                                   camera_id=camera_id, image_id=next_id)
            w, x, y, z = result["localised"][name]["qvec"]
            joint.add_image_with_trivial_frame(image, pycolmap.Rigid3d(
                pycolmap.Rotation3d(np.array([x, y, z, w], float)), np.asarray(result["localised"][name]["tvec"], float)))
            for j, pid in enumerate(point_ids[keep]):
                joint.add_observation(int(pid), pycolmap.TrackElement(next_id, j))
            added[name] = next_id
            next_id += 1
        record.update(frames_added=len(added),
                      observations_added=int(sum(joint.images[i].num_points3D for i in added.values())))
        if not added:
            return None, {**record, "kept": False, "why": "no localised frame with enough inliers"}
        # the mapper label has gained " (refined)" since the lens was held: "in", not endswith
        options = robust_adjustment_options(threads, hold_lens="(fixed intrinsics)" in result["mapper"],
                                            hold_distortion="(distortion held)" in result["mapper"])
        options.ceres.solver_options.max_num_iterations = JOINT_MAX_ITERATIONS
        pycolmap.bundle_adjustment(joint, options)
        joint = _filtered(joint)
        posed = [image for image in joint.images.values() if image.has_pose]
        if not (np.isfinite([image.projection_center() for image in posed]).all()
                and np.isfinite([p.xyz for p in joint.points3D.values()]).all()):
            return None, {**record, "kept": False, "why": "the adjustment diverged (non-finite poses or points)"}
        check = summarise(joint)  # no revisit check: the localised frames are not in ``db``
        turn = step_turn(rec, joint, clip_names)
        reasons = suspect_reasons(check)
        record.update(reproj_px=round(check["reproj_error"], 4), focal_px=round(check["focal_px"], 2),
                      map_step_turn_deg=round(turn, 4),
                      kept=bool(not reasons and turn <= PATH_PRIOR_MAX_STEP_TURN_DEG
                                and check["reproj_error"] <= REFINE_MAX_REPROJ_RATIO * result["reproj_error"]))
        if not record["kept"]:
            record["why"] = "; ".join(reasons) or (
                f"reprojection error {check['reproj_error']:.3f} px past {REFINE_MAX_REPROJ_RATIO}x the map's"
                if turn <= PATH_PRIOR_MAX_STEP_TURN_DEG else
                f"the map frames' steps turned {turn:.3f} deg > {PATH_PRIOR_MAX_STEP_TURN_DEG}")
            return None, record
    except Exception as exc:  # noqa: BLE001 - a failed adjustment must not lose the map or its localised poses
        return None, {**record, "kept": False, "why": f"{type(exc).__name__}: {exc}"[:300]}
    for poses in (result["poses"], result["localised"]):
        for name in poses:
            if name in check["poses"]:
                poses[name].update(check["poses"][name])
    result.update({k: check[k] for k in ("points", "reproj_error", "track_length", "camera_params", "focal_px",
                                         "observations_per_frame")})
    return joint, record


def step_turn(before, after, clip_names: list[str] | None = None) -> float:
    """How far the rotation from each frame to the next (in ``clip_names`` order, else by
    name) moved between two models of the same frames: the median step's angle, degrees."""
    def rotations(rec):
        return {image.name: image.cam_from_world().rotation.matrix() for image in rec.images.values()
                if image.has_pose}

    a, b = rotations(before), rotations(after)
    order = {name: k for k, name in enumerate(clip_names or sorted(a))}
    names = sorted((n for n in a if n in b), key=lambda n: order.get(n, len(order)))
    angles = []
    for first, second in zip(names, names[1:]):
        change = (a[first] @ a[second].T).T @ (b[first] @ b[second].T)
        angles.append(math.degrees(math.acos(np.clip((np.trace(change) - 1) / 2, -1.0, 1.0))))
    return float(np.median(angles)) if angles else 0.0


def path_line_priors(images: list, clip_names: list[str] | None = None) -> tuple[list | None, dict]:
    """Pose priors drawing each of ``images`` (posed, of one model) towards the
    constant-velocity line fitted to their centres over time (``clip_names`` order, else
    the names'), ``PATH_PRIOR_STD`` × the line's length on each axis; and ``line_length``
    and ``path_off_line`` (the centres' largest distance from the line, over its length).
    None (with ``why``) for fewer than 3 frames or no motion."""
    import pycolmap

    order = {name: k for k, name in enumerate(clip_names or sorted(image.name for image in images))}
    images = sorted(images, key=lambda image: order.get(image.name, len(order)))
    if len(images) < 3:
        return None, {"why": "fewer than 3 frames"}
    centres = np.array([image.projection_center() for image in images])
    times = np.array([order.get(image.name, k) for k, image in enumerate(images)], float)
    basis = np.c_[times, np.ones_like(times)]
    line = basis @ np.linalg.lstsq(basis, centres, rcond=None)[0]
    length = float(np.linalg.norm(line[-1] - line[0]))
    if not length > 0:
        return None, {"why": "no motion"}
    info = {"line_length": round(length, 4),
            "path_off_line": round(float(np.max(np.linalg.norm(centres - line, axis=1)) / length), 4)}
    # COLMAP first aligns the model to the priors by a Sim(3) RANSAC, which is degenerate
    # for points on one line (the priors are then silently dropped): a zigzag of 1e-6 of
    # the length across the line makes it solvable and moves no prior measurably.
    direction = (line[-1] - line[0]) / length
    across = np.cross(direction, np.eye(3)[np.argmin(np.abs(direction))])
    across /= np.linalg.norm(across)
    line = line + np.outer(1e-6 * length * (-1.0) ** np.arange(len(line)), across)
    priors = [pycolmap.PosePrior(corr_data_id=image.data_id, position=np.ascontiguousarray(p, np.float64),
                                 position_covariance=np.eye(3) * (PATH_PRIOR_STD * length) ** 2,
                                 coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
              for image, p in zip(images, line)]
    return priors, info


def robust_adjustment_options(threads: int, hold_lens: bool = False, hold_distortion: bool = False,
                              free_principal_point: bool = False):
    """Bundle-adjustment options of the final robust adjustments (``refine_model``,
    ``adjust_with_localised``): a Cauchy loss of ``REFINE_LOSS_SCALE_PX``; the focal length
    and distortion held with ``hold_lens``, the distortion alone with ``hold_distortion``;
    the principal point held unless ``free_principal_point`` (and not ``hold_lens``)."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.solver_options.num_threads = threads
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = REFINE_LOSS_SCALE_PX
    options.refine_focal_length = not hold_lens
    options.refine_extra_params = not (hold_lens or hold_distortion)
    options.refine_principal_point = free_principal_point and not hold_lens
    return options


def refine_model(rec, clip_names: list[str] | None = None, hold_path: bool = False,
                 hold_lens: bool = False, threads: int = 1, hold_distortion: bool = False,
                 free_principal_point: bool = False) -> dict:
    """``rec`` bundle-adjusted once more (a new Reconstruction; lens, poses and points)
    with a Cauchy loss of ``REFINE_LOSS_SCALE_PX`` on the reprojection errors. Why: the
    mappers' models are not at the robust optimum of their own tracks; on the 4-s forward
    flight's keyframe map this took the focal length from 344 to 398 px (true 426.7) and the
    rotation error from 0.036° to 0.018° a map step (README "A final robust adjustment").
    ``hold_path``: for a model whose translation is not observable (a pan), each centre is
    also drawn towards the constant-velocity line through its centres
    (``path_line_priors``, pycolmap's pose-prior bundle adjuster). In a pan the mapper's
    path is noise (on the 4-s 60°/s pan 11.7 % ATE, bent up to 34 % of its length off a
    line), and bundle adjustment pays for it with the rotations and the lens (455.5 px
    and k1 0.034 against the true 426.7 px and 0); held to the line fitted to that same
    path, the same tracks gave 0.018° per map step instead of 0.146°, and 426.7 px. A
    drone's drift over a few seconds is close to a line; where it is not, the row still
    says its translation was not measured. Where the priors cannot be set or are not
    applied (COLMAP could not align the model to them), the plain robust adjustment is
    done instead and ``why`` says so. ``hold_lens``: focal length and distortion stay as
    they are (a model the fixed-intrinsics fallback mapped: freeing them would undo it);
    ``hold_distortion``: the distortion alone stays (a model mapped with it held);
    ``free_principal_point``: the principal point is adjusted too (``frees_principal_point``).
    Returns ``model``, ``held`` (the path prior was applied) and, with ``hold_path``, the
    line's ``line_length`` and ``path_off_line``."""
    import pycolmap

    options = robust_adjustment_options(threads, hold_lens=hold_lens, hold_distortion=hold_distortion,
                                        free_principal_point=free_principal_point)
    info: dict = {}
    if hold_path:
        images = [image for image in rec.images.values() if image.has_pose]
        priors, info = path_line_priors(images, clip_names)
        if priors is not None:
            held = pycolmap.Reconstruction(rec)
            config = pycolmap.BundleAdjustmentConfig()
            for image in images:
                config.add_image(image.image_id)
            adjuster = pycolmap.create_pose_prior_bundle_adjuster(
                options, pycolmap.PosePriorBundleAdjustmentOptions(), config, priors, held)
            if adjuster.solve().num_residuals > rec.compute_num_observations() * 2:
                return {**info, "model": _filtered(held), "held": True}
            info["why"] = "the priors were not applied (COLMAP could not align the model to them)"
    refined = pycolmap.Reconstruction(rec)
    pycolmap.bundle_adjustment(refined, options)
    return {**info, "model": _filtered(refined), "held": False}


REFINE_FILTER_MAX_ERROR_PX = 4.0
"""After the refinement, observations reprojecting further than this are dropped, as
COLMAP's mappers do after each adjustment (their ``filter_max_reproj_error``)."""


def _filtered(rec):
    """``rec`` with fresh reprojection errors (the pose-prior adjuster leaves them stale)
    and without the observations an adjustment left behind a camera or more than
    ``REFINE_FILTER_MAX_ERROR_PX`` off: on a 3-s pan held to its line 2 of 896 points went
    behind a camera, which made the mean reprojection error 3e151 px."""
    import pycolmap

    rec.update_point_3d_errors()
    manager = pycolmap.ObservationManager(rec)
    manager.filter_observations_with_negative_depth()
    manager.filter_points3D_with_large_reprojection_error(REFINE_FILTER_MAX_ERROR_PX, set(rec.point3D_ids()))
    rec.update_point_3d_errors()
    return rec


def freed_focal(rec) -> float:
    """The focal length bundle adjustment gives a model mapped with its lens held
    (``fixed_intrinsics``) once the focal length is freed (distortion and principal
    point stay held; ``rec`` is not changed). On the Middlebury temple ring
    (bench/sfm_real.py: a 24° lens, 2.4× the width) the prior held at 0.7× the width
    passed every other check at 0.64 px; freed, it went from 336 to 833 px."""
    import pycolmap

    freed = pycolmap.Reconstruction(rec)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = True
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    pycolmap.bundle_adjustment(freed, options)
    return float(next(iter(freed.cameras.values())).mean_focal_length())


def principal_point_offset(summary: dict) -> float:
    """How far the summary's ``principal_point`` is from the image's centre, as the larger
    of its shares of the width and the height (0 without one)."""
    if "principal_point" not in summary:
        return 0.0
    cx, cy = summary["principal_point"]
    return max(abs(cx / summary["width"] - 0.5), abs(cy / summary["height"] - 0.5))


def suspect_reasons(summary: dict) -> list[str]:
    reasons = []
    if summary.get("camera_model") in ("SIMPLE_RADIAL", "RADIAL") and len(summary["camera_params"]) > 3:
        k1 = summary["camera_params"][3]
        if abs(k1) > MAX_ABS_K1:
            reasons.append(f"radial distortion k1={k1:.2f} beyond ±{MAX_ABS_K1}")
    offset = principal_point_offset(summary)
    if not offset <= MAX_PRINCIPAL_POINT_OFFSET:  # NaN too
        reasons.append(f"principal point {offset:.3f} of the image off its centre > {MAX_PRINCIPAL_POINT_OFFSET}")
    ratio = summary["focal_px"] / max(summary["width"], summary["height"])
    low, high = FOCAL_RANGE
    if not low <= ratio <= high:
        reasons.append(f"focal {ratio:.2f}× image size outside [{low}, {high}]")
    if summary["reproj_error"] > MAX_REPROJ_ERROR_PX:
        reasons.append(f"mean reprojection error {summary['reproj_error']:.2f} px > {MAX_REPROJ_ERROR_PX}")
    if summary["track_length"] < MIN_TRACK_LENGTH:
        reasons.append(f"mean track length {summary['track_length']:.1f} < {MIN_TRACK_LENGTH}")
    seen = summary.get("observations_per_frame")
    if seen is not None and seen < MIN_OBSERVATIONS_PER_FRAME:
        reasons.append(f"{seen:.1f} 3-D points seen per frame < {MIN_OBSERVATIONS_PER_FRAME:g}")
    freed = summary.get("held_focal_freed_px")
    if freed is not None and freed > 0:
        held, side = summary["focal_px"], max(summary["width"], summary["height"])
        if (max(freed / held, held / freed) > HELD_FOCAL_CONTRADICTED
                and FOCAL_RANGE[0] <= freed / side <= FOCAL_RANGE[1]):
            reasons.append(f"the held focal length {held:.0f} px is contradicted: freed, bundle adjustment "
                           f"takes it to {freed:.0f} px")
    disagreement = (summary.get("rotation_disagreement") or {}).get("median_deg")
    if disagreement is not None and disagreement > consistency.MAX_ROTATION_DISAGREEMENT_DEG:
        reasons.append(f"rotations disagree with the frames' two-view geometry by {disagreement:.2f}° "
                       f"(median over neighbouring pairs) > {consistency.MAX_ROTATION_DISAGREEMENT_DEG}°")
    revisit = (summary.get("revisit_disagreement") or {}).get("median_deg")
    if revisit is not None and revisit > consistency.MAX_REVISIT_DISAGREEMENT_DEG:
        reasons.append(f"rotations disagree with the views seen again after a turn by {revisit:.2f}° "
                       f"(median over {summary['revisit_disagreement']['pairs']} pairs) > "
                       f"{consistency.MAX_REVISIT_DISAGREEMENT_DEG}°")
    return reasons


def reconstruct_images(image_dir: Path, work: Path, preset: Preset, threads: int = 1,
                       timeout_s: float = 1800.0, image_names: list[str] | None = None,
                       step: float = 1, clip_names: list[str] | None = None) -> dict:
    """Run COLMAP on a folder of images in a child process (``run_colmap``: ``clip_names``
    are localised in the map); raises TimeoutError."""
    work.mkdir(parents=True, exist_ok=True)
    spec = work / "spec.json"
    out = work / "result.json"
    out.unlink(missing_ok=True)
    spec.write_text(json.dumps({"image_dir": str(image_dir), "work": str(work), "preset": asdict(preset),
                                "threads": threads, "image_names": image_names, "step": step,
                                "clip_names": clip_names, "out": str(out)}))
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
    # A preset (or a suspect threshold) is code: editing one must re-run the clips it made.
    # The prefix moves with what the outputs hold (12: trajectory.parquet's pose_source).
    code_version = "12-" + sha256_json({"presets": {k: asdict(v) for k, v in PRESETS.items()},
                                       # every frame localised in the map (issue 21)
                                       "localise": [LOCALISE_NEIGHBOURS, LOCALISE_RATIO, LOCALISE_MAX_ERROR_PX,
                                                    LOCALISE_MIN_INLIERS, LOCALISE_MIN_INLIER_RATIO,
                                                    MAX_INTERPOLATED_RUN],
                                       # ... first by optical flow from the map frames' keypoints
                                       "flow": [FLOW_WINDOW_PX, FLOW_LEVELS, FLOW_MAX_FB_PX, FLOW_MAX_DISAGREEMENT_PX,
                                                FLOW_ITERATIONS, FLOW_EPSILON, FLOW_MAX_VIEW_CHANGE],
                                       # the principal point adjusted in maps of still photographs
                                       "principal_point": [PRINCIPAL_POINT_MIN_VIEW_CHANGE, MAX_PRINCIPAL_POINT_OFFSET],
                                       "relaxed": RELAXED, "overlap": asdict(OVERLAP_BOUNDS),
                                       "tracking": [TRACK_HEIGHT, TRACK_FOCAL_FACTOR],
                                       "focal": [FOCAL_SWEEP, FOCAL_SHARPNESS, FOCAL_MIN_PAIRS],
                                       # what counts as suspect decides which rung a row holds
                                       "suspect": [MAX_ABS_K1, FOCAL_RANGE, HELD_FOCAL_CONTRADICTED,
                                                   MAX_REPROJ_ERROR_PX, MIN_TRACK_LENGTH,
                                                   MIN_OBSERVATIONS_PER_FRAME, CROSS_CHECK_MIN_REGISTERED,
                                                   consistency.MAX_ROTATION_DISAGREEMENT_DEG,
                                                   consistency.MIN_SHARED_POINTS,
                                                   consistency.MAX_REVISIT_DISAGREEMENT_DEG,
                                                   consistency.REVISIT_AWAY_DEG, consistency.REVISIT_BACK_DEG,
                                                   consistency.MAX_REVISIT_PAIRS],
                                       # a model without structure may be rotation-only (a hover)
                                       "rotation_only": [consistency.MIN_PAIR_COVERAGE, ROTATION_AVERAGING_ROUNDS,
                                                         observability.MIN_DEROTATED_PARALLAX_DEG],
                                       # the final robust adjustment, and a pan's path held to a line
                                       "refine": [REFINE_LOSS_SCALE_PX, PATH_PRIOR_STD, REFINE_MAX_REPROJ_RATIO,
                                                  REFINE_FILTER_MAX_ERROR_PX, PATH_PRIOR_MAX_STEP_TURN_DEG],
                                       # short clips' larger frames, the doubled octave of few features
                                       "frames": [SHORT_CLIP_FRAMES, MAX_SHORT_CLIP_SCALE, FEW_FEATURES_SHARE],
                                       # the localised frames adjusted with their map
                                       "joint": [JOINT_MIN_OBSERVATIONS, JOINT_MAX_ITERATIONS]})[:12]
    Params = SfmParams
    libraries = ("pycolmap", "av", "opencv-python-headless")
    resources = {"sfm": 1}
    carry = ("video_id", "title", "video_path", "video_sha256", "width", "height", "clip_id",
             "start_s", "end_s", "duration_s")
    columns = {
        "preset": pa.string(), "pycolmap_version": pa.string(), "frames": pa.int32(),
        "reconstructed": pa.int32(), "registered": pa.int32(), "registered_fraction": pa.float64(),
        # the frames the mapper reconstructed (keyframes, stride, all), registered there, and
        # localised in its map afterwards; the share of the clip's frames interpolated
        "mapped": pa.int32(), "map_registered": pa.int32(), "localised": pa.int32(),
        "interpolated_share": pa.float64(), "localisation": pa.string(),
        "frame_gaps": pa.string(), "models": pa.int32(), "round": pa.int32(), "mapper": pa.string(),
        "points": pa.int32(), "reproj_error": pa.float64(), "track_length": pa.float64(),
        "focal_px": pa.float64(), "camera_model": pa.string(), "camera_params": pa.string(),
        "suspect_reasons": pa.string(), "cross_check": pa.string(), "timings": pa.string(),
        "model_dir": pa.string(), "trajectory_path": pa.string(), "trajectory_sha256": pa.string(),
        "tum_path": pa.string(),
        # the ladder: which rung's result this row is, and what every rung tried did
        "sfm_rung": pa.string(), "rung_attempts": pa.string(),
        "focal_prior_px": pa.float64(), "focal_estimate_px": pa.float64(),
        # consistency: 3-D points per frame, rotations against two-view geometry (quality.consistency)
        "observations_per_frame": pa.float64(), "rotation_disagreement_deg": pa.float64(),
        **observability.row_columns(),  # translation_observable and the numbers behind it
    }
    unversioned = frozenset({"timings", "model_dir", "trajectory_path", "tum_path"})

    def process(self, row: dict, params: SfmParams, ctx: Context) -> Result:
        import pyarrow.parquet as pq
        import pycolmap

        rungs = params.rungs()
        scratch = ctx.staging_dir() / "scratch" if params.keep_scratch else ctx.scratch_dir()
        started = time.perf_counter()
        ticks = np.arange(row["start_s"], row["end_s"] - 1e-6, 1.0 / params.fps)
        frames = ClipFrames(row["video_path"], ticks, scratch,
                            track=any(PRESETS[r].frames == "keyframes" for r in rungs))
        ladder = run_ladder(rungs, frames, scratch, params, started)
        if ladder.get("corrupt"):
            return fail("CorruptVideo", f"{row['clip_id']}: {ladder['corrupt']}")
        attempts, chosen = ladder["attempts"], ladder["chosen"]
        timings = {"decode_s": frames.decode_s, "decode_cpu_s": frames.decode_cpu_s,
                   "rung_cpu_s": {a["rung"]: a.pop("cpu_s") for a in attempts if "cpu_s" in a}}
        base = {"preset": params.preset, "pycolmap_version": pycolmap.__version__,
                "frames": len(frames.records), "rung_attempts": json.dumps(attempts)}
        if chosen is None:
            # no rung gave a usable model: a failed row that still says what each rung did
            tried = "; ".join(f"{a['rung']}: {a['detail']}" for a in attempts)
            if attempts and attempts[-1]["outcome"] == "timeout":
                error = ("timeout", f"{row['clip_id']}: sfm did not finish within {params.timeout_s:g} s ({tried})")
            elif attempts and all(a["outcome"] == "error" for a in attempts):
                error = ("ColmapError", f"{row['clip_id']}: {tried}")
            else:
                error = ("NoReconstruction", f"{row['clip_id']}: no rung gave a reconstruction ({tried})")
            return ok([failed({**base, "timings": json.dumps(_rounded(timings))}, *error)])
        rung, selected, result = chosen["rung"], chosen["selected"], chosen["result"]
        records = [{**r, "written": r["frame"] in set(selected)} for r in frames.records]
        localised = result.get("localised") or {}
        # measured poses: the map's frames and those localised in it; the rest interpolated
        # across short runs (MAX_INTERPOLATED_RUN), gaps otherwise
        table, gaps = trajectory_table(records, {**result["poses"], **localised}, max_run=MAX_INTERPOLATED_RUN)
        registered = int(np.sum(table["registered"].to_numpy(zero_copy_only=False)))
        interpolated = int(np.sum(table["interpolated"].to_numpy(zero_copy_only=False)))
        staging, out_dir = ctx.staging_dir(), ctx.output_dir
        pq.write_table(table, staging / "trajectory.parquet")
        has_pose = np.asarray(table["qw"].is_valid())
        arrays = {c: table[c].to_numpy(zero_copy_only=False)[has_pose] for c in ("t", "qw", "qx", "qy", "qz", "cx", "cy", "cz")}
        q_c2w = np.stack([arrays["qw"], -arrays["qx"], -arrays["qy"], -arrays["qz"]], 1)
        write_tum(staging / "trajectory.tum", arrays["t"], np.stack([arrays[c] for c in ("cx", "cy", "cz")], 1),
                  q_c2w, "camera→world; from COLMAP world→camera")
        shutil.move(result["model_dir"], staging / "model")
        timings.update(result["timings"])
        focal = result.get("focal_calibration") or {}
        payload = {**base, "sfm_rung": rung,
                   # every frame is mapped or localised: registered = frames with a measured pose
                   "reconstructed": len(records), "registered": registered,
                   "registered_fraction": round(registered / len(records), 4),
                   "mapped": len(selected), "map_registered": len(result["poses"]), "localised": len(localised),
                   "interpolated_share": round(interpolated / len(records), 4),
                   "localisation": json.dumps(result.get("localisation")),
                   "frame_gaps": json.dumps(gaps), "models": result["models"],
                   "round": result["round"], "mapper": result["mapper"], "points": result["points"],
                   "reproj_error": result["reproj_error"], "track_length": result["track_length"],
                   "focal_px": result["focal_px"], "camera_model": result["camera_model"],
                   "focal_prior_px": focal.get("prior_px"),
                   "focal_estimate_px": focal.get("estimate_px") if focal.get("used") else None,
                   "camera_params": json.dumps(result["camera_params"]),
                   "observations_per_frame": result.get("observations_per_frame"),
                   "rotation_disagreement_deg": _finite((result.get("rotation_disagreement") or {}).get("median_deg")),
                   "suspect_reasons": json.dumps(result["suspect_reasons"]),
                   "cross_check": json.dumps(result.get("cross_check")),
                   "timings": json.dumps(_rounded(timings)),
                   "model_dir": str(out_dir / "model"),
                   "trajectory_path": str(out_dir / "trajectory.parquet"),
                   "trajectory_sha256": sha256_file(staging / "trajectory.parquet"),
                   "tum_path": str(out_dir / "trajectory.tum"),
                   **observability.row_values(result.get("observability"))}
        if result["suspect_reasons"]:
            # kept for review (annotator, calibration), but not passed on as a good path
            return ok([dropped(payload, "suspect reconstruction: " + "; ".join(result["suspect_reasons"]))])
        return ok([payload])


def _finite(value):
    """A float for a row, None for NaN or missing (no pair to compare: unknown)."""
    return None if value is None or not math.isfinite(value) else float(value)


def _rounded(value):
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return round(value, 3) if isinstance(value, float) else value


def run_ladder(rungs: list[str], frames: ClipFrames, scratch: Path, params: SfmParams,
               started: float) -> dict:
    """Try ``rungs`` in turn on the clip's frames until one gives a model that registers
    ``min_registered`` of its frames and is not suspect. Returns ``attempts`` (one per rung
    tried: ``rung``, ``outcome`` ok / suspect / failed / error / timeout, ``detail``,
    frame counts, focal calibration, ``cpu_s``) and ``chosen``: that rung's result or, when
    none was sound, the suspect one registering the largest share of its frames (kept for
    review as a dropped row), else None. ``corrupt``: the video could not be decoded.
    The clip's ``timeout_s`` is shared: each rung gets what the ones before left. A rung
    that runs out of time ends the ladder with nothing chosen (a ``timeout`` failure, not
    an earlier rung's suspect result): the time limit decides whether a row is computed,
    never which result it holds, so it stays out of the item key."""
    attempts, candidates = [], []
    for rung in rungs:
        preset = PRESETS[rung].for_clip(len(frames.ticks))
        attempt = {"rung": rung}
        attempts.append(attempt)
        try:
            image_dir = frames.images(preset.max_height)
            # the features follow the pixels the frames have (a short clip's, Preset.for_clip)
            preset = PRESETS[rung].for_clip(len(frames.ticks), frames.frame_height(preset.max_height))
        except CorruptVideo as exc:
            return {"corrupt": str(exc), "attempts": attempts, "chosen": None}
        selected = frames.select(preset)
        attempt["mapped"] = len(selected)
        remaining = params.timeout_s - (time.perf_counter() - started)
        if len(selected) < 3:
            attempt.update(outcome="failed", detail=f"only {len(selected)} frames decoded")
            break  # every rung sees the same frames
        if remaining <= 0:
            attempt.update(outcome="timeout", detail="no time left")
            return {"attempts": attempts, "chosen": None}
        cpu0 = _children_cpu_s()
        names = [frames.records[k]["name"] for k in selected]
        try:
            result = reconstruct_images(image_dir, scratch / f"colmap-{rung}", preset, params.threads,
                                        remaining, names, len(frames.records) / len(selected),
                                        clip_names=[r["name"] for r in frames.records])
        except TimeoutError as exc:
            attempt.update(outcome="timeout", detail=str(exc), cpu_s=_children_cpu_s() - cpu0)
            return {"attempts": attempts, "chosen": None}  # the clip's time is spent
        except RuntimeError as exc:
            attempt.update(outcome="error", detail=str(exc), cpu_s=_children_cpu_s() - cpu0)
            continue
        attempt["cpu_s"] = _children_cpu_s() - cpu0
        registered = len(result.get("poses", {}))  # in the map: decides whether the rung failed
        localised = len(result.get("localised") or {})
        # reconstructed: every frame SfM was asked to pose, mapped or localised in the map
        attempt.update(mapped=len(selected), reconstructed=len(frames.records), map_registered=registered,
                       localised=localised, registered=registered + localised,
                       mapper=result["mapper"], matcher=result.get("matcher"),
                       focal_calibration=result.get("focal_calibration"))
        if result.get("fixed_intrinsics"):
            attempt["fixed_intrinsics"] = result["fixed_intrinsics"]
        if (result.get("revisits") or {}).get("pairs"):  # a turn came round: matched, mapped again
            attempt["revisits"] = result["revisits"]
        if result.get("rotation_only"):  # suspect only for its structure: was it rotation-only?
            attempt["rotation_only"] = result["rotation_only"]
        if result.get("refinement"):  # the final robust adjustment (and the pan's line)
            attempt["refinement"] = result["refinement"]
        # a short clip's size and features (Preset.for_clip), and the height the frames have
        attempt["sift"] = {**(result.get("sift") or {}), "frame_height": frames.frame_height(preset.max_height)}
        if result.get("upsampled"):  # too few features: the doubled image's
            attempt["upsampled"] = result["upsampled"]
        if result.get("joint_adjustment"):  # the localised frames adjusted with the map
            attempt["joint_adjustment"] = result["joint_adjustment"]
        if not result["models"] or registered / len(selected) < params.min_registered:
            what = "no model" if not result["models"] else f"only {registered} of {len(selected)} frames registered"
            attempt.update(outcome="failed", detail=f"{what} after {result['round']} round(s) ({result['mapper']})")
            continue
        candidate = {"rung": rung, "selected": selected, "result": result}
        if result["suspect_reasons"]:
            attempt.update(outcome="suspect", detail="; ".join(result["suspect_reasons"]))
            candidates.append(candidate)
            continue
        attempt.update(outcome="ok", detail=f"{registered} of {len(selected)} frames registered")
        return {"attempts": attempts, "chosen": candidate}
    best = max(candidates, key=lambda c: len(c["result"]["poses"]) / len(c["selected"]), default=None)
    return {"attempts": attempts, "chosen": best}


def _children_cpu_s() -> float:
    """CPU seconds of this process's finished children (the COLMAP child processes)."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def trajectory_table(records: list[dict], poses: dict, step: int | None = None,
                     max_run: int | None = None) -> tuple[pa.Table, list]:
    """One row per 15-fps frame. A frame with a pose in ``poses`` (reconstructed in the map
    or localised in it) is ``registered``, its ``pose_source`` the pose's ``source`` (flow,
    sift, rotation: how it was localised) or ``map``. Any other frame is interpolated between its
    registered neighbours when, given ``max_run``, at most that many frames without a pose
    lie between them (every frame was tried: a short run is a frame SfM could not measure,
    e.g. a black one); without ``max_run``, when no reconstructed frame (``written``) between
    them failed to register (the others were never tried) and, given ``step``, they are at
    most that far apart. Anything else is a gap."""
    known = [(r, poses[r["name"]]) for r in records if r["name"] in poses]
    t_known = np.array([r["t"] for r, _ in known])
    centers, q_c2w = camera_from_colmap(np.array([p["qvec"] for _, p in known]),
                                        np.array([p["tvec"] for _, p in known]))
    index_known = np.array([r["frame"] for r, _ in known])
    index_written = np.array([r["frame"] for r in records if r["written"]])
    rows, gaps, gap_start = [], [], None
    for r in records:
        pos = np.searchsorted(index_known, r["frame"])
        exact = pos < len(index_known) and index_known[pos] == r["frame"]
        inside = False
        if 0 < pos < len(index_known):
            before, after = index_known[pos - 1], index_known[pos]
            # reconstructed frames strictly between the two: any of them is unregistered
            between = np.searchsorted(index_written, after) - np.searchsorted(index_written, before, side="right")
            if max_run is not None:
                inside = after - before - 1 <= max_run
            else:
                inside = between == 0 and (step is None or after - before <= step)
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
                         "tx": tvec[0], "ty": tvec[1], "tz": tvec[2], "cx": c[0], "cy": c[1], "cz": c[2],
                         "pose_source": known[pos][1].get("source", "map") if exact else None})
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
                        spec["threads"], spec.get("image_names"), spec.get("step", 1),
                        spec.get("clip_names"))
    tmp = Path(spec["out"] + ".tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, spec["out"])
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1]))
