"""Optional high-fidelity RGB by Blender Cycles (CPU) for the same scenes, behind a flag.

    DroneEnv(EnvConfig(backend="blender", blender_samples=1))
    pipeline evaluate ... --backend blender --samples 1

Why a separate process: ``bpy`` from PyPI (on Python 3.11 pip offers ≤ 5.0.1) is built
against numpy < 2 and takes ≈ 0.5 s to import; the project runs numpy 2. So Blender runs
in a worker process (``sim/blender_worker.py``) with its own ``sys.path``: set
``DRONEMOTION_BPY_PATH`` to the folders that hold ``bpy`` (and a numpy < 2), e.g.

    pip install --target ~/.cache/dronemotion-bpy bpy==5.0.1 "numpy<2"
    export DRONEMOTION_BPY_PATH=~/.cache/dronemotion-bpy

Without it the worker tries the project's own interpreter. The worker builds the scene
once (per-vertex colours, a sun, a sky-coloured world, persistent data) and renders each
requested pose with Cycles at a few samples, no denoiser, "Standard" view transform.
Depth stays the Embree ray cast of the same mesh (exact, and Cycles' depth pass would
need multilayer EXR). SIM-NOTES measured 0.17–0.25 s per frame at 1 spp, 0.65–0.87 s
at 4 spp; an episode of 30 frames takes 5–20 s.

``blender_status()`` says why Blender is unusable (None when it is usable); tests and the
CLI skip or refuse with that message.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from sim.scenes import Scene
from sim.world import Camera

BPY_PATH_ENV = "DRONEMOTION_BPY_PATH"
WORKER = Path(__file__).with_name("blender_worker.py")
INSTALL_HINT = (f"pip install --target DIR bpy==5.0.1 'numpy<2' (Python 3.11 gets bpy ≤ 5.0.1; it needs numpy < 2, "
                f"so keep it out of the project's venv) and set {BPY_PATH_ENV}=DIR")


def _environment() -> dict:
    env = dict(os.environ)
    extra = os.environ.get(BPY_PATH_ENV, "")
    if extra:
        env["PYTHONPATH"] = os.pathsep.join([extra, env.get("PYTHONPATH", "")]).strip(os.pathsep)
    env.setdefault("BLENDER_USER_RESOURCES", str(Path(tempfile.gettempdir()) / "dronemotion-blender-user"))
    return env


@lru_cache(maxsize=1)
def blender_status() -> str | None:
    """None when a worker can ``import bpy`` with Cycles; else a message saying what to do."""
    probe = ("import bpy, numpy; bpy.context.scene.render.engine = 'CYCLES'; "
             "print('@@', bpy.app.version_string, bpy.context.scene.render.engine)")
    try:
        out = subprocess.run([sys.executable, "-c", probe], env=_environment(), capture_output=True, text=True,
                             timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"Blender backend unavailable ({exc}); {INSTALL_HINT}"
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("@@")), None)
    if out.returncode != 0 or line is None or not line.endswith("CYCLES"):
        reason = (out.stderr.strip().splitlines() or ["no bpy"])[-1]
        return f"Blender backend unavailable: {reason}; {INSTALL_HINT}"
    return None


class BlenderRenderer:
    """RGB frames of one scene by a Blender worker process (one per scene; ``close`` it)."""

    def __init__(self, scene: Scene, samples: int = 1, threads: int = 1, sun=(0.4, -0.3, 0.85),
                 sun_strength: float = 2.6, sky_strength: float = 0.6):
        status = blender_status()
        if status:
            raise RuntimeError(status)
        self._tmp = tempfile.TemporaryDirectory(prefix="dm-blender-")
        npz = Path(self._tmp.name) / "scene.npz"
        sun = np.asarray(sun, float) / np.linalg.norm(sun)
        np.savez(npz, vertices=scene.vertices, faces=scene.faces, colors=scene.colors,
                 sky_horizon=np.asarray(scene.sky[0]), sun=sun, sun_strength=sun_strength, sky_strength=sky_strength)
        self._proc = subprocess.Popen([sys.executable, str(WORKER), str(npz), str(threads), str(samples)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                      text=True, env=_environment())
        self._expect("@@ready")
        self._count = 0

    def _expect(self, prefix: str) -> str:
        for line in self._proc.stdout:
            if line.startswith("@@"):
                if line.startswith(prefix):
                    return line[len(prefix):].strip()
                raise RuntimeError(f"Blender worker: {line[2:].strip()}")
        raise RuntimeError(f"Blender worker exited (status {self._proc.wait()})")

    def render(self, R_cw: np.ndarray, center: np.ndarray, camera: Camera) -> np.ndarray:
        """(H, W, 3) uint8 RGB from Cycles."""
        import cv2

        self._count += 1
        out = str(Path(self._tmp.name) / f"frame{self._count % 2}.png")
        request = {"R": np.asarray(R_cw, float).tolist(), "c": np.asarray(center, float).tolist(),
                   "width": camera.width, "height": camera.height, "hfov_deg": camera.hfov_deg, "out": out}
        self._proc.stdin.write(json.dumps(request) + "\n")
        self._proc.stdin.flush()
        path = self._expect("@@ok")
        image = cv2.imread(path, cv2.IMREAD_COLOR)
        return np.ascontiguousarray(image[:, :, ::-1])

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        self._tmp.cleanup()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
