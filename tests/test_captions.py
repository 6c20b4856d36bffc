import pytest

from stages.caption_filter import CaptionParseError, CueKind, classify_cue, parse_captions
from tests.conftest import shared


@pytest.mark.parametrize("text,kind", [
    ("[Music]", CueKind.NON_SPEECH), ("[MUSIC PLAYING]", CueKind.NON_SPEECH),
    ("[silence]", CueKind.NON_SPEECH), ("[background noise]", CueKind.NON_SPEECH),
    ("[pause]", CueKind.NON_SPEECH), ("[sound effect]", CueKind.NON_SPEECH),
    ("♪ ♪", CueKind.NON_SPEECH), ("♪ we are young ♪", CueKind.NON_SPEECH),
    ("(wind blowing)", CueKind.NON_SPEECH), ("[Applause] (cheering)", CueKind.NON_SPEECH),
    ("<i>[thunder]</i>", CueKind.NON_SPEECH), ("", CueKind.NON_SPEECH),
    ("Hello and welcome back", CueKind.DIALOG), ("[Alba] <i>En 1928,</i>", CueKind.DIALOG),
    ("- [risita] Sí.", CueKind.DIALOG), ("[Music] so today we fly", CueKind.DIALOG),
])
def test_cue_classification(text, kind):
    assert classify_cue(text) is kind


def test_netflix_sdh_sound_cues_are_not_dialog_and_speaker_tags_are():
    cues = parse_captions(shared("captions", "webvtt_py", "netflix_chicas_del_cable.vtt"))
    by_text = {c.text: c.kind for c in cues}
    assert by_text["[ríen emocionadas]"] is CueKind.NON_SPEECH
    assert by_text["[Ángeles ríe]\n[lapicero cae]"] is CueKind.NON_SPEECH
    assert by_text["[tema musical]"] is CueKind.NON_SPEECH
    assert by_text["[Alba] <i>En 1928,</i>"] is CueKind.DIALOG
    assert next(k for t, k in by_text.items() if t.startswith("[risita] Sí.")) is CueKind.DIALOG
    kinds = [c.kind for c in cues]
    assert kinds.count(CueKind.TELEMETRY) == 0
    # an SDH track of a drama: mostly speech, a few dozen sound descriptions
    assert kinds.count(CueKind.DIALOG) > 500 and 20 <= kinds.count(CueKind.NON_SPEECH) <= 120


def test_youtube_auto_captions_are_dialog():
    cues = parse_captions(shared("captions", "webvtt_py", "youtube_dl.vtt"))
    assert len(cues) == 4
    assert all(c.kind is CueKind.DIALOG for c in cues)
    assert cues[0].start_s == pytest.approx(286.07)


@pytest.mark.parametrize("name", ["MAVIC3.srt", "mavic_pro.SRT"])
def test_dji_telemetry_tracks_are_not_dialog(name):
    cues = parse_captions(shared("captions", "dji_srt", name))
    assert len(cues) > 100
    assert {c.kind for c in cues} == {CueKind.TELEMETRY}


@pytest.mark.parametrize("name,cause", [("broken_empty.SRT", "empty"),
                                        ("broken_incomplete.SRT", "truncated")])
def test_broken_caption_files_raise_an_error_naming_file_and_cause(name, cause):
    with pytest.raises(CaptionParseError) as info:
        parse_captions(shared("captions", "dji_srt", name))
    assert name in str(info.value) and cause in str(info.value)


def test_garbage_is_a_parse_error_not_a_crash(tmp_path):
    bad = tmp_path / "bad.vtt"
    bad.write_text("WEBVTT\n\nthis is not a cue timing line\nnor this\n")
    with pytest.raises(CaptionParseError) as info:
        parse_captions(bad)
    assert "bad.vtt" in str(info.value)
