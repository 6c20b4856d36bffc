"""Interop with the authors' release (hou-yz/dvgformer): its DroneMotion-99k HDF5 → our final
manifest (``app/import_release.py``), its DVGFormer checkpoint → our model (``train/release.py``).

Neither file can be downloaded here, so the tests write small fixtures in the release's
exact layout: an HDF5 whose members are files' bytes as uint8 datasets, trajectory CSVs
with the 27 columns its loader indexes, a state dict built from modules with the release's
attribute structure (``ReleaseLikeDVGFormer``: the same names and shapes, a real
``transformers.GPT2Model``), saved in bfloat16 as its ``train.py`` builds the model.
"""
from __future__ import annotations

import dataclasses
import json
import struct

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

import app.import_release as release
import train.testing
from app.cli import main
from dataset.export import dataset_statistics, export_state
from dataset.schema import TRAJECTORY_COLUMNS
from pipeline.sources import expand_sources
from poses.io import read_tum
from stages.scrape import safe_id
from train.checkpoint import read_checkpoint
from train.data import Manifest, Normalizer
from train.model import DVGFormer, DVGFormerConfig
from train.release import (RELEASE_ACTION_AVG, RELEASE_ACTION_STD, RELEASE_STATE_AVG, RELEASE_STATE_STD,
                           RELEASE_TRAIN_PY_CONFIG, load_release_checkpoint)

h5py = pytest.importorskip("h5py")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


# ---------------------------------------------------------------- the HDF5 fixture
def ry(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


WORLD_R = Rotation.from_euler("xyz", [25, -40, 110], degrees=True).as_matrix()
WORLD_C = np.array([3.0, -7.0, 12.0])


def yawing_path(n: int, step: float, yaw: float):
    """A camera flying forward (its +z, COLMAP axes) ``step`` units a frame while turning
    ``yaw`` rad a frame about its own y axis, placed in an arbitrary world frame: centres
    and camera→world quaternions (w, x, y, z), as the release's CSV holds them."""
    R = [WORLD_R @ ry(yaw * k) for k in range(n)]
    C = [WORLD_C]
    for k in range(n - 1):
        C.append(C[-1] + step * R[k] @ np.array([0.0, 0.0, 1.0]))
    return np.array(C), np.array([wxyz(r) for r in R])


def wobbly_path(n: int, seed: int):
    rng = np.random.default_rng(seed)
    C = np.cumsum(rng.normal([0.1, 0.0, 0.5], 0.05, (n, 3)), 0)
    q = np.array([wxyz(Rotation.from_euler("y", 0.01 * k + rng.normal(0, 0.002)).as_matrix()) for k in range(n)])
    return C, q


def release_csv(first_frame: int, smoothed, measured=None, multiplier: float = 2.5, columns: int = 27,
                numbers=None) -> bytes:
    """A trajectory CSV in the release's layout (``# coord_multiplier``, a header, then
    frame name, measured tvec qvec v ω, estimated tvec qvec v ω)."""
    C, q = smoothed
    Cm, qm = measured if measured is not None else smoothed
    n = len(C)
    numbers = list(range(first_frame, first_frame + n)) if numbers is None else numbers
    v = np.vstack([np.diff(C, axis=0), np.zeros((1, 3))])
    lines = [f"# {multiplier}", ",".join(["image"] + [f"c{k}" for k in range(1, columns)])]
    for k in range(n):
        values = [*Cm[k], *qm[k], *v[k], 0, 0, 0, *C[k], *q[k], *v[k], 0, 0, 0][:columns - 1]
        lines.append(",".join([f"frame{numbers[k]:04d}.jpg"] + [repr(float(x)) for x in values]))
    return ("\n".join(lines) + "\n").encode()


def cameras_bin(f: float) -> bytes:
    """COLMAP cameras.bin with one SIMPLE_RADIAL camera (model 2: f, cx, cy, k)."""
    return struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 2, 640, 360) + struct.pack("<4d", f, 320, 180, 0.01)


def put(group, name: str, data: bytes) -> None:
    group.create_dataset(name, data=np.frombuffer(data, dtype=np.uint8))  # the release's way


SCENES = b",start,end\n00001_0,00:00:02.000,00:00:12.000\n00002_0,0 days 00:00:20.5,0 days 00:00:30\n"
KNOWN = dict(n=40, step=0.37, yaw=0.02, first=4)


def write_release_h5(path):
    with h5py.File(path, "w") as h5:
        a = h5.create_group("vidA0000001")
        put(a, "data.json", json.dumps({"title": "Epic FPV dive", "description": "mountain", "width": 1920,
                                        "height": 1080, "resolution": "1920x1080"}).encode())
        put(a, "scenes_updated.csv", SCENES)
        put(a, "scene00001_0-recons0-score1.csv",
            release_csv(KNOWN["first"], yawing_path(KNOWN["n"], KNOWN["step"], KNOWN["yaw"]), wobbly_path(KNOWN["n"], 9)))
        put(a, "scene00001_0-recons0-colmap/cameras.bin", cameras_bin(812.5))
        put(a, "scene00002_0-recons1-score1.csv", release_csv(1, wobbly_path(23, 1)))
        put(a, "scene00002_0-recons0-score0.csv", release_csv(1, wobbly_path(23, 2)))  # skipped, as the release
        put(a, "scene00001_0-recons2-score1_invalid.csv", release_csv(1, wobbly_path(23, 3)))  # skipped
        b = h5.create_group("vidB0000002")  # no data.json: fpv, width, height unknown
        put(b, "scenes_updated.csv", SCENES)
        nan_path = wobbly_path(30, 4)
        nan_path[0][7, 1] = np.nan
        put(b, "scene00001_0-recons0-score1.csv", release_csv(1, nan_path))
        put(b, "scene00001_0-recons1-score1.csv", release_csv(1, wobbly_path(30, 5), columns=20))
        put(b, "scene00002_0-recons0-score1.csv", release_csv(16, wobbly_path(16, 6)))  # the good one
        put(b, "scene00009_0-recons0-score1.csv", release_csv(1, wobbly_path(20, 7)))  # scene not in the table
        put(b, "scene00002_0-recons3-score1.csv",  # frame 6 missing
            release_csv(1, wobbly_path(12, 8), numbers=[1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12, 13]))
        c = h5.create_group("-vidC000003")  # no scenes_updated.csv: no time range
        put(c, "scene00001_0-recons0-score1.csv", release_csv(1, wobbly_path(20, 10)))
    return path


@pytest.fixture(scope="module")
def h5_file(tmp_path_factory):
    return write_release_h5(tmp_path_factory.mktemp("release") / "dataset_mini.h5")


@pytest.fixture(scope="module")
def imported(h5_file, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("work")
    summary = release.import_release(h5_file, workdir, log=lambda *a: None)
    return workdir, summary


def frames_of(workdir, trajectory_id):
    table = pq.read_table(workdir / "dataset" / "frames").to_pandas()
    return table[table.trajectory_id == trajectory_id].sort_values("frame")


# ---------------------------------------------------------------- the import
def test_a_known_path_comes_out_in_our_conventions(imported):
    workdir, summary = imported
    tid = "release-vidA0000001-scene00001_0-recons0"
    f = frames_of(workdir, tid)
    n, yaw = KNOWN["n"], KNOWN["yaw"]
    assert len(f) == n
    # positions: R0ᵀ(C − C0) scaled to mean speed 1 = the forward steps in the first camera's frame
    headings = np.array([[np.sin(yaw * k), 0, np.cos(yaw * k)] for k in range(n - 1)])
    expected = np.vstack([np.zeros(3), np.cumsum(headings, 0)])
    np.testing.assert_allclose(f[["x", "y", "z"]].to_numpy(), expected, atol=1e-9)
    # orientation: q0⁻¹ ⊗ q, a turn of yaw·k about the camera's y axis
    q = np.array([[np.cos(yaw * k / 2), 0, np.sin(yaw * k / 2), 0] for k in range(n)])
    np.testing.assert_allclose(f[["qw", "qx", "qy", "qz"]].to_numpy(), q, atol=1e-9)
    # local motions: straight ahead (+z, COLMAP's forward) at speed 1, turning about +y
    motion = f[list(release.MOTION_COLUMNS)].to_numpy()
    np.testing.assert_allclose(motion[:-1], np.tile([0, 0, 1, 0, yaw, 0], (n - 1, 1)), atol=1e-9)
    assert np.isnan(motion[-1]).all()  # the last frame has no next one
    # times: frame N of the scene's 15-fps extraction at scene start + (N − 1)/15
    np.testing.assert_allclose(f["video_time_s"].to_numpy(), 2.0 + (KNOWN["first"] - 1 + np.arange(n)) / 15)
    np.testing.assert_allclose(f["t"].to_numpy(), np.arange(n) / 15)
    # 3-fps image slots kept, the images themselves missing
    slots = f["image_index"].to_numpy()
    assert list(np.flatnonzero(~np.isnan(slots))) == list(range(0, n, 5))
    assert f["image_sha256"].isna().all() and f["image_path"].isna().all()

    t = pq.read_table(workdir / "dataset" / "trajectories.parquet").to_pandas().set_index("trajectory_id")
    row = t.loc[tid]
    assert row.video_id == safe_id("Youtube-vidA0000001") == "Youtube-vidA0000001"  # the scrape stage's id
    assert row.clip_id == "vidA0000001/scene00001_0" and row.source == "release"
    assert row.start_time_s == pytest.approx(2.0 + 3 / 15) and row.trajectory_duration_s == pytest.approx(n / 15)
    assert row.num_frames == n and row.num_images == 8
    assert row.scale == pytest.approx(1 / KNOWN["step"]) and row.max_speed_ratio == pytest.approx(1.0)
    assert row.fpv and row.width == 1920 and row.height == 1080 and row.focal_px == 812.5
    assert np.isnan(row.ukf_score)  # the release keeps a 0/1 flag, not the filter's distance
    assert t.loc["release-vidB0000002-scene00002_0-recons0"].fpv is None  # no data.json: unknown
    # the TUM copy is the same path
    times, centers, quats = read_tum(workdir / "dataset" / "tum" / f"{tid}.txt")
    np.testing.assert_allclose(centers, expected, atol=1e-5)


def test_measured_poses_are_the_first_columns(h5_file, tmp_path):
    # sorted: -vidC000003 (no scene table) first, then vidA…'s known path
    release.import_release(h5_file, tmp_path, limit=2, poses="measured", log=lambda *a: None)
    f = frames_of(tmp_path, "release-vidA0000001-scene00001_0-recons0")
    C, q = wobbly_path(KNOWN["n"], 9)
    R0 = Rotation.from_quat(q[0, [1, 2, 3, 0]]).as_matrix()
    relative = (C - C[0]) @ R0
    expected = relative / np.linalg.norm(np.diff(C, axis=0), axis=1).mean()
    np.testing.assert_allclose(f[["x", "y", "z"]].to_numpy(), expected, atol=1e-9)


def test_bad_trajectories_are_named_counted_and_skipped(imported):
    workdir, summary = imported
    assert summary["trajectories"] == 3 and summary["videos"] == 2
    assert summary["skipped"] == {"score 0 (the release's loader skips it)": 1,
                                  "_invalid (the release's loader skips it)": 1}
    problems = {p["trajectory"]: p["error"] for p in json.loads((workdir / "dataset" / "problems.json").read_text())}
    assert summary["problems"] == len(problems) == 5
    expect = {"vidB0000002/scene00001_0-recons0-score1.csv": "NaN or infinite smoothed pose at row 7",
              "vidB0000002/scene00001_0-recons1-score1.csv": "has 20 columns",
              "vidB0000002/scene00009_0-recons0-score1.csv": "scene '00009_0' is not in",
              "vidB0000002/scene00002_0-recons3-score1.csv": "frames not consecutive",
              "-vidC000003/scene00001_0-recons0-score1.csv": "has no scenes_updated.csv"}
    for name, cause in expect.items():
        assert cause in problems[name], (name, problems[name])
    text = release_csv(1, wobbly_path(3, 0)).decode().splitlines()
    fields = text[3].split(",")
    text[3] = ",".join(fields[:5] + ["abc"] + fields[6:])
    with pytest.raises(release.ReleaseError, match=r"x.csv: row 1 \(frame0002.jpg\): not a number: 'abc'"):
        release.parse_reconstruction("\n".join(text).encode(), "x.csv")
    stats = json.loads((workdir / "dataset" / "stats.json").read_text())
    assert stats["problems"] == 5 and stats["source"] == "release" and stats["images_missing"] == stats["images"]


def test_the_manifest_is_one_our_readers_take(imported):
    workdir, _ = imported
    dataset = workdir / "dataset"
    assert export_state(workdir) is None and dataset.is_symlink()
    # the streamed statistics are dataset_statistics' own
    trajectories = pq.read_table(dataset / "trajectories.parquet")
    frames = [pq.read_table(p) for p in sorted((dataset / "frames").glob("*.parquet"))]
    whole = dataset_statistics(trajectories, frames)
    streamed = json.loads((dataset / "stats.json").read_text())
    assert whole["motion_columns"] == streamed["motion_columns"] and len(whole) > 10
    for key, value in whole.items():
        if key != "motion_columns":
            assert streamed[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    columns = trajectories.column_names
    assert columns == [c for c in TRAJECTORY_COLUMNS if c in columns] and "source" in columns
    # training's reader takes it, and the trainer refuses to train on frames without images
    m = Manifest(dataset)
    assert len(m) == 3 and m.n_frames.sum() == 40 + 23 + 16 and len(m.image_sha256) == 0
    from train.trainer import Trainer, load_config
    with pytest.raises(ValueError, match="images are missing"):
        Trainer(dataset, workdir / "run", load_config(None, ["backbones=tiny", "progress=false"])).setup()
    # the sources list feeds `pipeline run` (one YouTube URL per imported video)
    urls = expand_sources([str(workdir / "release-sources.txt")])
    assert urls == ["https://www.youtube.com/watch?v=vidA0000001", "https://www.youtube.com/watch?v=vidB0000002"]
    assert (dataset / "sources.txt").read_text() == (workdir / "release-sources.txt").read_text()
    items = json.loads((dataset / "items.json").read_text())
    assert {t["release"] for t in items["trajectories"]} >= {"vidA0000001/scene00001_0-recons0-score1.csv"}
    assert not (workdir / ".release-import").exists()


def test_an_interrupted_import_keeps_the_old_dataset_and_resumes(h5_file, tmp_path, monkeypatch):
    release.import_release(h5_file, tmp_path, limit=2, log=lambda *a: None)
    old = (tmp_path / "dataset" / "VERSION").read_text()
    monkeypatch.setattr(release, "TRAJECTORIES_PER_PART", 2)  # 8 entries: 4 parts
    real_convert, calls = release.convert_trajectory, []

    def killed_at_the_fifth(*args):
        calls.append(args[1].path)
        if len(calls) == 5:  # the first trajectory of the third part
            raise KeyboardInterrupt  # as a kill would, mid-part
        return real_convert(*args)

    monkeypatch.setattr(release, "convert_trajectory", killed_at_the_fifth)
    with pytest.raises(KeyboardInterrupt):
        release.import_release(h5_file, tmp_path, log=lambda *a: None)
    work = next((tmp_path / ".release-import").iterdir())
    assert sorted(p.name for p in work.iterdir() if not p.name.startswith(".tmp-")) == ["part-00000", "part-00001"]
    assert any(p.name.startswith(".tmp-part-00002") for p in work.iterdir())  # the half part, never renamed
    assert (tmp_path / "dataset" / "VERSION").read_text() == old  # the old export, whole
    assert export_state(tmp_path) is None and len(Manifest(tmp_path / "dataset")) == 1
    monkeypatch.setattr(release, "convert_trajectory", real_convert)
    real_part, parts = release.write_part, []
    monkeypatch.setattr(release, "write_part", lambda *a: parts.append(a[3].name) or real_part(*a))
    summary = release.import_release(h5_file, tmp_path, log=lambda *a: None)
    assert summary["parts_reused"] == 2 and parts == ["part-00002", "part-00003"]
    assert summary["trajectories"] == 3 and summary["problems"] == 5
    assert (tmp_path / "dataset" / "VERSION").read_text() != old and len(Manifest(tmp_path / "dataset")) == 3
    # the same import again is a no-op
    assert release.import_release(h5_file, tmp_path, log=lambda *a: None)["version"] == summary["version"]
    assert parts == ["part-00002", "part-00003"]


def test_the_cli(h5_file, tmp_path, capsys):
    assert main(["import-release", str(h5_file), "--workdir", str(tmp_path / "w"), "--limit", "3"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["trajectories"] == 2 and summary["problems"] == 1 and (tmp_path / "w" / "dataset" / "trajectories.parquet").is_file()
    (tmp_path / "not.h5").write_text("hello")
    assert main(["import-release", str(tmp_path / "not.h5"), "--workdir", str(tmp_path / "x")]) == 2
    assert "cannot open it as an HDF5 file" in capsys.readouterr().err
    assert main(["import-release", str(tmp_path / "missing.h5"), "--workdir", str(tmp_path / "x")]) == 2


# ---------------------------------------------------------------- the checkpoint fixture
class Stub(nn.Module):
    """Stand-in for a frozen backbone: a few tensors under its prefix."""

    def __init__(self, *shapes):
        super().__init__()
        self.w = nn.ParameterList([nn.Parameter(torch.randn(s)) for s in shapes])


class ReleaseLikeDVGFormer(nn.Module):
    """The attribute structure of the release's ``DVGFormerModel.__init__``
    (src/models/modeling_dvgformer.py), so its state dict has the release's names and
    shapes; the frozen DINOv2 / Depth-Anything are stubs."""

    def __init__(self, d=48, n_layer=2, n_head=2, vision_dim=16, prepend=3, frames=30, tokens=52):
        from transformers import GPT2Config, GPT2Model

        super().__init__()
        self.boa_token_embed = nn.Parameter(torch.randn(d))
        self.pad_token_embed = nn.Parameter(torch.randn(d))
        self.in_frame_pe = nn.Embedding(tokens, d // 2)
        self.cross_frame_pe = nn.Embedding(frames, d // 2)
        self.prepend_pe = nn.Parameter(torch.randn(prepend, d))
        self.embed_quality = nn.Module()
        self.embed_quality.embed_quality = nn.Embedding(10, d)
        self.embed_drone_type = nn.Embedding(2, d)
        self.embed_img = nn.Module()
        self.embed_img.backbone = Stub((vision_dim, 3, 14, 14), (1, 4, vision_dim))
        self.embed_img.bottleneck = nn.Sequential(nn.AdaptiveAvgPool2d((5, 9)), nn.Conv2d(vision_dim, d, 1),
                                                  nn.GELU(), nn.Conv2d(d, d, 1))
        self.embed_img.depth_model = Stub((8, 3, 3), (8,))
        self.embed_img.depth_feat = nn.Sequential(nn.AdaptiveAvgPool2d((5, 9)), nn.Conv2d(1, d, 3, 1, 1), nn.GELU(),
                                                  nn.Conv2d(d, d, 3, 1, 1), nn.GELU(), nn.Conv2d(d, d, 3, 1, 1))
        mlp = lambda i: nn.Sequential(nn.Linear(i, d), nn.GELU(), nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.embed_state, self.embed_action = mlp(7), mlp(6)
        self.embed_ln = nn.LayerNorm(d)
        self.transformer = GPT2Model(GPT2Config(n_embd=d, n_layer=n_layer, n_head=n_head,
                                                n_positions=frames * tokens + 2))
        self.transformer.wpe.weight.data.zero_()
        self.predict_drone_type = nn.Sequential(nn.AdaptiveAvgPool2d((1, 1)), nn.Flatten(1), nn.Linear(vision_dim, d),
                                                nn.GELU(), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))
        self.predict_action = nn.Linear(d, 6)
        self.predict_stop = nn.Linear(d, 1)
        self.predict_next_state = nn.Linear(d, 7)
        self.predict_future_action = nn.Linear(d, 6 * 3)
        with torch.no_grad():  # away from the default init, so a copy is told apart from a fresh layer
            for p in self.parameters():
                p.add_(torch.randn_like(p) * 0.05)
            self.transformer.wpe.weight.zero_()

    def tokens(self, state, dino_map, depth_map, action):
        """The release's tokens of one frame (``_tokenize`` + the start of ``forward``):
        state (B, 7), dino_map (B, C, 12, 21), depth_map (B, 12, 21), action (B, 5, 6)."""
        s = (state - torch.tensor(RELEASE_STATE_AVG).float()) / torch.tensor(RELEASE_STATE_STD).float()
        a = (action - torch.tensor(RELEASE_ACTION_AVG).float()) / torch.tensor(RELEASE_ACTION_STD).float()
        image = self.embed_img.bottleneck(dino_map) + self.embed_img.depth_feat(depth_map[:, None])
        image = image.flatten(2).transpose(1, 2)  # rearrange 'b c h w -> b (h w) c'
        x = torch.cat([self.embed_state(s)[:, None], image, self.boa_token_embed.expand(len(s), 1, -1),
                       self.embed_action(a)], 1)
        x = self.embed_ln(x)
        pe = torch.stack([self.cross_frame_pe(torch.zeros(x.shape[1], dtype=torch.long)),
                          self.in_frame_pe(torch.arange(x.shape[1]))], -1).flatten(-2)
        return x + pe

    def release_forward(self, noise, drone_type, states, actions, dino_maps, depth_maps):
        """The release's ``DVGFormerModel.forward`` on a batch of real frames (training path:
        ``_tokenize`` then ``forward``; n_token_quality = 0, no padding), re-written from
        hou-yz/dvgformer src/models/modeling_dvgformer.py. noise (b, d), drone_type (b,),
        states (b, l, 1, 7) and actions (b, l, 5, 6) in manifest units, dino_maps
        (b, l, C, h, w) patch-token maps, depth_maps (b, l, H, W) raw Depth-Anything output
        → action_preds (b, l, 5, 6) in the release's normalised units."""
        b, l = states.shape[:2]
        n, d = 52, self.boa_token_embed.shape[0]
        s = (states - torch.tensor(RELEASE_STATE_AVG).float()) / torch.tensor(RELEASE_STATE_STD).float()
        a = (actions - torch.tensor(RELEASE_ACTION_AVG).float()) / torch.tensor(RELEASE_ACTION_STD).float()
        # ImageTokenizer.forward: bottleneck(features) + depth_feat(disparity), pooled, 'b c h w -> b (h w) c'
        feature = self.embed_img.bottleneck(dino_maps.flatten(0, 1))
        feature = feature + self.embed_img.depth_feat(depth_maps.flatten(0, 1).unsqueeze(1))
        feature = F.adaptive_avg_pool2d(feature, (5, 9))
        image_embeds = feature.flatten(2).transpose(1, 2).reshape(b, l, 45, d)
        state_embeds, action_embeds = self.embed_state(s), self.embed_action(a)
        boa_embeds = self.boa_token_embed.repeat(b, l, 1)
        stacked = torch.cat([state_embeds[:, :, :1], image_embeds, boa_embeds[:, :, None][:, :, :1],
                             action_embeds[:, :, :5]], 2).reshape(b, l * n, d)
        # token_types: 0 nothing, 1 next state, 2 action, 3 both
        token_types = torch.tensor([0] * 46 + [2] + [3] * 4 + [1]).repeat(l)[None].expand(b, -1)
        position_ids = torch.arange(l).repeat_interleave(n)[None].expand(b, -1)  # time_steps 'b l -> b (l n)'
        within_frame_pos = torch.arange(n).repeat(l)[None].expand(b, -1)
        # prepended one at a time in the order noise, quality (0 tokens), drone type
        for embed in (noise, self.embed_drone_type(drone_type)):
            stacked = torch.cat([embed[:, None][:, :1], stacked], 1)
            token_types = torch.cat([torch.zeros(b, 1, dtype=torch.long), token_types], 1)
        inputs_embeds = self.embed_ln(stacked)
        prepend_length = 2
        inputs_embeds[:, :prepend_length] += self.prepend_pe[:prepend_length]
        inputs_embeds[:, prepend_length:] += torch.stack([self.cross_frame_pe(position_ids),
                                                          self.in_frame_pe(within_frame_pos)], -1).flatten(-2)
        hidden = self.transformer(inputs_embeds=inputs_embeds, attention_mask=torch.ones(b, inputs_embeds.shape[1]),
                                  position_ids=torch.zeros(b, inputs_embeds.shape[1], dtype=torch.long))[0]
        pred_action_pos = (token_types == 2) | (token_types == 3)
        return self.predict_action(hidden[pred_action_pos]).view(b, l, -1, 6)

    def motion(self, hidden):
        """Predicted motions in manifest units (un-normalised as ``_reverse_states_actions``)."""
        return self.predict_action(hidden) * torch.tensor(RELEASE_ACTION_STD).float() + torch.tensor(
            RELEASE_ACTION_AVG).float()


RELEASE_CONFIG = {  # what config.json of a DVGFormerConfig(…) saved by save_pretrained holds (the keys we read)
    "model_type": "dvgformer", "vision_backbone": "dinov2_vits14_reg", "use_depth": True,
    "prediction_option": "iterative", "action_option": "dense", "motion_option": "local",
    "image_featmap_shape": [5, 9], "drone_types": [0, 1], "n_token_noise": 1, "n_token_quality": 0,
    "n_token_drone_type": 1, "n_token_state": 1, "n_token_boa": 1, "n_token_action": 1, "fps": 3,
    "max_model_frames": 150, "hidden_size": 48,
    "gpt2_config": {"n_embd": 48, "n_layer": 2, "n_head": 2, "activation_function": "gelu_new",
                    "layer_norm_epsilon": 1e-5},
}


def save_release(folder, module, config=RELEASE_CONFIG, fmt="safetensors"):
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to(torch.bfloat16).contiguous() for k, v in module.state_dict().items()}
    if fmt == "safetensors":
        from safetensors.torch import save_file

        save_file(state, str(folder / "model.safetensors"))
    else:
        torch.save(state, folder / "pytorch_model.bin")
    if config is not None:
        (folder / "config.json").write_text(json.dumps(config))
    return state


def ours(**kw):
    """Our model at the fixture's size, in the release's layout (what load_release_checkpoint needs)."""
    torch.manual_seed(0)
    return DVGFormer(DVGFormerConfig(**{"hidden_size": 48, "n_layer": 2, "n_head": 2, "dino_dim": 16,
                                        "dropout": 0.0, "release_layout": True, "residual_motion": False, **kw}))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(1)
    module = ReleaseLikeDVGFormer()
    folder = tmp_path_factory.mktemp("ckpt") / "DVGFormer"
    state = save_release(folder, module)
    module.load_state_dict({k: v.float() for k, v in state.items()})  # the module = what was saved (bf16)
    return folder, module.eval(), state


def test_loaded_tensors_equal_the_release_s(checkpoint):
    folder, _, state = checkpoint
    model = ours()
    report = load_release_checkpoint(folder, model)
    mine = model.state_dict()
    src = {k: v.float() for k, v in state.items()}
    # the mapping, spelled out for the tensors that are not a plain copy
    assert torch.equal(mine["prefix_pe"][0], src["prepend_pe"][1])  # noise slot → <Cond>
    assert torch.equal(mine["prefix_pe"][1], src["prepend_pe"][0])  # drone-type slot → <FPV>
    assert torch.equal(mine["fpv_embedding.weight"][:2], src["embed_drone_type.weight"])
    assert torch.equal(mine["image_tokenizer.dino.0.weight"], src["embed_img.bottleneck.1.weight"][:, :, 0, 0])
    assert torch.equal(mine["image_tokenizer.depth.4.weight"], src["embed_img.depth_feat.5.weight"])
    assert torch.equal(mine["transformer.h.1.attn.c_attn.weight"], src["transformer.h.1.attn.c_attn.weight"])
    assert torch.equal(mine["head.weight"], src["predict_action.weight"])  # normalizer=None: verbatim
    plain = [e for e in report.loaded if e["how"] == "copy" and not e["rows"]]
    assert len(plain) > 40
    for e in plain:
        assert torch.equal(mine[e["ours"]], src[e["release"]]), e
    gpt2 = [e for e in report.loaded if e["how"] == "gpt2"]
    assert len(gpt2) == 2 * 4  # c_attn, c_proj, c_fc, mlp c_proj weights per block: HF Conv1D in both
    for e in gpt2:
        assert torch.equal(mine[e["ours"]], src[e["release"]]), e
    # every one of our tensors is either loaded or named with a reason
    loaded = {e["ours"] for e in report.loaded}
    assert {e["name"] for e in report.ours_not_loaded} == {"transformer.wte.weight", "transformer.wpe.weight",
                                                           "fpv_embedding.weight[2]", "fpv_seen"}
    assert loaded | {"transformer.wte.weight", "transformer.wpe.weight", "fpv_seen"} == set(mine)
    # and every release tensor
    skipped = {e["name"]: e["reason"] for e in report.release_not_loaded}
    used = {e["release"] for e in report.loaded}
    assert used | set(skipped) == set(state) | {"prepend_pe[2:3]"}
    assert not [n for n, why in skipped.items() if "not in the mapping table" in why]
    for prefix in ("embed_img.backbone.", "embed_img.depth_model.", "predict_drone_type.", "predict_stop.",
                   "predict_next_state.", "predict_future_action.", "embed_quality.", "pad_token_embed",
                   "transformer.wte.", "transformer.wpe."):
        assert any(n.startswith(prefix) for n in skipped), prefix
    assert "untrained" in skipped["predict_drone_type.2.weight"]
    assert model.fpv_seen.tolist()[:2] == [1, 1]  # drone_types [0, 1] were trained
    text = report.summary()
    assert "release tensors not loaded" in text and "release layout" in text


def test_folded_normalisation_computes_the_release_s_tokens_and_motions(checkpoint):
    folder, release_model, _ = checkpoint
    torch.manual_seed(3)
    normalizer = Normalizer([0.02, -0.01, 0.9, 1e-3, -2e-3, 5e-4], [0.4, 0.3, 0.5, 0.01, 0.015, 0.008], 0.02)
    model = ours().eval()
    report = load_release_checkpoint(folder, model, normalizer)
    assert {e["ours"] for e in report.loaded if e["fold"]} == {
        "pose_tokenizer.0.weight", "pose_tokenizer.0.bias", "motion_tokenizer.0.weight", "motion_tokenizer.0.bias",
        "head.weight", "head.bias"}
    B = 3
    positions, quats = torch.randn(B, 3) * 20, F.normalize(torch.randn(B, 4) + torch.tensor([3.0, 0, 0, 0]), dim=-1)
    motions = torch.randn(B, 5, 6) * torch.tensor(normalizer.motion_std) + torch.tensor(normalizer.motion_mean)
    dino_map = torch.randn(B, 16, 12, 21)
    depth_map = torch.rand(B, 12, 21) * 6 + 0.5  # raw, any scale: the release layout does not rescale it
    with torch.no_grad():
        expected = release_model.tokens(torch.cat([positions, quats], -1), dino_map, depth_map, motions)
        dino = F.adaptive_avg_pool2d(dino_map, (5, 9)).flatten(2).transpose(1, 2)  # train/features.py's pooling
        depth = F.adaptive_avg_pool2d(depth_map[:, None], (5, 9))[:, 0]
        pose = normalizer.pose_tokens(positions, quats)
        got = model.frame_tokens(pose[:, None], dino[:, None], depth[:, None],
                                 normalizer.normalise_motions(motions)[:, None])[:, 0]
        torch.testing.assert_close(got, expected, atol=2e-4, rtol=1e-4)
        hidden = torch.randn(B, 7, 48)
        torch.testing.assert_close(normalizer.denormalise_motions(model.predict(hidden)), release_model.motion(hidden),
                                   atol=1e-5, rtol=1e-4)


def test_the_loaded_model_computes_the_release_s_forward(checkpoint):
    """End to end, prefix to motions: our loaded DVGFormer (the release's normalisation
    folded into ours) against the release's forward re-written from its code."""
    folder, release_model, _ = checkpoint
    normalizer = Normalizer([0.02, -0.01, 0.9, 1e-3, -2e-3, 5e-4], [0.4, 0.3, 0.5, 0.01, 0.015, 0.008], 0.02)
    model = ours().eval()
    load_release_checkpoint(folder, model, normalizer)
    g = torch.Generator().manual_seed(7)
    b, l = 2, 4
    positions = torch.randn(b, l, 3, generator=g) * 20
    # w ≥ 0: our pose tokens canonicalise the quaternion's sign, the release feeds it as computed
    quats = F.normalize(torch.randn(b, l, 4, generator=g) + torch.tensor([3.0, 0, 0, 0]), dim=-1)
    actions = (torch.randn(b, l, 5, 6, generator=g) * torch.tensor(normalizer.motion_std)
               + torch.tensor(normalizer.motion_mean))
    dino_maps = torch.randn(b, l, 16, 12, 21, generator=g)
    depth_maps = torch.rand(b, l, 12, 21, generator=g) * 9 + 0.2  # raw disparity, arbitrary scale
    noise = torch.randn(b, 48, generator=g)
    drone_type = torch.tensor([0, 1])
    batch = {"pose": normalizer.pose_tokens(positions, quats), "motion": normalizer.normalise_motions(actions),
             "dino": F.adaptive_avg_pool2d(dino_maps.flatten(0, 1), (5, 9)).flatten(2).transpose(1, 2)
                      .reshape(b, l, 45, 16),  # train/features.py's pooled patch features
             "depth": F.adaptive_avg_pool2d(depth_maps.flatten(0, 1)[:, None], (5, 9))[:, 0].reshape(b, l, 5, 9),
             "motion_mask": torch.ones(b, l, 5, dtype=torch.bool), "noise": noise, "fpv": drone_type}
    with torch.no_grad():
        expected = release_model.release_forward(noise, drone_type, torch.cat([positions, quats], -1)[:, :, None],
                                                 actions, dino_maps, depth_maps)
        release_units = lambda m: normalizer.denormalise_motions(m(batch)["pred"]) / torch.tensor(
            RELEASE_ACTION_STD).float()
        got = release_units(model)
        error = float((got - expected).abs().max())
        print(f"\nloaded model vs the release's forward: max |Δ| = {error:.2e} (release-normalised motion units)")
        assert error < 1e-5
        # our own layout (prefix [<Cond>, <FPV>], noise not LayerNorm'd, depth ÷ its mean) with
        # the same weights is another function: the layout is what makes them equal
        other = DVGFormer(dataclasses.replace(model.config, release_layout=False)).eval()
        other.load_state_dict(model.state_dict())
        assert float((release_units(other) - expected).abs().max()) > 1e-3


def test_only_a_model_in_the_release_s_layout_is_loaded(checkpoint):
    folder, _, _ = checkpoint
    for kw, field in (({"residual_motion": True}, "residual_motion = True"),
                      ({"release_layout": False}, "release_layout = False")):
        with pytest.raises(ValueError, match=f"not in the release's layout: {field}"):
            load_release_checkpoint(folder, ours(**kw))


def test_a_shape_or_setting_that_does_not_fit_is_a_clear_error_and_loads_nothing(checkpoint, tmp_path):
    folder, _, state = checkpoint
    model = ours(dino_dim=24)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match=r"embed_img\.bottleneck\.1\.weight \[48, 16, 1, 1\] → our "
                                         r"image_tokenizer\.dino\.0\.weight \[48, 24\]"):
        load_release_checkpoint(folder, model)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # untouched
    with pytest.raises(ValueError, match="hidden_size = 48 .our model: 32"):
        load_release_checkpoint(folder, ours(hidden_size=32, n_head=2))
    with pytest.raises(ValueError, match="motion_option = 'global'"):
        load_release_checkpoint(folder, ours(), config={**RELEASE_CONFIG, "motion_option": "global"})
    bare = tmp_path / "bare"
    save_release(bare, ReleaseLikeDVGFormer(), config=None, fmt="bin")
    with pytest.raises(FileNotFoundError, match="config.json is missing"):
        load_release_checkpoint(bare / "pytorch_model.bin", ours())
    # a bare state dict with the released run's settings given explicitly loads
    report = load_release_checkpoint(bare / "pytorch_model.bin", ours(),
                                     config={**RELEASE_TRAIN_PY_CONFIG, "hidden_size": 48, "n_head": 2})
    assert report.loaded and report.source.endswith("pytorch_model.bin")
    broken = tmp_path / "broken"
    module = ReleaseLikeDVGFormer()
    del module.embed_state[0]  # a version without embed_state.0: named, not guessed
    save_release(broken, module)
    with pytest.raises(KeyError, match=r"has no embed_state\.0\.weight"):
        load_release_checkpoint(broken, ours())


def test_pipeline_train_starts_from_the_release(checkpoint, tmp_path, capsys):
    folder, _, state = checkpoint
    dataset = train.testing.make_tiny_manifest(tmp_path / "work", videos=2, per_video=1, frames=(30, 20))
    out = tmp_path / "run"
    args = ["train", "--dataset", str(dataset), "--model", "dvgformer", "--out", str(out),
            "--init-from-release", str(folder)]
    for key, value in {"backbones": "tiny", "tiny_hidden": 16, "batch_size": 2, "grad_accum": 1, "max_steps": 1,
                       "lr": 0.0, "progress": "false", "data.val_fraction": 0.0, "dvgformer.hidden_size": 48,
                       "dvgformer.n_layer": 2, "dvgformer.n_head": 2, "dvgformer.dropout": 0.0}.items():
        args += ["--set", f"{key}={value}"]
    assert main(args) == 0
    report = json.loads((out / "release_init.json").read_text())
    assert len(report["loaded"]) > 40 and report["release_not_loaded"]
    config = json.loads((out / "config.json").read_text())["dvgformer"]
    assert config["release_layout"] and not config["residual_motion"]  # set by --init-from-release
    saved = read_checkpoint(out / "checkpoint").weights
    # lr 0: one step leaves the loaded weights as they were
    assert torch.equal(saved["transformer.h.0.mlp.c_fc.weight"], state["transformer.h.0.mlp.c_fc.weight"].float())
    assert main(args + ["--resume"]) == 2
    assert "--init-from-release starts a new run" in capsys.readouterr().err
