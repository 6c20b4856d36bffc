import json

import numpy as np
import pytest

from poses.video import CorruptVideo
from stages.shot_split import Shots, clip_bounds, detect_shots
from tests.conftest import shared


def test_finds_the_hard_cuts_of_testvideo_and_none_at_its_fades():
    expected = json.loads(shared("shots", "expected_cuts.json").read_text())["testvideo.mp4"]
    shots = detect_shots(str(shared("shots", "testvideo.mp4")))
    cut_frames = [int(np.searchsorted(shots.pts_s, c - 1e-6)) for c in shots.cuts_s]
    assert len(cut_frames) == len(expected["hard_cuts_frames"]), cut_frames  # no cut at the fades
    for found, want in zip(cut_frames, expected["hard_cuts_frames"]):
        assert abs(found - want) <= 1
    for found, want in zip(shots.cuts_s, expected["hard_cuts_seconds"]):
        assert abs(found - want) <= 1 / expected["fps"] + 1e-3
    assert len(shots.pts_s) == expected["frames"]


def test_variable_frame_rate_cuts_compare_in_seconds():
    expected = json.loads(shared("shots", "expected_cuts.json").read_text())["goldeneye-vfr-drop3.mp4"]
    shots = detect_shots(str(shared("shots", "goldeneye-vfr-drop3.mp4")))
    assert len(shots.pts_s) == expected["decoded_frames"]
    assert len(shots.cuts_s) == len(expected["hard_cuts_seconds"])
    for found, want in zip(shots.cuts_s, expected["hard_cuts_seconds"]):
        assert abs(found - want) <= 1 / expected["nominal_fps"] + 1e-3
    cut_index = [int(np.searchsorted(shots.pts_s, c - 1e-6)) for c in shots.cuts_s]
    assert cut_index == expected["hard_cuts_decoded_frame_index"]


def test_clip_bounds_drop_short_shots_and_split_long_ones_in_seconds():
    fps = 10.0
    pts = np.arange(0, 25.0, 1 / fps)  # 25 s of frames
    shots = Shots(cuts_s=[0.5, 3.0], pts_s=pts, end_s=25.0, fps=fps)
    clips = list(clip_bounds(shots, min_clip_s=1.0, max_clip_s=10.0))
    kept = [(round(s, 3), round(e, 3)) for _, _, _, _, s, e, keep in clips if keep]
    dropped = [(round(s, 3), round(e, 3)) for _, _, _, _, s, e, keep in clips if not keep]
    assert dropped == [(0.0, 0.5)]
    assert kept[0] == (0.5, 3.0)
    long_parts = kept[1:]  # 22 s → three parts of ≈7.3 s, each ≤ 10 s, covering it exactly
    assert len(long_parts) == 3
    assert long_parts[0][0] == 3.0 and long_parts[-1][1] == 25.0
    assert all(e - s <= 10.0 for s, e in long_parts)
    assert all(a[1] == b[0] for a, b in zip(long_parts, long_parts[1:]))


def test_a_shot_of_exactly_ten_seconds_plus_a_frame_is_split():
    fps = 30.0
    pts = np.arange(301) / fps
    shots = Shots(cuts_s=[], pts_s=pts, end_s=301 / fps, fps=fps)
    parts = [c for c in clip_bounds(shots, 1.0, 10.0) if c[-1]]
    assert len(parts) == 2 and all(e - s <= 10.0 for *_, s, e, _ in parts)


def test_corrupt_video_raises_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    with pytest.raises(CorruptVideo) as info:
        detect_shots(str(bad))
    assert str(bad) in str(info.value) and "cannot be decoded" in str(info.value)
