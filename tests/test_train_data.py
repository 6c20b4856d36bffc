"""Training windows from the final manifest, and the frozen-feature cache."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import train.testing
from poses.path import flip_horizontal, integrate as integrate_np
from train.data import DataConfig, Manifest, Normalizer, WindowDataset, video_split
from train.features import FeatureExtractor, FeatureStore, features_for, load_pretrained, read_images
from train.geometry import integrate
from train.testing import make_tiny_manifest


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("manifest")
    # one trajectory longer than a window (40 s at 3 fps → several windows)
    make_tiny_manifest(root, videos=3, per_video=2, frames=(150, 97, 60, 601, 120, 33))
    return Manifest(root / "dataset")


@pytest.fixture(scope="module")
def extractor():
    return FeatureExtractor.tiny(seed=0, hidden=32)


@pytest.fixture(scope="module")
def features(manifest, extractor):
    return features_for(manifest, extractor, manifest.dir.parent / "features", log=lambda *a: None)


def dataset(manifest, split="all", features=None, **overrides):
    config = DataConfig(**{"val_fraction": 0.34, **overrides})
    return WindowDataset(manifest, split, config, Normalizer.from_stats(manifest.stats, config.position_scale),
                         features, noise_dim=16)


def test_windows_are_ten_seconds_with_padding_masks_and_normalised_motions(manifest):
    ds = dataset(manifest)
    b = ds.batch(np.arange(len(ds)))
    n_windows = -(-manifest.n_images // 30)
    assert len(ds) == n_windows.sum()  # validation-style tiling: consecutive windows
    assert b["pose"].shape == (len(ds), 30, 7) and b["motion"].shape == (len(ds), 30, 5, 6)
    # a window of trajectory k covers min(150, frames left) frames, the last one without motion
    expected = []
    for k in range(len(manifest)):
        for w in range(n_windows[k]):
            expected.append(min(150, manifest.n_frames[k] - 150 * w))
    frames = np.array(expected)
    assert (b["frame_mask"].sum(1).numpy() == -(-frames // 5)).all()
    last_window = np.r_[np.diff(ds.window_traj) != 0, True]
    assert (b["motion_mask"].sum((1, 2)).numpy() == frames - last_window).all()
    assert not b["motion"][~b["motion_mask"]].any() and not b["pose"][~b["frame_mask"]].any()
    # targets are (m − mean) / std of stats.json
    real = b["motion"][b["motion_mask"]].numpy()
    raw = manifest.motion[~np.isnan(manifest.motion).any(1)]
    np.testing.assert_allclose(real.mean(0) * np.array(manifest.stats["motion_std"]) + manifest.stats["motion_mean"],
                               raw.mean(0), atol=1e-6)
    # every window starts at the origin: poses re-referenced to its first frame
    np.testing.assert_allclose(b["pose"][:, 0].numpy(), np.tile([0, 0, 0, 1, 0, 0, 0], (len(ds), 1)), atol=1e-6)


def test_a_later_window_is_the_path_re_referenced_to_its_first_frame(manifest):
    ds = dataset(manifest)
    long = int(np.flatnonzero(manifest.n_frames == 601)[0])
    w = int(np.flatnonzero(ds.window_traj == long)[1])  # the second window: frames 150..299
    b = ds.batch([w])
    sl = slice(manifest.offset[long] + 150, manifest.offset[long] + 300)
    v, om = manifest.motion[sl, :3], manifest.motion[sl, 3:]
    p, q = integrate_np(np.zeros(3), [1, 0, 0, 0], v, om)
    np.testing.assert_allclose(b["pose"][0, :, :3].numpy() / ds.norm.position_scale, p[:-1:5], atol=1e-4)


def test_the_validation_split_is_by_video(manifest):
    train, val = dataset(manifest, "train"), dataset(manifest, "val")
    assert train.videos and val.videos and not set(train.videos) & set(val.videos)
    clips_of = lambda d: set(manifest.trajectory_id[d.window_traj])
    assert clips_of(train) | clips_of(val) == set(manifest.trajectory_id)
    # a hash, not a shuffle: adding videos never moves one across
    ids = [f"v{i}" for i in range(200)]
    small, large = video_split(ids[:100], 0.1), video_split(ids, 0.1)
    assert small == {v for v in large if v in ids[:100]}
    assert 5 <= len(large) <= 40


def test_fpv_flag_null_means_unknown(manifest):
    ds = dataset(manifest)
    codes = dict(zip(manifest.trajectory_id, manifest.fpv))
    assert [codes[f"traj{k:03d}"] for k in range(3)] == [1, 2, 0]  # True, None, False
    assert sum(ds.fpv_counts()) == len(ds)


def test_batches_follow_the_drawn_numbers_only(manifest, features):
    ds = dataset(manifest, "train", features)
    draw = ds.draw(np.random.default_rng(3), 4)
    a, b = ds.batch([0, 1, 2, 3], draw), ds.batch([0, 1, 2, 3], draw)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    one = ds.batch([2], {k: v[2:3] for k, v in draw.items()})
    for key in one:
        assert torch.equal(one[key][0], a[key][2]), key  # a sample does not depend on its batch


def test_flipping_images_and_motions_then_integrating_mirrors_the_path(manifest, features, extractor):
    ds = dataset(manifest, "all", features)
    idx = np.arange(len(ds))
    n = len(idx)
    base = {"start_u": np.zeros(n), "noise": np.zeros((n, 16), np.float32), "target_u": np.zeros((n, 8))}
    plain = ds.batch(idx, {**base, "flip": np.zeros(n, bool)})
    flipped = ds.batch(idx, {**base, "flip": np.ones(n, bool)})
    raw = lambda b: ds.norm.denormalise_motions(b["motion"].double()).flatten(1, 2)
    mask = plain["motion_mask"].flatten(1, 2)
    v0, v1 = raw(plain) * mask[..., None], raw(flipped) * mask[..., None]
    zeros, ident = torch.zeros(n, 3, dtype=torch.float64), torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(n, 4)
    p0, q0 = integrate(zeros, ident, v0[..., :3], v0[..., 3:])
    p1, q1 = integrate(zeros, ident, v1[..., :3], v1[..., 3:])
    mp, mq = flip_horizontal(p0.numpy(), q0.numpy())
    np.testing.assert_allclose(p1.numpy(), mp, atol=1e-5)  # float32 batches
    np.testing.assert_allclose(q1.numpy(), mq, atol=1e-6)
    # the pose tokens are the mirrored poses too
    frame = plain["frame_mask"]
    fp, fq = flip_horizontal(plain["pose"][..., :3].numpy(), plain["pose"][..., 3:].numpy())
    np.testing.assert_allclose(flipped["pose"][frame][:, :3].numpy(), fp[frame.numpy()], atol=1e-6)
    # and the image features are those of the mirrored image
    image = read_images([manifest.dir / manifest.image_path[0]])
    d, z = extractor(torch.from_numpy(image[:, :, ::-1].copy()))
    k, col = (plain["image_id"] == 0).nonzero()[0].tolist()
    np.testing.assert_allclose(flipped["dino"][k, col].numpy(), d[0].numpy(), atol=5e-3)
    np.testing.assert_allclose(flipped["depth"][k, col].numpy(), z[0].numpy(), rtol=1e-4, atol=1e-12)
    assert not torch.allclose(plain["dino"][k, col], flipped["dino"][k, col], atol=1e-2)


def test_the_feature_cache_is_sharded_resumable_and_keyed_by_revision(manifest, extractor, tmp_path, monkeypatch):
    import safetensors.torch as st

    shas, paths = list(manifest.image_sha256[:20]), [manifest.dir / p for p in manifest.image_path[:20]]
    store = FeatureStore(tmp_path, extractor.revision)
    real_save, calls = st.save_file, []

    def killed_after_two(*args, **kwargs):  # a kill while the third shard is written
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_save(*args, **kwargs)

    monkeypatch.setattr(st, "save_file", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        store.compute(extractor, shas, paths, shard_size=4, log=lambda *a: None)
    monkeypatch.undo()
    store = FeatureStore(tmp_path, extractor.revision)
    assert len(store.index) == 8  # two whole shards survive, nothing half-written counts
    assert store.compute(extractor, shas, paths, shard_size=4, log=lambda *a: None) == 12
    assert store.compute(extractor, shas, paths, shard_size=4, log=lambda *a: None) == 0
    table = store.load(shas)
    d, z = extractor(torch.from_numpy(read_images(paths[:3])))
    np.testing.assert_allclose(table.dino[:3, 0].float().numpy(), d.numpy(), atol=5e-3)
    assert table.dino.shape == (20, 2, 45, 32) and table.depth.shape == (20, 2, 5, 9)
    other = FeatureExtractor.tiny(seed=1, hidden=32)  # other weights: another revision, another folder
    assert other.revision != extractor.revision
    assert FeatureStore(tmp_path, other.revision).missing(shas) == sorted(set(shas))


def test_missing_pretrained_weights_say_what_to_download(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError) as err:
        load_pretrained(str(tmp_path / "no-such-model"))
    assert "huggingface-cli download facebook/dinov2-with-registers-small" in str(err.value)
    with pytest.raises(FileNotFoundError) as err:
        load_pretrained("depth-anything/Depth-Anything-V2-Small-hf-not-cached", depth=True)
    message = str(err.value)
    assert "huggingface-cli download depth-anything/Depth-Anything-V2-Small-hf" in message
    assert "models--depth-anything--Depth-Anything-V2-Small-hf" in message


def test_training_reads_the_features_through_a_memory_mapped_table(manifest, extractor, tmp_path, monkeypatch):
    shas, paths = list(manifest.image_sha256[:20]), [manifest.dir / p for p in manifest.image_path[:20]]
    store = FeatureStore(tmp_path, extractor.revision)
    store.compute(extractor, shas, paths, shard_size=6, log=lambda *a: None)  # 4 shards
    order = shas[::-1]  # the table follows the asked order, across shards
    # a kill while the table is assembled leaves no table that looks whole
    real = np.lib.format.open_memmap
    monkeypatch.setattr(np.lib.format, "open_memmap",
                        lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt) if "depth" in str(a[0]) else real(*a, **k))
    with pytest.raises(KeyboardInterrupt):
        store.load(order)
    monkeypatch.undo()
    tables = tmp_path / extractor.revision / "tables"
    assert not list(tables.glob("*.depth.npy")) and not list(tables.glob(".tmp-*"))
    table = store.load(order)
    files = sorted(p.name.split(".", 1)[1] for p in tables.glob("*.npy"))
    assert files == ["depth.npy", "dino.npy"]
    # the rows are views of the file on disk, not a copy in memory
    for key, tensor in (("dino", table.dino), ("depth", table.depth)):
        assert isinstance(table.files[key], np.memmap)
        assert tensor.data_ptr() == table.files[key].ctypes.data
    d, z = extractor(torch.from_numpy(read_images(paths[::-1][:3])))
    np.testing.assert_allclose(table.dino[:3, 0].float().numpy(), d.numpy(), atol=5e-3)
    np.testing.assert_allclose(table.depth[:3, 0].numpy(), z.numpy(), rtol=1e-4, atol=1e-12)
    # a batch gather reads the rows it names (−1 is padding) in either orientation
    ids = torch.tensor([[0, 5, -1]])
    dino, depth = table.gather(ids, torch.tensor([True]))
    np.testing.assert_array_equal(dino[0, 1].numpy(), table.dino[5, 1].float().numpy())
    assert not dino[0, 2].any() and not depth[0, 2].any()
    # reopening reuses the table (no rewrite)
    stamp = {p: p.stat().st_mtime_ns for p in tables.glob("*.npy")}
    store.load(order)
    assert stamp == {p: p.stat().st_mtime_ns for p in tables.glob("*.npy")}
