"""A loopback HTTP server for a folder, with byte ranges (so downloads can resume)."""
from __future__ import annotations

import os
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


class _Handler(SimpleHTTPRequestHandler):
    status_for: dict[str, int] = {}
    """Paths answered with a fixed HTTP status (e.g. 429) instead of a file: failure tests."""
    hits: dict[str, int] = {}

    def log_message(self, *args):  # quiet: tests and the demo print their own lines
        pass

    def guess_type(self, path):
        if str(path).endswith(".vtt"):
            return "text/vtt"
        return super().guess_type(path)

    def send_head(self):
        path_only = self.path.split("?", 1)[0]
        self.hits[path_only] = self.hits.get(path_only, 0) + 1
        if path_only in self.status_for:
            self.send_error(self.status_for[path_only])
            return None
        rng = self.headers.get("Range")
        path = Path(self.translate_path(self.path))
        if not rng or not rng.startswith("bytes=") or not path.is_file():
            return super().send_head()
        size = path.stat().st_size
        start_text, _, end_text = rng[6:].partition("-")
        start = int(start_text or 0)
        end = min(int(end_text) if end_text else size - 1, size - 1)
        if start >= size:
            self.send_error(416, "Requested Range Not Satisfiable")
            return None
        fh = open(path, "rb")
        fh.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(str(path)))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        self._remaining = end - start + 1
        return fh

    def copyfile(self, source, outputfile):
        remaining = getattr(self, "_remaining", None)
        if remaining is None:
            return super().copyfile(source, outputfile)
        while remaining > 0:
            chunk = source.read(min(65536, remaining))
            if not chunk:
                break
            outputfile.write(chunk)
            remaining -= len(chunk)


class LoopbackServer:
    """``with LoopbackServer(folder) as url: ...`` serves folder on 127.0.0.1, a free port."""

    def __init__(self, folder: str | os.PathLike, host: str = "127.0.0.1", port: int = 0,
                 status_for: dict[str, int] | None = None):
        handler = type("Handler", (_Handler,), {"status_for": dict(status_for or {}), "hits": {}})
        self.handler = handler
        self.httpd = ThreadingHTTPServer((host, port), partial(handler, directory=str(folder)))
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    def __enter__(self) -> str:
        self.thread.start()
        return self.url

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
