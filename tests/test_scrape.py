from pathlib import Path

from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from stages import default_stages
from stages.scrape import blacklist_hit, classify_download_error


def _pipe(tmp_path, sources, **kw):
    config = RunConfig(workdir=str(tmp_path / "w"), sources=sources, workers=1,
                       max_attempts=2, retry_backoff_s=0.01, **kw)
    return Pipeline(default_stages(), config)


def test_yt_dlp_downloads_video_and_captions_and_failures_become_rows(tmp_path, server):
    sources = [f"{server}/two-shots.html", f"{server}/missing.html", f"{server}/broken.html",
               f"{server}/no-captions.html"]
    pipe = _pipe(tmp_path, sources)
    [summary] = pipe.run(until="scrape", progress=False, log=lambda *a: None)
    assert summary.ran == 4
    rows = {r["source"]: r for r in pipe.current_view("scrape").to_pylist()}
    good = rows[f"{server}/two-shots.html"]
    assert good["status"] == "ok"
    assert Path(good["video_path"]).is_file() and good["video_sha256"]
    assert (good["width"], good["height"]) == (160, 96)
    assert good["title"].startswith("Cinematic drone footage: two shots")
    assert Path(good["captions_path"]).read_text().startswith("WEBVTT")
    assert "welcome back" in Path(good["captions_path"]).read_text()
    assert Path(good["info_path"]).is_file()

    missing = rows[f"{server}/missing.html"]
    assert missing["status"] == "failed" and missing["error_class"] == "Unavailable"
    assert "404" in missing["error_message"] and "missing.html" in missing["error_message"]

    broken = rows[f"{server}/broken.html"]
    assert broken["status"] == "failed" and broken["error_class"] == "CorruptVideo"
    assert "broken" in broken["error_message"] and "cannot be decoded" in broken["error_message"]

    bare = rows[f"{server}/no-captions.html"]
    assert bare["status"] == "ok" and bare["captions_path"] is None


def test_local_files_and_sidecar_captions(tmp_path, tiny_site):
    video = tiny_site / "two-shots.mp4"
    pipe = _pipe(tmp_path, [str(video), str(tmp_path / "nope.mp4")])
    pipe.run(until="scrape", progress=False, log=lambda *a: None)
    rows = {Path(r["source"]).name: r for r in pipe.current_view("scrape").to_pylist()}
    assert rows["two-shots.mp4"]["status"] == "ok"
    assert rows["two-shots.mp4"]["captions_path"].endswith("two-shots.en.vtt")
    assert rows["nope.mp4"]["status"] == "failed" and "no such file" in rows["nope.mp4"]["error_message"]


def test_blacklist_matches_whole_words_and_plurals():
    words = ["weapon", "strike", "war"]
    assert blacklist_hit(words, "Drone WEAPONS test") == "weapon"
    assert blacklist_hit(words, "lightning strikes the coast") == "strike"
    assert blacklist_hit(words, "A warm evening over the warehouse") is None
    assert blacklist_hit(words, "sunset", "", "tags war") == "war"


def test_download_errors_are_classified():
    assert classify_download_error("ERROR: HTTP Error 429: Too Many Requests") == ("TransientDownloadError", True)
    assert classify_download_error("Sign in to confirm you’re not a bot") == ("TransientDownloadError", True)
    assert classify_download_error("ERROR: [youtube] x: Private video") == ("Unavailable", False)
    assert classify_download_error("ERROR: [youtube] x: Video unavailable") == ("Unavailable", False)


def test_rate_limited_source_is_retried_with_backoff_then_failed_as_transient(tmp_path, tiny_site):
    from sim.server import LoopbackServer

    server = LoopbackServer(tiny_site, status_for={"/busy.html": 429})
    with server as url:
        pipe = _pipe(tmp_path, [f"{url}/busy.html", f"{url}/no-captions.html"])
        pipe.run(until="scrape", progress=False, log=lambda *a: None)
    rows = {r["source"].rsplit("/", 1)[1]: r for r in pipe.current_view("scrape").to_pylist()}
    busy = rows["busy.html"]
    assert busy["status"] == "failed" and busy["error_class"] == "TransientDownloadError"
    assert busy["attempt"] == 2 and "429" in busy["error_message"]
    assert server.handler.hits["/busy.html"] >= 2  # really asked again after the backoff
    assert rows["no-captions.html"]["status"] == "ok"  # the run went on


def test_a_folder_source_stands_for_its_videos_and_a_txt_for_its_lines(tmp_path, tiny_site):
    listing = tmp_path / "sources.txt"
    listing.write_text(f"# my videos\n{tiny_site / 'two-shots.mp4'}\n\n")
    pipe = _pipe(tmp_path, [str(tiny_site), str(listing)])
    [summary] = pipe.run(until="scrape", progress=False, log=lambda *a: None)
    names = sorted(Path(r["source"]).name for r in pipe.current_view("scrape").to_pylist())
    assert names == ["broken.mp4", "no-captions.mp4", "two-shots.mp4"]  # listed twice, run once
    assert summary.statuses == {"ok": 2, "failed": 1}
