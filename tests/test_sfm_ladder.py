"""The sfm stage's frame choice and escalation: decoding at the size SfM uses, keyframes by
overlap, the focal-length sweep, the ladder of rungs, and its place in the item key."""
import json

import cv2
import numpy as np
import pytest

from pipeline.config import RunConfig, build_params
from pipeline.runner import Pipeline
from poses.video import frame_to_array, iter_frames_at
from stages import default_stages
from stages.sfm import (OVERLAP_BOUNDS, PRESETS, SfmParams, focal_from_fundamentals,
                        select_keyframes, trajectory_table)
from tests.conftest import shared


# -- decoding ----------------------------------------------------------------------------
def test_decoding_at_sfm_size_matches_full_decode_then_resize():
    video = shared("real_drone", "shaky_hills.mp4")  # 1280x720 H.264 with B-frames, 29.97 fps
    ticks = np.arange(0.0, 4.0, 1 / 15)
    full = [(t, frame.to_ndarray(format="bgr24"), frame_to_array(frame, 360))
            for _, t, frame, _ in iter_frames_at(video, ticks, hold_last=False)]
    assert len(full) == len(ticks)
    for _, image, scaled in full:
        reference = cv2.resize(image, (640, 360), interpolation=cv2.INTER_AREA)
        assert scaled.shape == reference.shape == (360, 640, 3)
        diff = np.abs(scaled.astype(int) - reference.astype(int))
        # one swscale call (YUV scaled, then converted) against RGB first, then resized:
        # the same picture up to rounding and chroma siting
        assert diff.mean() < 1.5 and np.percentile(diff, 99.9) <= 8, (diff.mean(), np.percentile(diff, 99.9))
    # skipping the frames no tick needs gives exactly the frames of the full decode
    skipped = [(t, frame_to_array(frame, 360))
               for _, t, frame, _ in iter_frames_at(video, ticks, hold_last=False, skip_unneeded=True)]
    assert [t for t, _ in skipped] == [t for t, _, _ in full]
    assert all(np.array_equal(a, b) for (_, a), (_, _, b) in zip(skipped, full))


# -- keyframes -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stress_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("stress")


def grey_ticks(video, seconds):
    ticks = np.arange(0.0, seconds - 1e-6, 1 / 15)
    return [frame_to_array(frame, 360, "gray") for _, _, frame, _ in iter_frames_at(video, ticks, hold_last=False)]


def test_keyframes_follow_overlap_more_on_a_fast_pan_than_on_a_slow_forward_flight(stress_dir):
    from sim.stress import render_stress_clip

    kept = {}
    for kind in ("pan120", "forward5"):
        clip = render_stress_clip(kind, stress_dir, seconds=5.0, fps=15, size=(180, 320))
        frames = grey_ticks(clip.video, clip.seconds)
        keys, overlaps = select_keyframes(frames)
        assert keys[0] == 0 and keys[-1] == len(frames) - 1 and keys == sorted(set(keys))
        assert len(overlaps) == len(keys) - 1
        for o in overlaps:  # every pair kept further apart than one step is within bounds
            if o["gap"] > 1:
                assert o["survival"] >= OVERLAP_BOUNDS.min_survival and o["flow"] <= OVERLAP_BOUNDS.max_flow, o
                assert o["rotation_deg"] <= OVERLAP_BOUNDS.max_rotation_deg, o
        kept[kind] = len(keys) / len(frames)
    stride = 1 / PRESETS["fast"].step_for(75)  # what fast's fixed stride keeps of these 75 frames
    # 120°/s is 8° per 15-fps step: nearly every frame; 5 m/s ahead: the gap bound decides
    assert kept["pan120"] > 0.9 and kept["forward5"] < 0.25 < stride, (kept, stride)


def test_trajectory_table_interpolates_across_uneven_keyframe_gaps():
    records = [{"frame": k, "t": k / 15, "video_frame": k, "name": f"{k:05d}.jpg",
                "written": k in (0, 1, 5, 6, 11, 12)} for k in range(13)]
    # keyframes 0 1 5 6 11 12; 6 did not register: 7..10 (and 6) are a gap, 2..4 interpolated
    poses = {f"{k:05d}.jpg": {"qvec": [1, 0, 0, 0], "tvec": [-float(k), 0, 0]} for k in (0, 1, 5, 11, 12)}
    table, gaps = trajectory_table(records, poses)
    rows = table.to_pylist()
    assert [r["interpolated"] for r in rows] == [k in (2, 3, 4) for k in range(13)]
    assert rows[3]["cx"] == pytest.approx(3.0)
    assert gaps == [[6, 11]]


# -- focal length ------------------------------------------------------------------------
def fundamental(K, R, t):
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ tx @ R @ Kinv
    return F / np.linalg.norm(F)


def test_focal_sweep_finds_the_focal_length_where_the_motion_shows_it_and_abstains_elsewhere():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    width, height, focal = 640, 360, 213.0  # an FPV lens, far from the 0.7 × width prior
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    general = [fundamental(K, Rotation.from_rotvec(rng.normal(0, 0.15, 3)).as_matrix(), rng.normal(0, 1, 3))
               for _ in range(30)]
    found = focal_from_fundamentals(general, width, height)
    assert found["sharp"] and found["estimate_px"] == pytest.approx(focal, rel=0.06), found
    # straight ahead without turning: every focal length explains the pairs
    forward = [fundamental(K, np.eye(3), np.array([0.01, 0.0, 1.0]) + rng.normal(0, 0.01, 3)) for _ in range(30)]
    assert not focal_from_fundamentals(forward, width, height)["sharp"]
    assert focal_from_fundamentals(general[:5], width, height)["estimate_px"] is None  # too few pairs


# -- the ladder ----------------------------------------------------------------------------
def test_ladder_and_preset_are_in_the_item_key_threads_are_not(tmp_path):
    def key(**sfm):
        pipe = Pipeline(default_stages(), RunConfig(workdir=str(tmp_path / "w"), stages={"sfm": sfm}))
        return pipe.keyer(pipe.by_name["sfm"]).key("0" * 64)

    default = key()
    assert key(threads=4, timeout_s=60.0) == default
    assert key(ladder=["keyframes", "fast", "dense", "paper"]) == default
    others = {key(ladder=["fast", "paper"]), key(ladder=["keyframes", "paper"]), key(preset="fast"),
              key(preset="paper")}
    assert len(others) == 4 and default not in others
    with pytest.raises(ValueError, match="ladder"):
        build_params(SfmParams, {"ladder": []}, "sfm")
    with pytest.raises(ValueError, match="ladder"):
        build_params(SfmParams, {"ladder": ["fast", "slow"]}, "sfm")


def test_a_short_clip_shares_a_5_s_clips_pixels_and_its_features_follow_them():
    """``Preset.for_clip``: a clip of n < 75 frames may map frames √(75/n) (at most √3)
    times as tall, so frames × pixels stay those of a 5-s clip, and its feature cap
    follows the pixels the frames have: a source no taller than 360 rows keeps 384 (more
    features on the same pixels gave wrong FPV-roll models). 5 s and longer (the 1080p
    cost target's clips) and the rungs kept as they are (``fast``, ``paper``) do not change."""
    from stages.sfm import MAX_SHORT_CLIP_SCALE, SHORT_CLIP_FRAMES

    keyframes = PRESETS["keyframes"]
    for n in (SHORT_CLIP_FRAMES, 150):
        assert keyframes.for_clip(n) == keyframes and keyframes.for_clip(n, 1080) == keyframes
    for name in ("fast", "paper"):
        assert PRESETS[name].for_clip(20, 1080) == PRESETS[name]
    for n in (60, 45, 30, 25):
        tall = keyframes.for_clip(n, 1080)  # a 1080p source: frames as tall as the budget allows
        assert n * tall.max_height ** 2 == pytest.approx(SHORT_CLIP_FRAMES * keyframes.max_height ** 2, rel=0.01)
        assert tall.max_height % 2 == 0
        assert n * tall.max_num_features == pytest.approx(SHORT_CLIP_FRAMES * keyframes.max_num_features, rel=0.01)
        low = keyframes.for_clip(n, 360)  # a 360-row source: same pixels, same features
        assert low.max_height == tall.max_height and low.max_num_features == keyframes.max_num_features
    between = keyframes.for_clip(25, 480)  # features per pixel as at 360 rows
    assert between.max_num_features == round(keyframes.max_num_features * (480 / 360) ** 2)
    assert keyframes.for_clip(10, 1080) == keyframes.for_clip(25, 1080)  # at most 3× the pixels
    assert PRESETS["dense"].for_clip(25, 1080).max_num_features == pytest.approx(
        MAX_SHORT_CLIP_SCALE * PRESETS["dense"].max_num_features, rel=0.01)


def test_frames_with_few_features_are_extracted_again_from_the_doubled_image(tmp_path):
    """``upsample_few_features``: the real TUM office frames give fewer SIFT features at
    the first octave than a cap of 4096 asks for, so they are extracted once more from the
    doubled image (COLMAP's default first octave), which finds more; the model is still
    the 17 frames, sound. With the default cap (384) they reach it and nothing is redone."""
    import dataclasses

    from stages.sfm import FEW_FEATURES_SHARE, reconstruct_images
    from tests.conftest import shared

    folder = shared("sfm", "tum_fr3_office_superglue_frames", "rgb")
    rich = dataclasses.replace(PRESETS["keyframes"], max_num_features=4096, max_height=480, calibrate_focal=False)
    result = reconstruct_images(folder, tmp_path / "rich", rich, threads=1, timeout_s=600)
    up = result["upsampled"]
    print(up, result["sift"], result["mapper"], result["suspect_reasons"])
    assert up["features_before"] < FEW_FEATURES_SHARE * 4096 and up["features_after"] > up["features_before"]
    assert result["sift"]["first_octave"] == -1
    assert result["registered"] == 17 and result["suspect_reasons"] == []
    plain = reconstruct_images(folder, tmp_path / "plain", dataclasses.replace(rich, max_num_features=384),
                               threads=1, timeout_s=600)
    assert plain["upsampled"] is None and plain["sift"]["first_octave"] == 0


def test_a_pan_goes_up_the_ladder_until_a_rung_is_ok_and_the_ok_rung_is_right(tmp_path):
    from sim.stress import render_stress_clip
    from sim.video import accuracy_against

    # 120°/s for 8 s: fast's stride of 4 makes 32° steps of a 74° lens; keyframes by overlap
    # keep every 8° step. Which rung takes the clip is the mapper's floats: before revisits
    # were matched, fast's model came out suspect here (4 points per frame, rotations 3° off
    # the two-view geometry) and ok on another CPU (a fresh-clone CI run); with them it is
    # ok here, 0.05° off. What holds everywhere is the ladder's contract: every rung before
    # the last tried was not ok, the row names the rung that was, and an ok row's rotations
    # agree with the rendered truth. 270×480: at 180×320 the keyframes model held only 7
    # points per frame (suspect, rightly: one step 18° off)
    clip = render_stress_clip("pan120", tmp_path / "clips", seconds=8.0, fps=15, size=(270, 480))
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(clip.video)], workers=1,
                       stages={"sfm": {"threads": 1, "ladder": ["fast", "keyframes"]}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(until="sfm", progress=False, log=lambda *a: None)
    [row] = pipe.current_view("sfm").to_pylist()
    attempts = json.loads(row["rung_attempts"])
    rungs = [a["rung"] for a in attempts]
    assert rungs in (["fast"], ["fast", "keyframes"]), attempts
    assert all(a["outcome"] in ("failed", "suspect") for a in attempts[:-1]), attempts
    assert all(a["detail"] for a in attempts), attempts  # each attempt says why it stopped
    assert set(json.loads(row["timings"])["rung_cpu_s"]) == set(rungs)
    if attempts[-1]["outcome"] != "ok":
        # keyframes' model of this pan can come out suspect too (mapper and render floats vary
        # between runs): then it is flagged, never ok
        assert rungs == ["fast", "keyframes"] and row["status"] != "ok", row
        return
    assert row["status"] == "ok" and row["sfm_rung"] == rungs[-1] and row["preset"] == "ladder"
    assert row["reconstructed"] == attempts[-1]["reconstructed"] > 100
    # Once (a fresh-clone suite, before revisits were matched) keyframes' model of this pan
    # came out ok and 12.7° off, its neighbouring pairs all agreeing: the next test
    rot_err = accuracy_against(row["trajectory_path"], clip.truth())["rot_err_deg"]
    assert rot_err < 1.5


def sequential_database(images, db, window: int):
    """A COLMAP database of ``images`` as the keyframes rung makes one (its SIFT, sequential
    matching ``window`` deep, one thread, seeded): (db, matching, verification options)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads, extraction.sift.max_num_features = 1, PRESETS["keyframes"].max_num_features
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching, verification = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    matching.num_threads, verification.ransac.random_seed = 1, 0
    pycolmap.match_sequential(db, matching_options=matching, verification_options=verification,
                              pairing_options=pycolmap.SequentialPairingOptions(overlap=window),
                              device=pycolmap.Device.cpu)
    return db, matching, verification


def test_a_pan_mapped_through_a_lens_too_long_passes_its_neighbours_but_not_its_revisits(tmp_path):
    """The wrong `ok` model this file used to xfail on: a pan whose focal length came out a
    few per cent long turns too little at every step, every neighbouring pair agrees (read
    through the same lens), and 960° later it is degrees off. The views the pan brings back,
    matched, say so. (The stage maps again with those matches, which pins the focal length:
    the ladder test above.)"""
    import pycolmap
    from scipy.spatial.transform import Rotation

    from quality.consistency import MAX_REVISIT_DISAGREEMENT_DEG, MIN_SHARED_POINTS, revisit_pairs
    from quality.observability import reconstruction_arrays
    from sim.stress import render_stress_clip
    from stages.sfm import (_set_camera, match_revisits, model_camera, summarise, suspect_reasons,
                            verified_pair_bearings)

    clip = render_stress_clip("pan120", tmp_path / "clips", seconds=8.0, fps=15, size=(270, 480))
    images = tmp_path / "images"
    images.mkdir()
    for k, frame in enumerate(grey_ticks(clip.video, clip.seconds)):
        cv2.imwrite(str(images / f"{k:05d}.jpg"), frame)
    window = 20
    db, matching, verification = sequential_database(images, tmp_path / "database.db", window)
    _set_camera(db, 1.02 * clip.intrinsics.focal_px)
    options = pycolmap.GlobalPipelineOptions()
    options.num_threads = options.mapper.num_threads = 1
    options.random_seed = options.mapper.random_seed = 0
    options.mapper.bundle_adjustment.refine_focal_length = False
    (tmp_path / "sparse").mkdir()
    models = pycolmap.global_mapping(db, images, tmp_path / "sparse", options=options)
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() >= 110

    before = summarise(rec, db, window)
    names = sorted(before["poses"])
    model = Rotation.from_quat([np.roll(before["poses"][n]["qvec"], -1) for n in names])  # world→camera
    truth = Rotation.from_quat([np.roll(clip.poses.quats[int(n[:5])], -1) for n in names])  # camera→world
    world = [model[k].inv() * truth[k].inv() for k in range(len(names))]  # truth's world → the model's
    relative = [world[0].inv() * w for w in world]
    off = np.degrees([r.magnitude() for r in relative])
    assert off.max() > 3  # wrong by the end of the pan (here 14.5°)
    assert before["rotation_disagreement"]["median_deg"] < 1.6  # and its neighbours agree (here 0.16°)
    assert before["revisit_disagreement"]["pairs"] == 0  # sequential matching paired no revisit
    assert not any("rotations" in r for r in suspect_reasons(before))  # the defect: nothing said so

    revisits = match_revisits(db, tmp_path, rec, window, matching, verification)
    assert revisits["verified"] > 50, revisits
    after = summarise(rec, db, window)
    # What the check reads from the frames is the model's true error between each revisit
    # pair's two frames (the mapper's floats decide how large that error is on a CPU; here
    # a median 2.5°, the same model drifting 2–3° a turn; sound models ≤ 0.8°), to within
    # the pairs' own noise: 0.5°, or a quarter of a larger error (a fresh-clone run whose
    # render came out a ray tie apart read 3.15° of a true 3.90°)
    arrays = reconstruction_arrays(rec)
    verified = {pair: bearings for pair, bearings in verified_pair_bearings(
        db, model_camera(rec), arrays["names"], revisit_pairs(arrays["rotations"], window, most=None)).items()
        if len(bearings[0]) >= MIN_SHARED_POINTS}  # the pairs the check reads (a fresh-clone run had one below)
    true_error = np.median([np.degrees((world[i].inv() * world[j]).magnitude()) for i, j in verified])
    measured = after["revisit_disagreement"]
    assert measured["pairs"] == len(verified), (len(verified), measured)
    assert abs(measured["median_deg"] - true_error) < max(0.5, 0.25 * true_error), (true_error, measured)
    flagged = any("seen again after a turn" in r for r in suspect_reasons(after))
    assert flagged == (measured["median_deg"] > MAX_REVISIT_DISAGREEMENT_DEG)
    if true_error > MAX_REVISIT_DISAGREEMENT_DEG + 0.5:
        assert flagged, suspect_reasons(after)


def orbit_frames(tmp_path):
    """A rendered 3-s orbit (parallax: the focal length is observable) and every second
    15-fps frame of it as grey JPEGs in ``tmp_path/images``."""
    from sim.stress import render_stress_clip

    clip = render_stress_clip("orbit", tmp_path / "clips", seconds=3.0, fps=15, size=(270, 480))
    images = tmp_path / "images"
    images.mkdir()
    for k, frame in enumerate(grey_ticks(clip.video, clip.seconds)):
        if k % 2 == 0:
            cv2.imwrite(str(images / f"{k:05d}.jpg"), frame)
    return clip, images


def test_a_lens_held_at_the_wrong_focal_length_is_contradicted_once_freed(tmp_path):
    """The fixed-intrinsics fallback holds the lens at an estimate or the prior (0.7× the
    width, a drone's). On a 24° lens (the Middlebury temple, bench/sfm_real.py) that prior
    is 3.4× short, and the model mapped through it passed every other check. Freed, bundle
    adjustment moves the focal length back towards what the matches say: a held lens
    0.35× or 2× the true one is contradicted (``HELD_FOCAL_CONTRADICTED``), the true one
    is not. Real pycolmap on a rendered orbit (parallax: the focal length is observable)."""
    import pycolmap

    from stages.sfm import FOCAL_RANGE, HELD_FOCAL_CONTRADICTED, _set_camera, freed_focal, summarise, suspect_reasons

    clip, images = orbit_frames(tmp_path)
    db, _, _ = sequential_database(images, tmp_path / "database.db", 10)
    true_focal = clip.intrinsics.focal_px
    for factor in (0.35, 1.0, 2.5):
        _set_camera(db, factor * true_focal)
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = options.mapper.num_threads = 1
        options.random_seed = options.mapper.random_seed = 0
        options.mapper.bundle_adjustment.refine_focal_length = False
        options.mapper.bundle_adjustment.refine_extra_params = False
        (tmp_path / f"sparse-{factor}").mkdir()
        models = pycolmap.global_mapping(db, images, tmp_path / f"sparse-{factor}", options=options)
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        summary = summarise(rec)
        freed = freed_focal(rec)
        reasons = suspect_reasons({**summary, "held_focal_freed_px": freed})
        print(f"held {factor}× the true focal length: freed {freed / true_focal:.2f}×; {reasons}")
        assert summary["focal_px"] == pytest.approx(factor * true_focal)  # held
        # freed, it moves towards the truth: at least half the way, in log terms
        assert abs(np.log(freed / true_focal)) <= max(0.5 * abs(np.log(factor)), np.log(1.1))
        # and the flag is the rule applied to where it went
        moved = max(freed / summary["focal_px"], summary["focal_px"] / freed)
        inside = FOCAL_RANGE[0] <= freed / max(summary["width"], summary["height"]) <= FOCAL_RANGE[1]
        assert any("contradicted" in r for r in reasons) == (moved > HELD_FOCAL_CONTRADICTED and inside)
        if factor != 1.0:
            assert moved > HELD_FOCAL_CONTRADICTED  # both wrong lenses are caught
        else:
            assert moved < HELD_FOCAL_CONTRADICTED
        if factor < 1:
            freed_from_short = freed
    # What the stage does next with a contradicted lens (run_colmap, "distortion held"): map
    # once more from the freed focal length, free, with the distortion held at none. The
    # orbit's lens comes back, and the model is sound.
    _set_camera(db, freed_from_short)
    options = pycolmap.GlobalPipelineOptions()
    options.num_threads = options.mapper.num_threads = 1
    options.random_seed = options.mapper.random_seed = 0
    options.mapper.ba_num_iterations = PRESETS["keyframes"].global_ba_rounds
    options.mapper.bundle_adjustment.refine_extra_params = False
    (tmp_path / "sparse-freed").mkdir()
    models = pycolmap.global_mapping(db, images, tmp_path / "sparse-freed", options=options)
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    summary = summarise(rec)
    print(f"from the freed {freed_from_short / true_focal:.2f}×, distortion held: "
          f"{summary['focal_px'] / true_focal:.3f}×, {suspect_reasons(summary)}")
    assert summary["camera_params"][3] == 0.0  # held
    assert summary["focal_px"] == pytest.approx(true_focal, rel=0.1)  # 1.048× here, from 0.35× held
    assert suspect_reasons(summary) == []


def test_the_stage_maps_a_contradicted_lens_again_from_the_freed_focal_length(tmp_path, monkeypatch):
    """``run_colmap``'s branch for a lens held at a contradicted focal length, end to end in
    this process with real pycolmap. The orbit's free models are made suspect for their
    distortion (the k1 bound at 0, so any k1 is too much: on the Middlebury temple's 24°
    lens k1 came out −0.41), and the prior is 0.35× the true focal length, so the
    fixed-intrinsics fallback holds a wrong lens; freed, it points back towards the truth,
    so the stage maps once more from there with the distortion held: that model comes back
    to the lens, confirms the freed direction, is sound, and its final adjustment keeps the
    distortion held."""
    from dataclasses import replace

    from stages import sfm

    clip, images = orbit_frames(tmp_path)
    true_focal = clip.intrinsics.focal_px
    monkeypatch.setattr(sfm, "MAX_ABS_K1", 0.0)
    preset = replace(PRESETS["keyframes"], frames="all", calibrate_focal=False, path_prior=False,
                     focal_prior=0.35 * true_focal / 480)
    result = sfm.run_colmap(images, tmp_path / "work", preset, threads=1)
    fixed = result["fixed_intrinsics"]
    print(result["mapper"], round(result["focal_px"] / true_focal, 3), json.dumps(fixed))
    assert any("contradicted" in r for r in fixed["suspect_reasons"])  # the held lens
    held = fixed["distortion_held"]
    assert held["confirms_freed_focal"] and held["suspect_reasons"] == []
    assert result["mapper"].startswith("global (distortion held)") and result["suspect_reasons"] == []
    assert result["camera_params"][3] == 0.0  # held, through the final adjustment too
    assert result["focal_px"] == pytest.approx(true_focal, rel=0.1)
