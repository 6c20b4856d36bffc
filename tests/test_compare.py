"""The preference study (annotator/compare.py): a real `pipeline evaluate --video` report,
the real server in a subprocess, real headless Chromium, the real labels file."""
import hashlib
import json
import math
import re
import shutil
import zlib
from pathlib import Path
from urllib.parse import urlparse

import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest

from annotator.compare import build_compare_session, policy_pairs, tally, wilson_interval
from tests.conftest import AnnotateServer

ARTIFACTS = Path(__file__).parent / "artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
Z = 1.959964
KEYS = {"left": "ArrowLeft", "right": "ArrowRight", "tie": "ArrowDown"}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Two heuristics flown from the same 4 starts (2 scenes × 2), an mp4 per episode (≈ 3 s)."""
    from app.cli import main

    out = tmp_path_factory.mktemp("compare") / "report"
    assert main(["evaluate", "--policy", "straight,orbit", "--scenes", "2", "--starts", "2", "--seconds", "2",
                 "--out", str(out), "--scene-size", "120", "--kinds", "forest,city", "--resolution", "96x160",
                 "--jobs", "1", "--no-progress", "--no-plots", "--video", "--no-constant"]) == 0
    return out


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def wilson(successes, n, z=Z):
    """The interval, written out again from docs/SIMULATOR.md."""
    p = successes / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


def Server(report, *args) -> AnnotateServer:
    """``pipeline annotate --compare REPORT …`` in a subprocess (``tests.conftest.AnnotateServer``)."""
    return AnnotateServer("--compare", report, *args)


def test_wilson_interval_and_the_tally_with_ties_counted_half():
    for k, n in ((7, 10), (0, 5), (5, 5), (81, 263)):
        ci = binomtest(k, n).proportion_ci(method="wilson")
        assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-6)
    rows = ([{"policy_a": "a", "policy_b": "b", "preferred": "a", "choice": "left"}] * 6
            + [{"policy_a": "a", "policy_b": "b", "preferred": "b", "choice": "right"}] * 2
            + [{"policy_a": "b", "policy_b": "a", "preferred": None, "choice": "tie"}] * 2)  # the pair in either order
    rows = [{**r, "scene": "s", "start": i, "annotator": "x"} for i, r in enumerate(rows)]
    [t] = tally(rows, [("a", "b")])
    assert (t["judgements"], t["wins"], t["ties"], t["starts"]) == (10, {"a": 6, "b": 2}, 2, 10)
    assert t["preference"]["a"]["rate"] == pytest.approx(0.7)  # (6 + 2/2) / 10, like the paper's 70.5 / 29.5
    low, high = wilson(7, 10)
    assert (t["preference"]["a"]["low"], t["preference"]["a"]["high"]) == pytest.approx((low, high))
    assert (t["preference"]["b"]["rate"], t["preference"]["b"]["low"], t["preference"]["b"]["high"]) == \
        pytest.approx((0.3, 1 - high, 1 - low))
    assert t["left_chosen"]["count"] == 6 and t["left_chosen"]["decided"] == 8


def test_default_pairs_put_the_first_learned_policy_against_each_other():
    three = {"policies": ["straight", "dvgformer:a.pt", "orbit", "rt1:b.pt"], "learned": ["dvgformer:a.pt", "rt1:b.pt"]}
    assert policy_pairs(three) == [("dvgformer:a.pt", "straight"), ("dvgformer:a.pt", "orbit"),
                                   ("dvgformer:a.pt", "rt1:b.pt")]
    assert policy_pairs({"policies": ["straight", "orbit"], "learned": []}) == [("straight", "orbit")]
    assert policy_pairs(three, [("orbit", "rt1:b.pt")]) == [("orbit", "rt1:b.pt")]
    with pytest.raises(ValueError, match="'nope' is not in this report"):
        policy_pairs(three, [("orbit", "nope")])


def test_bad_reports_are_refused_naming_the_episode(report, tmp_path):
    from app.cli import main

    data = json.loads((report / "report.json").read_text())
    assert data["learned"] == []  # sim/evaluate.py says which policies are learned
    for video, message in (("../../../etc/passwd", "not an mp4 inside the report folder"),
                           ("/etc/hostname.mp4", "not an mp4 inside the report folder"),
                           (None, "has no video: run pipeline evaluate with --video")):
        bad = tmp_path / "bad"
        if not bad.exists():
            shutil.copytree(report, bad)
        episodes = [dict(e) for e in data["episodes"]]
        episodes[1]["video"] = video
        (bad / "report.json").write_text(json.dumps({**data, "episodes": episodes}))
        e = episodes[1]
        with pytest.raises(ValueError, match=re.escape(f"episode {e['scene']} start {e['start']} ({e['policy']})")
                           + ".*" + re.escape(message)):
            build_compare_session(bad, None, "tester")
    assert main(["annotate", "--compare", str(tmp_path / "nothing-here")]) == 2


def test_only_the_trials_videos_are_served_and_posts_need_the_page_token(report, tmp_path):
    server = Server(report, "--labels", tmp_path / "prefs.parquet")
    try:
        status, body = server.request("GET", "/api/queue")
        assert status == 200
        tid = json.loads(body)["items"][0]["id"]
        assert server.request("GET", f"/video/{tid}/left")[0] == 200
        for path in (f"/video/{tid}/middle", "/video/0123456789abcdef/left", f"/video/{tid}/..%2F..%2Freport.json",
                     "/static/..%2Freport.json", "/static/app.js", "/static/../../etc/passwd", "/report.json",
                     "/episodes/forest-1000000/start0-straight.mp4"):
            status, body = server.request("GET", path)
            assert status == 404, (path, status)
        judgement = json.dumps({"id": tid, "choice": "left"}).encode()
        assert server.request("POST", "/api/judge", judgement, {"Content-Type": "application/json"})[0] == 403
        assert server.request("GET", "/api/queue", headers={"Host": "evil.example"})[0] == 400
    finally:
        server.close()
    assert not (tmp_path / "prefs.parquet").exists()  # nothing was stored


def judge_shown_trial(page, server, episodes_by_sha, choice):
    """Identify the two videos the page plays by their bytes, press the key, wait for the save."""
    tid = page.get_attribute("body", "data-trial")
    queue = page.evaluate("fetch('/api/queue').then(r => r.json())")
    item = next(i for i in queue["items"] if i["id"] == tid)
    assert item["choice"] is None
    shown = {}
    for side in ("left", "right"):
        src = page.evaluate(f"document.getElementById('video-{side}').currentSrc")
        assert urlparse(src).path == f"/video/{tid}/{side}"  # the page never names the policy
        status, body = server.request("GET", urlparse(src).path)
        assert status == 200
        shown[side] = episodes_by_sha[sha256(body)]
    assert {shown["left"]["policy"], shown["right"]["policy"]} == {"straight", "orbit"}
    for episode in shown.values():  # both flown from the start the page says
        assert (episode["scene"], episode["start"]) == (item["scene"], item["start"])
    judged = int(page.get_attribute("#progress", "data-judged"))
    total = int(page.get_attribute("#progress", "data-total"))
    page.keyboard.press(KEYS[choice])
    moved_on = f" && document.body.dataset.trial !== '{tid}'" if judged + 1 < total else ""
    page.wait_for_function(f"document.getElementById('progress').dataset.judged === '{judged + 1}'{moved_on}",
                           timeout=10_000)
    return {"trial_id": tid, "left_policy": shown["left"]["policy"], "right_policy": shown["right"]["policy"],
            "choice": choice}


def open_page(browser, url, bypass_csp=True):
    # bypass_csp: wait_for_function evaluates its string in the page
    page = browser.new_page(viewport={"width": 1300, "height": 700}, bypass_csp=bypass_csp)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    return page, errors


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed (Debian package chromium; "
                                             "make test installs it where apt-get works)")
def test_judge_pairs_with_the_keyboard_in_chromium_resume_and_tally(report, tmp_path, capsys):
    sync_api = pytest.importorskip("playwright.sync_api")
    from app.cli import main

    labels = tmp_path / "prefs.parquet"
    data = json.loads((report / "report.json").read_text())
    episodes_by_sha = {sha256((report / e["video"]).read_bytes()): e for e in data["episodes"]}
    assert len(episodes_by_sha) == 8  # every video differs, so its bytes say which episode it is
    done = []
    server = Server(report, "--labels", labels)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run", "--autoplay-policy=no-user-gesture-required"])
        try:
            page, errors = open_page(browser, server.url)
            assert page.get_attribute("#progress", "data-total") == "4"  # 4 starts, one pair
            # both flights play, decoded at the evaluation's resolution
            for side in ("left", "right"):
                video = f"document.getElementById('video-{side}')"
                page.wait_for_function(f"!{video}.paused && {video}.currentTime > 0.3 && {video}.videoWidth === 160",
                                       timeout=15_000)
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "compare.png"))
            for choice in ("left", "right"):
                done.append(judge_shown_trial(page, server, episodes_by_sha, choice))
            page.reload()  # the same server: continues with an unjudged trial
            page.wait_for_selector("body[data-ready='1']", timeout=30_000)
            assert page.get_attribute("#progress", "data-judged") == "2"
            assert page.get_attribute("body", "data-trial") not in {d["trial_id"] for d in done}
            page.close()

            server.close()  # reopen: a new process on the same labels file
            server = Server(report, "--labels", labels)
            assert "4 trials (2 judged)" in "".join(server.lines)
            page, more_errors = open_page(browser, server.url)
            errors += more_errors
            assert page.get_attribute("#progress", "data-judged") == "2"
            assert page.get_attribute("body", "data-trial") not in {d["trial_id"] for d in done}
            for choice in ("tie", "left"):
                done.append(judge_shown_trial(page, server, episodes_by_sha, choice))
            page.wait_for_function("document.body.dataset.tallied === '4'", timeout=10_000)
            shown_tally = page.evaluate("""[...document.querySelectorAll('#tally tbody tr')].map(r => ({...r.dataset}))""")
            page.close()

            # the page under its real CSP (no bypass): it loads and runs, nothing refused
            page, strict_errors = open_page(browser, server.url, bypass_csp=False)
            assert page.get_attribute("#progress", "data-judged") == "4"
            page.close()
            assert strict_errors == []
        finally:
            browser.close()
            server.close()
    assert errors == []

    # the labels file: the policy on the chosen side, as the page really showed it
    rows = pq.read_table(labels).to_pylist()
    assert len(rows) == 4 and len({r["trial_id"] for r in rows}) == 4
    for want, row in zip(done, rows):
        assert {k: row[k] for k in want} == want
        assert row["preferred"] == {"left": want["left_policy"], "right": want["right_policy"], "tie": None}[want["choice"]]
        assert (row["policy_a"], row["policy_b"]) == ("straight", "orbit")  # no learned policy: the first one first
        assert row["annotator"] == "tester" and row["side_seed"] == zlib.crc32(b"tester") and row["judged_at"]
    assert sum(r["left_policy"] == "straight" for r in rows) == 2  # sides counterbalanced: 2 of 4 each way

    # the tally: the formula on the stored labels, in the page, printed and written
    wins = {p: sum(r["preferred"] == p for r in rows) for p in ("straight", "orbit")}
    ties = sum(r["choice"] == "tie" for r in rows)
    assert ties == 1 and sum(wins.values()) == 3
    expected_rate = (wins["straight"] + ties / 2) / 4
    expected_low, expected_high = wilson(wins["straight"] + ties / 2, 4)
    assert main(["annotate", "--compare", str(report), "--labels", str(labels), "--tally", "--annotator", "tester"]) == 0
    printed = capsys.readouterr().out
    result = json.loads((report / "preference.json").read_text())
    [pair] = result["pairs"]
    assert pair["policies"] == ["straight", "orbit"] and pair["judgements"] == 4 and pair["ties"] == 1
    assert pair["wins"] == wins and pair["starts"] == 4
    straight, orbit = pair["preference"]["straight"], pair["preference"]["orbit"]
    assert (straight["rate"], straight["low"], straight["high"]) == pytest.approx((expected_rate, expected_low, expected_high))
    assert (orbit["rate"], orbit["low"], orbit["high"]) == pytest.approx((1 - expected_rate, 1 - expected_high, 1 - expected_low))
    assert pair["left_chosen"]["count"] == 2 and pair["left_chosen"]["decided"] == 3
    cell = f"{100 * expected_rate:.1f} % [{100 * expected_low:.1f}, {100 * expected_high:.1f}]"
    assert f"| straight | orbit | 4 | 4 | {wins['straight']} | {wins['orbit']} | 1 | {cell} |" in printed
    assert (report / "preference.md").read_text().strip() in printed
    by_policy = {r["policy"]: r for r in shown_tally}
    assert set(by_policy) == {"straight", "orbit"} and by_policy["straight"]["judgements"] == "4"
    assert [float(by_policy["straight"][k]) for k in ("rate", "low", "high")] == \
        pytest.approx([expected_rate, expected_low, expected_high])
    assert float(by_policy["orbit"]["rate"]) == pytest.approx(1 - expected_rate)
