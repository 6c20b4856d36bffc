"""The preference study stays blind (issue 18): the real server in a subprocess on a real
`pipeline evaluate --video` report of three policies, spoken to over HTTP as the page
(or anyone with its URL) could.

- nothing the page can fetch before this annotator has judged every trial depends on
  which side a policy was on (two servers whose seeds put one trial's policies on
  opposite sides answer alike after the same judgement);
- a judgement cannot be replaced (a second POST is a 409 and the file keeps the first);
- a video shown in two trials (the anchor policy's, with three policies) carries no
  validator that matches across them.
"""
import hashlib
import http.client
import json
import re

import pyarrow.parquet as pq
import pytest

from annotator.compare import load_report, make_trials, policy_pairs
from tests.conftest import AnnotateServer


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """straight (the anchor: the first policy, none is learned) against orbit and
    straight:1.5 (and the constant row every report has), one scene × 2 starts, 1 s: the
    anchor's video of each start is a side of two trials or more."""
    from app.cli import main

    out = tmp_path_factory.mktemp("blind") / "report"
    assert main(["evaluate", "--policy", "straight,orbit,straight:1.5", "--scenes", "1", "--starts", "2",
                 "--seconds", "1", "--out", str(out), "--scene-size", "120", "--kinds", "forest",
                 "--resolution", "96x160", "--jobs", "1", "--no-progress", "--no-plots", "--video"]) == 0
    return out


def fetch(server, method, path, body=None, headers=None):
    """status, headers (lower-case names), body."""
    conn = http.client.HTTPConnection(server.host, server.port, timeout=10)
    conn.request(method, path, body, headers or {})
    response = conn.getresponse()
    return response.status, {k.lower(): v for k, v in response.getheaders()}, response.read()


def post_judgement(server, tid, choice):
    """POST as the page does: same-origin JSON with the CSRF token from the page."""
    page = fetch(server, "GET", "/")[2].decode()
    csrf = re.search(r'name="annotator-csrf" content="([^"]+)"', page).group(1)
    status, _, body = fetch(server, "POST", "/api/judge", json.dumps({"id": tid, "choice": choice}).encode(),
                            {"Content-Type": "application/json", "X-Annotator-CSRF": csrf,
                             "Origin": f"http://{server.host}:{server.port}"})
    return status, json.loads(body)


def what_the_page_sees(server):
    """Every JSON route the page fetches, minus what legitimately differs between two
    servers (the labels file's path, the presentation order, the save time)."""
    seen = {}
    for path in ("/api/queue", "/api/tally"):
        status, _, body = fetch(server, "GET", path)
        data = json.loads(body)
        data.pop("labels_file", None)
        data.pop("labels", None)
        if path == "/api/queue":
            data["items"] = sorted(data["items"], key=lambda i: i["id"])
        seen[path] = (status, data)
    return seen


def sides(report, seed):
    data = load_report(report)
    return {t.id: t.left for t in make_trials(data, report, policy_pairs(data), seed)}


def test_nothing_fetchable_before_the_study_is_closed_depends_on_the_sides(report, tmp_path):
    # two seeds that put the first trial's policies on opposite sides
    first = sides(report, 0)
    tid = sorted(first)[0]
    other = next(s for s in range(1, 100) if sides(report, s)[tid] != first[tid])
    a = AnnotateServer("--compare", report, "--labels", tmp_path / "a.parquet", "--seed", 0)
    b = AnnotateServer("--compare", report, "--labels", tmp_path / "b.parquet", "--seed", other)
    try:
        before = what_the_page_sees(a)
        assert before == what_the_page_sees(b)
        assert post_judgement(a, tid, "left")[0] == 200 and post_judgement(b, tid, "left")[0] == 200
        # the same key pressed on the same trial: one server stored the anchor, the other not
        stored = [pq.read_table(tmp_path / f"{x}.parquet").to_pylist()[0]["preferred"] for x in "ab"]
        assert stored[0] != stored[1]
        after = what_the_page_sees(a)
        assert after == what_the_page_sees(b)
        assert after["/api/queue"][1]["judged"] == 1
        for seen in (before, after):  # the tally is closed, not empty
            assert seen["/api/tally"][0] == 403 and "--tally" in seen["/api/tally"][1]["error"]

        # closed for this annotator once every trial is judged: then the tally is served
        for item in after["/api/queue"][1]["items"]:
            if item["id"] != tid:
                assert post_judgement(a, item["id"], "tie")[0] == 200
        status, _, body = fetch(a, "GET", "/api/tally")
        assert status == 200
        assert sum(p["judgements"] for p in json.loads(body)["pairs"]) == after["/api/queue"][1]["total"] >= 4
    finally:
        a.close()
        b.close()


def test_a_judgement_cannot_be_replaced(report, tmp_path):
    labels = tmp_path / "prefs.parquet"
    server = AnnotateServer("--compare", report, "--labels", labels)
    try:
        tid = json.loads(fetch(server, "GET", "/api/queue")[2])["items"][0]["id"]
        assert post_judgement(server, tid, "left")[0] == 200
        status, answer = post_judgement(server, tid, "right")
        assert status == 409
        assert tid in answer["error"] and "cannot be replaced" in answer["error"]
    finally:
        server.close()
    server = AnnotateServer("--compare", report, "--labels", labels)  # a new process on the same file
    try:
        assert post_judgement(server, tid, "tie")[0] == 409
        [item] = [i for i in json.loads(fetch(server, "GET", "/api/queue")[2])["items"] if i["id"] == tid]
        assert item["choice"] == "left"
    finally:
        server.close()
    rows = pq.read_table(labels).to_pylist()
    assert [(r["trial_id"], r["choice"]) for r in rows] == [(tid, "left")]  # nothing lost, nothing replaced


def test_a_video_shown_in_two_trials_shares_no_validator(report, tmp_path):
    server = AnnotateServer("--compare", report, "--labels", tmp_path / "prefs.parquet")
    try:
        items = json.loads(fetch(server, "GET", "/api/queue")[2])["items"]
        served = {}  # video bytes' sha256 → [(trial, side, headers)]
        for item in items:
            for side in ("left", "right"):
                status, headers, body = fetch(server, "GET", f"/video/{item['id']}/{side}")
                assert status == 200 and headers["content-type"] == "video/mp4"
                served.setdefault(hashlib.sha256(body).hexdigest(), []).append((item["id"], side, headers))
        shared = [s for s in served.values() if len({tid for tid, _, _ in s}) > 1]
        assert len(shared) == 2  # the anchor's video at each start, in two trials or more
        for shows in shared:
            for name in ("etag", "last-modified"):
                values = [h.get(name) for _, _, h in shows if h.get(name) is not None]
                assert len(set(values)) == len(values), f"{name} matches across trials: {shows}"
        # seeking still works without validators: a byte range comes back as such
        tid, side, _ = shared[0][0]
        status, headers, body = fetch(server, "GET", f"/video/{tid}/{side}", headers={"Range": "bytes=0-99"})
        assert status == 206 and len(body) == 100 and "etag" not in headers
    finally:
        server.close()
