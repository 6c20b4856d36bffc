from __future__ import annotations

import http.client
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))


class AnnotateServer:
    """``pipeline annotate ARGS`` (the labeling tool, or ``--compare``) in a subprocess, on a
    free port; the URL is read from what it prints."""

    def __init__(self, *args):
        self.proc = subprocess.Popen([sys.executable, "-m", "app.cli", "annotate", "--port", "0",
                                      "--annotator", "tester", *map(str, args)],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines = []
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith("open "):
                self.url = line.split()[1]
                break
        else:
            raise AssertionError(f"annotate {' '.join(map(str, args))} did not start: " + "".join(self.lines))
        m = re.match(r"http://(\[?[^\]/]+\]?):(\d+)/", self.url)
        self.host, self.port = m.group(1).strip("[]"), int(m.group(2))

    def request(self, method, path, body=None, headers=None, host=None):
        conn = http.client.HTTPConnection(host or self.host, self.port, timeout=10)
        conn.request(method, path, body, headers or {})  # sent as is: no client-side path normalisation
        response = conn.getresponse()
        return response.status, response.read()

    def get(self, path, host=None):
        return self.request("GET", path, host=host)

    def close(self):
        self.proc.terminate()
        self.proc.wait(timeout=10)


def shared(*parts: str) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared test data not found: {path} (CI lays ../shared beside the clone)")
    return path


@pytest.fixture(scope="session")
def tiny_site(tmp_path_factory):
    """Small demo videos (rendered once per test session) and their pages."""
    from sim.paths import Shot
    from sim.video import Caption, DemoVideo, render_frames_noise, render_video, write_page

    root = tmp_path_factory.mktemp("site")
    site, truth = root / "site", root / "truth"
    videos = [
        DemoVideo("two-shots", "Cinematic drone footage: two shots",
                  shots=[Shot("flyover", 2.5, "meadow", origin=(-150, -100), heading_deg=30),
                         Shot("reveal", 2.0, "alpine", origin=(40, -160), heading_deg=80)],
                  captions=[Caption(0.0, 4.5, "[Music]"), Caption(0.5, 1.5, "Hi everyone, welcome back!")],
                  fps=12, width=160, height=96, seed=1),
        DemoVideo("no-captions", "Drone over the desert",
                  shots=[Shot("orbit", 2.0, "desert", origin=(120, 80))],
                  fps=12, width=160, height=96, seed=2),
    ]
    for video in videos:
        render_video(video, site, truth)
        write_page(site, video)
    render_frames_noise(site / "broken.mp4")
    (site / "broken.html").write_text(
        '<html><head><title>Broken</title></head><body><video><source src="broken.mp4" '
        'type="video/mp4"></video></body></html>')
    return site


@pytest.fixture
def server(tiny_site):
    from sim.server import LoopbackServer

    with LoopbackServer(tiny_site) as url:
        yield url


@pytest.fixture
def local_videos(tmp_path):
    """Copies of the real test video under different names (distinct sources, same content)."""
    src = shared("shots", "testvideo.mp4")

    def make(n: int) -> list[str]:
        paths = []
        for i in range(n):
            dst = tmp_path / "videos" / f"clip{i}.mp4"
            dst.parent.mkdir(exist_ok=True)
            shutil.copy(src, dst)
            paths.append(str(dst))
        return paths

    return make


@pytest.fixture(scope="session")
def flight(tmp_path_factory):
    """A 3-second drone flyover at 640x360, 15 fps, with its ground truth."""
    from sim.paths import Shot
    from sim.video import DemoVideo, render_video

    root = tmp_path_factory.mktemp("flight")
    spec = DemoVideo("flyover", "flyover", shots=[Shot("flyover", 3.0, "meadow", origin=(-150, -100),
                                                       heading_deg=30)], fps=15, width=640, height=360, seed=1)
    truth = render_video(spec, root / "site", root / "truth")
    return root / "site" / "flyover.mp4", truth
