"""The annotator: a real server, real headless Chromium, real labels file."""
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from annotator.labels import LabelStore
from annotator.server import sample_queue
from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from stages import default_stages
from tests.conftest import AnnotateServer

ARTIFACTS = Path(__file__).parent / "artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def three_clips(tmp_path_factory):
    """A rendered video of three shots joined by hard cuts, through ukf-threshold."""
    from sim.paths import Shot
    from sim.video import DemoVideo, render_video

    root = tmp_path_factory.mktemp("annotate")
    spec = DemoVideo("three", "Three shots", fps=15, width=640, height=360, seed=5, shots=[
        Shot("flyover", 2.0, "meadow", origin=(-150, -100), heading_deg=30),
        Shot("orbit", 2.0, "desert", origin=(120, 80)),
        Shot("flyover", 2.0, "coast", origin=(0, 0), heading_deg=-40, speed_mps=10)])
    render_video(spec, root / "site", root / "truth")
    config = RunConfig(workdir=str(root / "w"), sources=[str(root / "site" / "three.mp4")], workers=1,
                       stages={"sfm": {"threads": 1}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(until="ukf-threshold", progress=False, log=lambda *a: None)
    pipe.remember()
    from annotator.server import reconstructions
    rows = [r for r in reconstructions(pipe.workdir) if r["ukf_score"] is not None]
    assert len(rows) >= 3, [(r["clip_id"], r["status"], r["error_message"]) for r in pipe.current_view("sfm").to_pylist()]
    return pipe.workdir


def Server(workdir, *args) -> AnnotateServer:
    """``pipeline annotate --workdir WORKDIR …`` in a subprocess (``tests.conftest.AnnotateServer``)."""
    return AnnotateServer("--workdir", workdir, *args)


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed (Debian package chromium; "
                                             "make test installs it where apt-get works)")
def test_label_three_clips_with_the_keyboard_in_chromium_then_reload(three_clips, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    labels = tmp_path / "labels.parquet"
    server = Server(three_clips, "--labels", labels)
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run", "--autoplay-policy=no-user-gesture-required"])
            page = browser.new_page(viewport={"width": 1400, "height": 760}, bypass_csp=True)  # wait_for_function evaluates its string in the page
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url)
            page.wait_for_selector("body[data-ready='1']", timeout=30_000)
            total = int(page.get_attribute("#progress", "data-total"))
            assert total >= 3
            # the clip plays by itself, inside its time range, and the highlighted camera follows
            video = "document.getElementById('video')"
            page.wait_for_function(f"!{video}.paused && {video}.currentTime > 0.5", timeout=15_000)
            first_frame = page.get_attribute("body", "data-frame")
            page.wait_for_function(f"document.body.dataset.frame !== '{first_frame}'", timeout=5_000)
            page.keyboard.press(" ")  # space pauses
            page.wait_for_function(f"{video}.paused", timeout=5_000)
            paused_at = page.evaluate(f"{video}.currentTime")
            page.keyboard.press(" ")  # and plays again
            page.wait_for_function(f"{video}.currentTime > {paused_at} + 0.3", timeout=10_000)
            item = page.evaluate("fetch('/api/item/' + document.body.dataset.item).then(r => r.json())")
            t = page.evaluate(f"{video}.currentTime")
            assert item["start_s"] - 0.1 <= t <= item["end_s"] + 0.1  # only the clip's range
            page.keyboard.press(" ")
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "annotator.png"))  # video beside its path
            done = []
            for key, label in (("c", "correct"), ("x", "incorrect"), ("c", "correct")):
                item = page.get_attribute("body", "data-item")
                page.keyboard.press(key)
                page.wait_for_function(f"document.getElementById('progress').dataset.labeled === '{len(done) + 1}'",
                                       timeout=10_000)
                done.append((item, label))
                if len(done) < total:
                    page.wait_for_function(f"document.body.dataset.item !== '{item}'", timeout=10_000)
            page.reload()
            page.wait_for_selector("body[data-ready='1']", timeout=30_000)
            assert page.get_attribute("#progress", "data-labeled") == "3"
            assert page.get_attribute("body", "data-item") not in {i for i, _ in done} or total == 3
            browser.close()
        assert errors == []
    finally:
        server.close()
    table = pq.read_table(labels).to_pylist()
    assert sorted((r["reconstruction_id"], r["label"]) for r in table) == sorted(done)
    assert all(r["annotator"] == "tester" and r["ukf_score"] is not None for r in table)
    # calibrate reads the file as is (three labels, both classes)
    proc = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "--labels", str(labels),
                           "--workdir", str(three_clips), "--no-apply", "--out", str(tmp_path / "cal")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "1 incorrect" in proc.stdout


def test_only_listed_files_are_served(three_clips, tmp_path):
    server = Server(three_clips, "--labels", tmp_path / "labels.parquet")
    try:
        status, body = server.get("/api/queue")
        queue = json.loads(body)
        rid = queue["items"][0]["id"]
        assert server.get(f"/video/{rid}")[0] == 200
        assert server.get("/static/app.js")[0] == 200
        for path in ("/static/../../etc/passwd", "/static/..%2F..%2F..%2Fetc%2Fpasswd", "/../../etc/passwd",
                     "/video/..%2F..%2Fetc%2Fpasswd", "/video/0123456789abcdef0123456789abcdef",
                     "/static/index.html.bak", "/static/%2Fetc%2Fpasswd", "/api/item/..%2Fmanifests"):
            status, body = server.get(path)
            assert status == 404, (path, status)
            assert b"root:" not in body
    finally:
        server.close()


def test_bound_beyond_loopback_it_demands_the_printed_token(three_clips, tmp_path):
    server = Server(three_clips, "--labels", tmp_path / "labels.parquet", "--host", "0.0.0.0")
    try:
        token = server.url.split("token=")[1]
        assert len(token) >= 20
        assert server.get("/api/queue", host="127.0.0.1")[0] == 403
        assert server.get("/api/queue?token=wrong", host="127.0.0.1")[0] == 403
        assert server.get(f"/api/queue?token={token}", host="127.0.0.1")[0] == 200
    finally:
        server.close()


def _append_many(path, who, n):
    store = LabelStore(path)
    for i in range(n):
        store.append(f"{who}-{i}", "correct" if i % 2 else "incorrect", who)


def test_two_annotators_at_once_lose_nothing(tmp_path):
    path = tmp_path / "labels.parquet"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_append_many, args=(path, who, 40)) for who in ("ann", "bob")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    rows = pq.read_table(path).to_pylist()
    assert len(rows) == 80 and len({r["reconstruction_id"] for r in rows}) == 80
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]


def test_sample_is_stratified_across_the_score_range():
    rows = [{"input_id": f"r{i}", "ukf_score": 0.01 * 1.05 ** i} for i in range(120)]  # 0.01 … 3.3
    queue = sample_queue(rows, labeled={"r0", "r1"}, n=16)
    scores = sorted(r["ukf_score"] for r in queue)
    assert len(queue) == 16 and not {"r0", "r1"} & {r["input_id"] for r in queue}
    assert sum(s <= 0.2 for s in scores) >= 4 and sum(s > 0.2 for s in scores) >= 4
    assert scores[0] < 0.02 and scores[-1] > 1.0
