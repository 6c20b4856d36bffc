"""Training masks the translation loss of trajectories whose translation SfM could not observe.

A final manifest row with ``translation_observable = false`` (a pan kept by ukf-threshold
``unobservable = "mark"``) has sound rotations and noise for positions: its ``vx vy vz``
must not count in the L1 while its ``wx wy wz`` do, for DVGFormer and the RT-1 baseline.
"""
from __future__ import annotations

import copy

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import train.testing
from dataset.export import export_dataset
from train.baseline import RT1Baseline, RT1Config
from train.data import TRANSLATION_COMPONENTS, DataConfig, Manifest, Normalizer, WindowDataset
from train.features import FeatureExtractor, features_for
from train.model import DVGFormer, DVGFormerConfig, loss_mask, masked_l1
from train.testing import make_tiny_manifest
from train.trainer import Trainer, load_config

TINY = dict(hidden_size=48, n_layer=2, n_head=2, dino_dim=32, dropout=0.0)
FRAMES = (60, 45, 50, 40)
PAN = 1  # the trajectory marked translation_observable = false


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


def tiny_manifest(root, observable=None):
    """The tiny manifest (4 trajectories); with ``observable`` (one value per trajectory)
    exported again with that ``translation_observable`` column, as ukf-threshold's rows
    carry it through normalize into the final manifest."""
    dataset = make_tiny_manifest(root, videos=2, per_video=2, frames=FRAMES)
    if observable is None:
        return Manifest(dataset)
    rows = pq.read_table(dataset / "trajectories.parquet").sort_by("trajectory_id").to_pylist()
    for k, row in enumerate(rows):  # the normalize view make_tiny_manifest exported, plus the column
        folder = root / "media" / "normalize" / f"item{k}"
        row.update(status="ok", item_key=f"{k:064d}", data_version=f"v{k}-marked",
                   frames_path=str(folder / "frames.parquet"), normalized_tum_path=str(folder / "normalized.tum"),
                   translation_observable=observable[k])
    return Manifest(export_dataset(pa.Table.from_pylist(rows), root, log=lambda *a: None))


@pytest.fixture(scope="module")
def manifests(tmp_path_factory):
    variants = {"marked": [True, False, None, None], "no column": None,
                "true or null": [True, None, True, None], "all null": [None] * 4}
    return {name: tiny_manifest(tmp_path_factory.mktemp(name.replace(" ", "-")), obs)
            for name, obs in variants.items()}


@pytest.fixture(scope="module")
def feature_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("features")


@pytest.fixture(scope="module")
def features(manifests, feature_cache):
    """One feature table: every variant has the same images (same seed), hence the same rows.
    The trainer's ``backbones = tiny`` (seed 0, width 32) are these backbones: it reuses them."""
    return features_for(manifests["marked"], FeatureExtractor.tiny(seed=0, hidden=32), feature_cache,
                        log=lambda *a: None)


def windows(manifest, features, mask=True, flip=False):
    """Every window of the manifest (one per trajectory: all are under 10 s), every frame
    an RT-1 target."""
    config = DataConfig(val_fraction=0.0, mask_unobservable_translation=mask)
    ds = WindowDataset(manifest, "all", config, Normalizer.from_stats(manifest.stats, config.position_scale),
                       features, noise_dim=48)
    n = len(ds)
    random = {"start_u": np.zeros(n), "flip": np.full(n, flip), "noise": np.zeros((n, 48), np.float32),
              "target_u": None}
    return ds, ds.batch(np.arange(n), random)


def with_garbage(manifest, trajectory, components):
    """The manifest with 1e3 in ``components`` of every real motion of ``trajectory``."""
    out = copy.copy(manifest)
    out.motion = manifest.motion.copy()
    rows = np.arange(manifest.offset[trajectory], manifest.offset[trajectory] + manifest.n_frames[trajectory])
    rows = rows[~np.isnan(manifest.motion[rows]).any(1)]  # the last frame has no motion: keep it null
    out.motion[np.ix_(rows, components)] = 1e3
    return out


def models():
    torch.manual_seed(0)
    return [DVGFormer(DVGFormerConfig(**TINY)).eval(), RT1Baseline(RT1Config(**TINY)).eval()]


@torch.no_grad()
def loss_against(model, batch, targets):
    """``model``'s L1 with its predictions from ``batch`` and the targets of ``targets``.
    RT-1 reads only images, so that is ``model(targets)`` itself; DVGFormer reads the
    motions as inputs too (teacher forcing), so garbage there would change what it
    predicts: its predictions from ``batch`` are scored on ``targets`` through the mask
    ``forward`` uses."""
    if isinstance(model, RT1Baseline):
        return model(targets)
    pred = model(batch)["pred"]
    return masked_l1(pred, targets["motion"], loss_mask(targets, 6))


@torch.no_grad()
def old_loss(model, batch):
    """The loss as it was before the mask: every component of every real motion."""
    if isinstance(model, RT1Baseline):
        frames = batch["targets"]
        b = torch.arange(len(frames))[:, None].expand_as(frames)
        pred, target, mask = model(batch)["pred"], batch["motion"][b, frames], batch["motion_mask"][b, frames]
    else:
        pred, target, mask = model(batch)["pred"], batch["motion"], batch["motion_mask"]
    err = (pred - target).abs() * mask[..., None]
    return err.sum() / (mask.sum() * 6)


def test_the_batch_mask_drops_exactly_the_pans_translation(manifests, features):
    m = manifests["marked"]
    assert m.translation_observable.tolist() == [True, False, True, True]  # null: usable
    assert m.stats["translation_unobservable"] == 1
    ds, plain = windows(m, features)
    _, flipped = windows(m, features, flip=True)
    assert ds.translation_masked_trajectories == 1 and list(ds.window_traj) == [0, 1, 2, 3]
    real = plain["motion_mask"]
    mask = plain["loss_mask"]
    assert mask.shape == (4, 30, 5, 6) and real[PAN].sum() == FRAMES[PAN] - 1
    assert TRANSLATION_COMPONENTS.tolist() == [True, True, True, False, False, False]
    assert not mask[PAN][..., :3].any()  # the pan's vx vy vz: nowhere
    assert torch.equal(mask[PAN][..., 3:], real[PAN][..., None].expand(30, 5, 3))  # its ω: every real motion
    others = [0, 2, 3]
    assert torch.equal(mask[others], real[others][..., None].expand(3, 30, 5, 6))  # padding only
    # the flip negates components, it never moves one: the same mask
    assert torch.equal(flipped["loss_mask"], mask) and not torch.equal(flipped["motion"], plain["motion"])
    # switched off: every component of every real motion, as before
    ds_off, off = windows(m, features, mask=False)
    assert ds_off.translation_masked_trajectories == 0 and ds_off.unobservable_trajectories == 1
    assert torch.equal(off["loss_mask"], real[..., None].expand(4, 30, 5, 6))


@pytest.mark.parametrize("model", models(), ids=lambda m: m.kind)
def test_garbage_translation_of_the_pan_leaves_the_loss_unchanged_but_not_its_rotation(manifests, features, model):
    m = manifests["marked"]
    _, batch = windows(m, features)
    with torch.no_grad():
        out = model(batch)
    # the mean divides by what counts: real motions × 6, less the pan's 3 translations (RT-1
    # scores every frame here, so both models see every real motion)
    real = batch["motion_mask"]
    assert torch.equal(batch["targets"], torch.arange(30).expand(4, 30))
    assert out["count"] == real.sum() * 6 - real[PAN].sum() * 3 == model.count_targets(batch)
    clean = loss_against(model, batch, batch)
    assert torch.equal(clean["loss"], out["loss"]) and torch.equal(clean["err_sum"], out["err_sum"])
    _, bad_translation = windows(with_garbage(m, PAN, [0, 1, 2]), features)
    _, bad_rotation = windows(with_garbage(m, PAN, [3, 4, 5]), features)
    assert bad_translation["motion"][PAN][..., :3].abs().max() > 1e3  # normalised 1e3: really garbage
    garbage = loss_against(model, batch, bad_translation)
    assert torch.equal(garbage["loss"], clean["loss"]) and torch.equal(garbage["count"], clean["count"])
    assert loss_against(model, batch, bad_rotation)["loss"] > 10 * clean["loss"]
    # an observable trajectory's translation does count
    _, bad_other = windows(with_garbage(m, 0, [0, 1, 2]), features)
    assert loss_against(model, batch, bad_other)["loss"] > 10 * clean["loss"]


@pytest.mark.parametrize("variant", ["no column", "true or null", "all null"])
def test_without_a_false_row_the_loss_is_the_switched_off_one_exactly(manifests, features, variant):
    m = manifests[variant]
    assert m.translation_observable.all()
    _, on = windows(m, features)
    _, off = windows(m, features, mask=False)
    assert torch.equal(on["loss_mask"], off["loss_mask"])
    for model in models():
        a, b = model(on), model(off)
        assert torch.equal(a["loss"], b["loss"]) and torch.equal(a["count"], b["count"]), model.kind
        assert torch.equal(a["loss"], old_loss(model, off)), model.kind  # and the loss before the mask


@pytest.mark.parametrize("model", models(), ids=lambda m: m.kind)
def test_switched_off_garbage_translation_changes_the_loss(manifests, features, model):
    m = manifests["marked"]
    _, batch = windows(m, features, mask=False)
    _, bad_translation = windows(with_garbage(m, PAN, [0, 1, 2]), features, mask=False)
    clean = loss_against(model, batch, batch)
    assert torch.equal(clean["loss"], old_loss(model, batch))  # exactly the loss before the switch
    assert loss_against(model, batch, bad_translation)["loss"] > 10 * clean["loss"]


def test_the_trainer_says_how_many_trajectories_it_masked(manifests, features, feature_cache, tmp_path):
    lines = []
    overrides = {"model": "rt1", "backbones": "tiny", "batch_size": 4, "grad_accum": 1, "progress": "false",
                 "max_steps": 1, "data.val_fraction": 0.0, "rt1.hidden_size": 48, "rt1.n_layer": 2, "rt1.n_head": 2,
                 "feature_cache": str(feature_cache)}
    config = load_config(None, [f"{k}={v}" for k, v in overrides.items()])
    trainer = Trainer(manifests["marked"].dir, tmp_path / "run", config, log=lines.append)
    trainer.run()
    assert "translation loss masked on 1 training trajectories" in lines[0]
    assert np.isfinite(trainer.history[0][1])


def test_steps_from_or_to_an_interpolated_frame_leave_the_loss(tmp_path):
    """Issue 21: a step that starts or ends at a pose SfM did not measure (the frame table's
    ``interpolated``) counts nowhere in the loss (``data.mask_interpolated_steps``, on by
    default) but stays in the model's input; off, it counts like the others."""
    import pyarrow.parquet as pq

    from dataset.reader import Manifest
    from train.testing import make_tiny_manifest

    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(40, 30))
    real = sorted((dataset / "frames").glob("*.parquet"))[0].resolve()
    table = pq.read_table(real)
    flags = table["interpolated"].to_numpy(zero_copy_only=False).copy()
    first = np.flatnonzero(table["trajectory_id"].to_numpy(zero_copy_only=False) == "traj000")
    flags[first[[7, 8]]] = True  # frames 7 and 8 of the first trajectory: steps 6, 7, 8 touch them
    import os
    os.chmod(real, 0o644)
    pq.write_table(table.set_column(table.schema.get_field_index("interpolated"), "interpolated",
                                    pa.array(flags)), real)
    m = Manifest(dataset)
    norm = Normalizer.from_stats(m.stats, 0.02)
    config = DataConfig(frames=8, val_fraction=0.0, flip_prob=0.0)
    k = int(np.flatnonzero(m.trajectory_id == "traj000")[0])
    masked = WindowDataset(m, "all", config, norm).batch([k])
    counted = masked["loss_mask"][0].reshape(-1, 6)[:, 0].numpy()
    assert not counted[[6, 7, 8]].any() and counted[[5, 9]].all() and counted[:39].sum() == 39 - 3
    assert masked["motion_mask"][0].reshape(-1)[[6, 7, 8]].all()  # still the model's input
    plain = WindowDataset(m, "all", DataConfig(frames=8, val_fraction=0.0, flip_prob=0.0,
                                               mask_interpolated_steps=False), norm).batch([k])
    assert plain["loss_mask"][0].reshape(-1, 6)[:39, 0].all()
