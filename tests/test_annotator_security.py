"""The annotator against the browser-borne attacks loopback does not stop.

A real uvicorn on 127.0.0.1 (port 0, in a thread) serving a session with a tiny
synthetic queue; requests are written by hand with ``http.client`` so that the Host,
Origin and Content-Type headers are exactly what a rebinding or cross-site page would
send (no client-side normalisation).
"""
import http.client
import json
import re
import socket
import threading
import time

import pytest

from annotator.labels import LabelStore
from annotator.server import Session, create_app

EVIL = "evil.example"


class Running:
    """``create_app(session, host)`` served on 127.0.0.1, whatever ``host`` it is told
    it is bound to (so the off-loopback rules can be tried without another interface)."""

    def __init__(self, session, host="127.0.0.1"):
        import uvicorn

        self.session = session
        sock = socket.socket(socket.AF_INET)
        sock.bind(("127.0.0.1", 0))
        sock.listen(16)
        self.port = sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(create_app(session, host), log_level="critical"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.01)

    def request(self, method, path, body=None, headers=None, host=None, chunked=False):
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        try:
            conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
            conn.putheader("Host", host or f"127.0.0.1:{self.port}")
            for k, v in (headers or {}).items():
                conn.putheader(k, v)
            if body is not None and not chunked:
                conn.putheader("Content-Length", str(len(body)))
            if chunked:
                conn.putheader("Transfer-Encoding", "chunked")
            conn.endheaders()
            if body is not None:
                if chunked:
                    for i in range(0, len(body), 64 * 1024):
                        piece = body[i:i + 64 * 1024]
                        conn.send(b"%x\r\n%s\r\n" % (len(piece), piece))
                    conn.send(b"0\r\n\r\n")
                else:
                    conn.send(body)
            response = conn.getresponse()
            return response.status, dict((k.lower(), v) for k, v in response.getheaders()), response.read()
        finally:
            conn.close()

    def csrf(self, path="/"):
        """The session token, read from the served page as the page's own script does."""
        status, _, html = self.request("GET", path)
        assert status == 200
        m = re.search(rb'<meta name="annotator-csrf" content="([^"]+)"', html)
        assert m, "the page carries no session token"
        return m.group(1).decode()

    def post_label(self, payload, token=None, headers=None, **kw):
        h = {"Content-Type": "application/json", "Origin": f"http://127.0.0.1:{self.port}"}
        if token is not None:
            h["X-Annotator-CSRF"] = token
        h.update(headers or {})
        h = {k: v for k, v in h.items() if v is not None}
        body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        return self.request("POST", "/api/label", body, h, **kw)

    def close(self):
        self.server.should_exit = True
        self.thread.join(10)


def labels_now(session):
    return [(r["reconstruction_id"], r["label"]) for r in session.labels.read().to_pylist()]


def make_session(tmp_path, token=None):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 64)
    queue = [{"input_id": f"r{i}", "clip_id": f"clip{i}", "ukf_score": 0.1 * (i + 1), "status": "ok",
              "video_path": str(video), "start_s": 0.0, "end_s": 1.0} for i in range(3)]
    labels = LabelStore(tmp_path / "labels.parquet")
    labels.append("r2", "correct", "someone-earlier")  # a label that must survive every attack
    return Session(tmp_path, labels, "tester", queue, threshold=0.5, token=token)


@pytest.fixture
def app(tmp_path):
    running = Running(make_session(tmp_path))
    yield running
    running.close()


def test_a_foreign_host_header_is_refused(app):
    """DNS rebinding: the attacker's name pointed at 127.0.0.1 reaches the socket, but
    its Host header gives it away."""
    before = labels_now(app.session)
    for path in ("/", "/api/queue", "/video/r0", "/static/app.js"):
        status, _, body = app.request("GET", path, host=f"{EVIL}:{app.port}")
        assert status == 400, (path, status)
        assert b"r0" not in body
    status, _, _ = app.post_label({"id": "r0", "label": "incorrect"}, host=f"{EVIL}:{app.port}",
                                  headers={"Origin": f"http://{EVIL}:{app.port}"})
    assert status == 400
    assert labels_now(app.session) == before
    for name in ("127.0.0.1", "localhost", "[::1]"):  # the loopback spellings a browser may use
        assert app.request("GET", "/api/queue", host=f"{name}:{app.port}")[0] == 200, name


def test_a_cross_origin_text_plain_post_changes_no_label(app):
    """CSRF: a form or no-cors fetch from another site can send text/plain, never the
    token; the labels file stays as it was."""
    before = labels_now(app.session)
    body = json.dumps({"id": "r0", "label": "incorrect"}).encode()
    for headers in ({"Content-Type": "text/plain", "Origin": f"http://{EVIL}"},
                    {"Content-Type": "text/plain;charset=UTF-8", "Origin": "null"},
                    {"Content-Type": "text/plain"},
                    {"Content-Type": "application/x-www-form-urlencoded", "Origin": f"http://{EVIL}"}):
        status, _, _ = app.request("POST", "/api/label", body, headers)
        assert 400 <= status < 500, (headers, status)
    # the right token from a foreign origin, or the right origin and token as text/plain
    token = app.csrf()
    assert app.post_label({"id": "r0", "label": "incorrect"}, token,
                          headers={"Origin": f"http://{EVIL}"})[0] == 403
    assert app.post_label({"id": "r0", "label": "incorrect"}, token,
                          headers={"Origin": f"http://localhost:{app.port}"})[0] == 403  # Host says 127.0.0.1
    assert app.post_label({"id": "r0", "label": "incorrect"}, token,
                          headers={"Content-Type": "text/plain"})[0] == 415
    assert labels_now(app.session) == before


def test_a_json_post_needs_the_page_token(app):
    before = labels_now(app.session)
    assert app.post_label({"id": "r0", "label": "incorrect"})[0] == 403
    assert app.post_label({"id": "r0", "label": "incorrect"}, token="not-the-token")[0] == 403
    status, _, _ = app.post_label({"id": "r0", "label": "incorrect"}, token="t\u00e9l\u00e9")  # latin-1 on the wire
    assert status == 403
    assert labels_now(app.session) == before
    token = app.csrf()
    status, _, body = app.post_label({"id": "r0", "label": "correct"}, token)
    assert status == 200, body
    assert json.loads(body)["labeled"] == 2
    assert labels_now(app.session) == before + [("r0", "correct")]
    # without Origin (a non-browser client of the same user) the token alone suffices
    assert app.post_label({"id": "r1", "label": "skip"}, token, headers={"Origin": None})[0] == 200


def test_bodies_over_a_megabyte_are_refused(app):
    token = app.csrf()
    big = json.dumps({"id": "r0", "label": "correct", "pad": "x" * (1 << 20)}).encode()
    before = labels_now(app.session)
    assert app.post_label(big, token)[0] == 413
    assert app.post_label(big, token, chunked=True)[0] == 413  # no Content-Length to go by
    assert app.post_label(big)[0] == 413  # refused on its length, before anything is read
    assert labels_now(app.session) == before


@pytest.mark.parametrize("body", [b"{not json", b"", b"[1, 2]", b'"correct"', b"\xff\xfe{}",
                                  b'{"id": 3, "label": "correct"}', b'{"id": ["r0"], "label": "correct"}',
                                  b'{"id": {"a": 1}, "label": "correct"}', b'{"id": "r0", "label": ["correct"]}',
                                  b'{"id": "r0"}', b'{"id": "r0", "label": "maybe"}'])
def test_malformed_bodies_are_400_not_500(app, body):
    token = app.csrf()
    before = labels_now(app.session)
    status, _, _ = app.post_label(body, token)
    assert status == 400, (body, status)
    assert labels_now(app.session) == before


def test_every_answer_forbids_framing_and_foreign_scripts(app):
    for method, path, host in (("GET", "/", None), ("GET", "/api/queue", None), ("GET", "/static/app.js", None),
                               ("GET", "/video/r0", None), ("GET", "/nope", None),
                               ("GET", "/", f"{EVIL}:{app.port}"), ("POST", "/api/label", None)):
        status, headers, body = app.request(method, path, b"{}" if method == "POST" else None, host=host)
        assert headers.get("x-frame-options") == "DENY", (path, status)
        csp = headers.get("content-security-policy", "")
        assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp, (path, csp)
        assert "'unsafe-inline'" not in csp
    # the CSP forbids inline script, so the page must have none
    html = app.request("GET", "/")[2].decode()
    assert re.findall(r"<script(?![^>]*\bsrc=)[^>]*>", html) == []
    assert re.search(r"<[^>]+\son[a-z]+\s*=", html) is None  # no inline event handlers either


def test_beyond_loopback_the_access_token_is_checked_without_crashing(tmp_path):
    """Bound to a wildcard address, every request needs the printed token; a token that
    is not ASCII (query or header) is a wrong token, 403, not a TypeError and a 500."""
    running = Running(make_session(tmp_path, token="printed-token-0123456789"), host="0.0.0.0")
    try:
        assert running.request("GET", "/api/queue")[0] == 403
        assert running.request("GET", "/api/queue?token=wrong")[0] == 403
        assert running.request("GET", "/api/queue?token=%C3%A9t%C3%A9")[0] == 403
        assert running.request("GET", "/api/queue?token=%FF")[0] == 403
        assert running.request("GET", "/api/queue", headers={"X-Annotator-Token": "\u00e9t\u00e9"})[0] == 403
        assert running.request("GET", "/api/queue", headers={"Cookie": "annotator_token=\u00e9"})[0] == 403
        status, headers, _ = running.request("GET", "/api/queue?token=printed-token-0123456789")
        assert status == 200 and "samesite=strict" in headers.get("set-cookie", "").lower()
        # the access token does not stand in for the page's session token on a POST
        access = {"X-Annotator-Token": "printed-token-0123456789"}
        assert running.post_label({"id": "r0", "label": "correct"}, headers=access)[0] == 403
        token = running.csrf("/?token=printed-token-0123456789")
        assert running.post_label({"id": "r0", "label": "correct"}, token, headers=access)[0] == 200
        assert running.post_label({"id": "r0", "label": "correct"}, token)[0] == 403  # and vice versa
    finally:
        running.close()
