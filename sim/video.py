"""Demo drone videos: shots rendered along camera paths, joined by hard cuts, H.264 mp4,
a WebVTT caption track and the ground-truth poses of every frame."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from poses.quaternion import from_matrix
from sim.paths import Shot, shot_poses
from sim.world import Camera, Renderer, Terrain


@dataclass
class Caption:
    start_s: float
    end_s: float
    text: str


@dataclass
class DemoVideo:
    name: str
    title: str
    shots: list[Shot]
    captions: list[Caption] = field(default_factory=list)
    fps: int = 24
    width: int = 640
    height: int = 360
    seed: int = 0


def write_vtt(path: Path, captions: list[Caption]) -> None:
    def ts(s: float) -> str:
        return f"{int(s // 3600):02d}:{int(s % 3600 // 60):02d}:{s % 60:06.3f}"
    lines = ["WEBVTT", "Kind: captions", "Language: en", ""]
    for c in captions:
        lines += [f"{ts(c.start_s)} --> {ts(c.end_s)}", c.text, ""]
    path.write_text("\n".join(lines))


def render_video(spec: DemoVideo, out_dir: Path, truth_dir: Path) -> dict:
    """Write ``<name>.mp4``, ``<name>.en.vtt`` into out_dir and ``<name>.json`` (ground truth)
    into truth_dir. Returns the ground truth."""
    import av

    out_dir.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    terrain = Terrain(seed=spec.seed)
    camera = Camera(spec.width, spec.height)
    renderer = Renderer(terrain, camera)
    frames, cuts, index = [], [], 0
    tmp = out_dir / f".{spec.name}.mp4.tmp"
    with av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(spec.fps, 1))
        stream.width, stream.height, stream.pix_fmt = spec.width, spec.height, "yuv420p"
        stream.options = {"crf": "16", "preset": "veryfast",
                          "x264-params": f"keyint={2 * spec.fps}:min-keyint={spec.fps}:bframes=0"}
        for shot_index, shot in enumerate(spec.shots):
            cuts.append(index)
            for R_cw, center in shot_poses(shot, terrain, spec.fps):
                image = renderer.render(R_cw, center, shot.palette)
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts = index
                for packet in stream.encode(frame):
                    container.mux(packet)
                R = R_cw.T  # world→camera, COLMAP convention
                frames.append({"frame": index, "t": index / spec.fps, "shot": shot_index,
                               "qvec": from_matrix(R).round(9).tolist(),
                               "tvec": (-R @ center).round(6).tolist(),
                               "center": center.round(6).tolist()})
                index += 1
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(out_dir / f"{spec.name}.mp4")
    if spec.captions:
        write_vtt(out_dir / f"{spec.name}.en.vtt", spec.captions)
    truth = {"name": spec.name, "fps": spec.fps, "width": spec.width, "height": spec.height,
             "K": camera.K().round(6).tolist(), "cuts_frames": cuts[1:],
             "cuts_seconds": [c / spec.fps for c in cuts[1:]],
             "shots": [asdict(s) for s in spec.shots],
             "convention": "world->camera (COLMAP): x_cam = R(qvec) x_world + tvec; qvec = (w,x,y,z)",
             "frames": frames}
    (truth_dir / f"{spec.name}.json").write_text(json.dumps(truth))
    return truth


def write_page(out_dir: Path, spec: DemoVideo) -> Path:
    track = (f'<track kind="captions" src="{spec.name}.en.vtt" srclang="en" label="English">'
             if spec.captions else "")
    page = out_dir / f"{spec.name}.html"
    page.write_text(f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{spec.title}</title></head>
<body><h1>{spec.title}</h1>
<video controls width="{spec.width}"><source src="{spec.name}.mp4" type="video/mp4">{track}</video>
</body></html>
""")
    return page


def render_frames_noise(path: Path, n: int = 8) -> None:
    """A file named .mp4 that is no video at all (random bytes): the corrupt-download case."""
    rng = np.random.default_rng(0)
    path.write_bytes(b"\x00\x00\x00\x18ftypmp42" + rng.bytes(4096 * n))


def accuracy_against(trajectory_path: str | Path, truth: dict) -> dict:
    """ATE and rotation error of an sfm trajectory table against rendered ground truth
    (frames matched by video frame index)."""
    from poses.align import trajectory_error
    from poses.io import read_trajectory_table
    from poses.quaternion import camera_from_colmap, to_matrix

    table = read_trajectory_table(trajectory_path)
    frames = {f["frame"]: f for f in truth["frames"]}
    keep = [k for k in range(len(table["t"])) if table["has_pose"][k] and int(table["video_frame"][k]) in frames]
    gt = [frames[int(table["video_frame"][k])] for k in keep]
    gt_centers, gt_q = camera_from_colmap([g["qvec"] for g in gt], [g["tvec"] for g in gt])
    return trajectory_error(table["centers"][keep], to_matrix(table["quats"][keep]),
                            np.array([g["center"] for g in gt]), to_matrix(gt_q))
