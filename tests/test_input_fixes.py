"""Inputs that used to be mishandled silently: local files sharing an id, 10-s shots cut in
half, caption cues whose times cannot be right."""
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from pipeline.stage import Context
from stages import default_stages
from stages.caption_filter import CaptionFilter, CaptionFilterParams
from stages.caption_filter import CaptionParseError, parse_captions
from stages.scrape import Scrape, ScrapeParams
from stages.shot_split import Shots, clip_bounds
from tests.conftest import shared

# -- A: local video ids ----------------------------------------------------------------------

LOCAL_ID = re.compile(r"^local-[A-Za-z0-9_.-]+-[0-9a-f]{10}$")


def _outcome(result):
    """(status, payload dicts, error_class, error_message) of a ``Stage.process`` result,
    whether its rows are plain dicts beside a ``status`` or ``Row`` objects."""
    rows = [getattr(r, "payload", r) for r in result.rows]
    status = getattr(result, "status", None)
    if status is None:
        status = "failed" if result.failed else (result.rows[0].status if result.rows else "ok")
    return status, rows, result.error_class, result.error_message


@pytest.fixture
def same_named_videos(tmp_path):
    """One real video copied under names that used to collapse to one id."""
    src = shared("shots", "testvideo.mp4")
    paths = [tmp_path / "x" / "clip.mp4", tmp_path / "y" / "clip.mp4",
             tmp_path / "café.mp4", tmp_path / "cafè.mp4"]
    for path in paths:
        path.parent.mkdir(exist_ok=True)
        shutil.copy(src, path)
    return paths


def test_same_named_local_files_get_distinct_ids_through_the_runner(tmp_path, same_named_videos):
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(p) for p in same_named_videos],
                       workers=1, max_attempts=1, retry_backoff_s=0.01)
    pipe = Pipeline(default_stages(), config)
    [summary] = pipe.run(until="scrape", progress=False, log=lambda *a: None)
    assert summary.statuses == {"ok": 4}
    rows = {r["source"]: r for r in pipe.current_view("scrape").to_pylist()}
    ids = {src: r["video_id"] for src, r in rows.items()}
    assert len(set(ids.values())) == 4, ids
    assert all(LOCAL_ID.match(i) for i in ids.values()), ids
    x, y, cafe_acute, cafe_grave = (ids[str(p)] for p in same_named_videos)
    assert x.startswith("local-clip-") and y.startswith("local-clip-")
    # accents transliterated, not deleted: "cafe", not "caf"
    assert cafe_acute.startswith("local-cafe-") and cafe_grave.startswith("local-cafe-")
    # local files are read in place: no two rows share an output path
    assert len({r["video_path"] for r in rows.values()}) == 4
    assert all(r["info_path"] is None for r in rows.values())


def test_a_local_file_keeps_its_id_across_runs_and_spellings(tmp_path, same_named_videos, monkeypatch):
    video = same_named_videos[0]
    ctx = Context(workdir=tmp_path / "w")

    def video_id(source):
        status, rows, *_ = _outcome(Scrape().process({"source": source}, ScrapeParams(), ctx))
        assert status == "ok", rows
        return rows[0]["video_id"]

    first = video_id(str(video))
    assert video_id(str(video)) == first
    assert video_id(str(video.parent / ".." / "x" / "clip.mp4")) == first
    monkeypatch.chdir(tmp_path)
    assert video_id("x/clip.mp4") == first
    assert video_id(str(same_named_videos[1])) != first


# -- B: clip bounds --------------------------------------------------------------------------

def _kept(shots, min_clip_s=1.0, max_clip_s=10.0):
    return [(s, e) for *_, s, e, keep in clip_bounds(shots, min_clip_s, max_clip_s) if keep]


@pytest.mark.parametrize("fps", [15.0, 24.0, 30000 / 1001])
def test_a_shot_of_exactly_ten_seconds_is_one_clip(fps):
    n = int(np.ceil(10.0 * fps - 1e-9))  # the frames that start before 10 s
    shots = Shots(cuts_s=[], pts_s=np.arange(n) / fps, end_s=10.0, fps=fps)
    assert _kept(shots) == [(0.0, 10.0)]


@pytest.mark.parametrize("fps", [15.0, 24.0, 30.0])
def test_ten_seconds_of_frames_ending_the_video_is_one_clip(fps):
    # detect_shots extrapolates the end from the last frame interval, which can land a
    # float ulp or a time-base tick past 10 s
    n = int(10 * fps)
    for pts in (np.arange(n) / fps, np.round(np.arange(n) / fps, 3)):  # float; 1-ms time base
        shots = Shots(cuts_s=[], pts_s=pts, end_s=float(pts[-1] + (pts[-1] - pts[-2])), fps=fps)
        [(start, end)] = _kept(shots)
        assert start == 0.0 and end == pytest.approx(10.0, abs=2e-3)


def test_a_ten_second_shot_between_cuts_is_one_clip():
    fps = 24.0
    pts = np.arange(30 * 24) / fps
    shots = Shots(cuts_s=[5.0, 15.0], pts_s=pts, end_s=30.0, fps=fps)
    assert [(round(s, 6), round(e, 6)) for s, e in _kept(shots)] == [
        (0.0, 5.0), (5.0, 15.0), (15.0, 22.5), (22.5, 30.0)]


def test_the_longest_whole_frame_ntsc_shot_under_ten_seconds_is_one_clip():
    fps = 30000 / 1001
    pts = np.arange(299) / fps  # 9.977 s; 300 frames would be 10.01 s
    shots = Shots(cuts_s=[], pts_s=pts, end_s=299 / fps, fps=fps)
    assert len(_kept(shots)) == 1


@pytest.mark.parametrize("duration,parts", [(10.5, 2), (20.0, 2), (25.0, 3)])
def test_longer_shots_split_into_ceil_duration_over_ten_parts(duration, parts):
    fps = 15.0
    pts = np.arange(int(duration * fps)) / fps
    shots = Shots(cuts_s=[], pts_s=pts, end_s=duration, fps=fps)
    kept = _kept(shots)
    assert len(kept) == parts
    assert kept[0][0] == 0.0 and kept[-1][1] == duration
    assert all(a[1] == b[0] for a, b in zip(kept, kept[1:]))
    assert all(e - s <= 10.0 + 1e-9 for s, e in kept)
    lengths = [e - s for s, e in kept]
    assert max(lengths) - min(lengths) <= 1 / fps + 1e-9  # equal up to a frame


def test_a_frame_gap_at_the_cut_adds_a_part_rather_than_overrun():
    # a dropped frame right after the ideal cut (9.995 s) would leave a 10.05-s first part
    pts = np.r_[np.arange(0, 9.95, 0.1), 10.05, np.arange(10.15, 19.99, 0.1)]
    shots = Shots(cuts_s=[], pts_s=pts, end_s=19.99, fps=10.0)
    kept = _kept(shots)
    assert len(kept) == 3 and all(e - s <= 10.0 + 1e-9 for s, e in kept)


def test_a_shot_under_a_second_is_still_dropped():
    fps = 30.0
    shots = Shots(cuts_s=[0.9], pts_s=np.arange(150) / fps, end_s=5.0, fps=fps)
    clips = list(clip_bounds(shots, 1.0, 10.0))
    assert [(round(s, 6), round(e, 6), keep) for *_, s, e, keep in clips] == [
        (0.0, 0.9, False), (0.9, 5.0, True)]


# -- C: caption cue times --------------------------------------------------------------------

def _clip_row(captions: Path) -> dict:
    return {"video_id": "v", "clip_id": "v/s0000p00", "start_s": 0.0, "end_s": 10.0,
            "duration_s": 10.0, "fps": 15.0, "captions_path": str(captions), "captions_sha256": None}


def test_a_reversed_cue_with_speech_fails_the_clip_naming_file_cue_and_times(tmp_path):
    vtt = tmp_path / "reversed_cue.vtt"
    vtt.write_text("WEBVTT\n\n00:00:00.500 --> 00:00:01.500\n[Music]\n\n"
                   "00:00:05.000 --> 00:00:02.000\nHi everyone, welcome back!\n")
    status, _, error_class, message = _outcome(
        CaptionFilter().process(_clip_row(vtt), CaptionFilterParams(), Context(tmp_path)))
    assert status == "failed" and error_class == "CaptionParseError"
    assert "v/s0000p00" in message and str(vtt) in message
    assert "cue 2" in message and "line 6" in message and "5.000 --> 2.000" in message
    # the same cue in order is speech and drops the clip, which is what the reversal hid
    vtt_ok = tmp_path / "ordered_cue.vtt"
    vtt_ok.write_text(vtt.read_text().replace("00:00:05.000 --> 00:00:02.000",
                                              "00:00:02.000 --> 00:00:05.000"))
    assert _outcome(CaptionFilter().process(_clip_row(vtt_ok), CaptionFilterParams(),
                                            Context(tmp_path)))[0] == "dropped"


@pytest.mark.parametrize("name,text", [
    ("negative.vtt", "WEBVTT\n\n00:00:00.500 --> 00:00:01.500\n[Music]\n\n"
                     "-00:00:02.000 --> 00:00:05.000\nHi everyone\n"),
    ("negative.srt", "1\n00:00:00,500 --> 00:00:01,500\n[Music]\n\n"
                     "2\n-00:00:02,000 --> 00:00:05,000\nHi everyone\n\n"),
])
def test_a_cue_with_a_negative_time_is_an_error_not_a_lost_cue(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CaptionParseError) as info:
        parse_captions(path)
    assert name in str(info.value) and "negative" in str(info.value) and "line 6" in str(info.value)


@pytest.mark.parametrize("parts", [("webvtt_py", "netflix_chicas_del_cable.vtt"),
                                   ("webvtt_py", "youtube_dl.vtt"), ("dji_srt", "MAVIC3.srt"),
                                   ("dji_srt", "mavic_pro.SRT")])
def test_real_caption_files_pass_the_cue_time_check(parts):
    assert parse_captions(shared("captions", *parts))
