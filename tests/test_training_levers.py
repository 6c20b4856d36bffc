"""Training levers of issue 19: ``data.surprise_weight`` (motions that depart from linear
extrapolation count more in training), ``data.first_motion_weight`` (each window's first,
history-free motion counts more), ``init_from`` (fine-tuning from a checkpoint's
weights) and ``depth_scale_m`` (metric depth into the depth branch).

Issue 19: nearly every 15-fps step continues the two before it, so a plain L1 lets a
model extrapolate and ignore the steps where a flight starts to avoid something. The
weight is checked against values computed by hand from the manifest's motions; the
validation L1 must stay unweighted (the reference predictors are scored on it).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import train.testing
from train.baseline import RT1Baseline, RT1Config
from train.checkpoint import read_checkpoint
from train.data import DataConfig, Manifest, Normalizer, WindowDataset
from train.model import DVGFormer, DVGFormerConfig, ImageTokenizer, masked_l1
from train.testing import make_tiny_manifest
from train.trainer import Trainer, load_config

FRAMES = (60, 45, 50, 40)
TINY = dict(hidden_size=48, n_layer=2, n_head=2, dino_dim=32, dropout=0.0)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_tiny_manifest(tmp_path_factory.mktemp("work"), videos=2, per_video=2, frames=FRAMES)


def window_set(dataset, weight: float, split: str = "train") -> WindowDataset:
    """Short windows (6 images) so that they start inside their trajectories; ``train``
    holds every trajectory, ``val`` half the videos."""
    manifest = Manifest(dataset)
    config = DataConfig(val_fraction=0.0 if split == "train" else 0.5, surprise_weight=weight, frames=6)
    return WindowDataset(manifest, split, config, Normalizer.from_stats(manifest.stats, config.position_scale),
                         noise_dim=48)


def training_batch(ds: WindowDataset, start_u: float = 0.0, flip: bool = False) -> dict:
    n = len(ds)
    random = {"start_u": np.full(n, start_u), "flip": np.full(n, flip), "noise": np.zeros((n, 48), np.float32),
              "target_u": np.zeros((n, ds.config.targets_per_window))}
    return ds.batch(np.arange(n), random)


def test_the_weight_is_one_plus_the_clipped_departure_from_linear_extrapolation(dataset):
    ds = window_set(dataset, weight=4.0)
    m, std = ds.m, np.asarray(ds.norm.motion_std)
    batch = training_batch(ds, start_u=0.5)  # windows that start inside their trajectory
    weight = batch["loss_weight"].numpy()
    K = ds.config.motions_per_frame
    checked = departures = 0
    for b, traj in enumerate(ds.window_traj):
        n_images = m.n_images[traj]
        first = int(np.floor(0.5 * max(n_images - ds.config.frames + 1, 1))) * K  # the window's first frame
        for j in range(ds.config.frames * K):
            local = first + j
            if local >= m.n_frames[traj]:
                assert weight[b].reshape(-1)[j] == 1.0  # padding (its mask keeps it out anyway)
                continue
            rows = m.offset[traj] + local - np.arange(3)  # this motion and the two before it
            if local < 2 or np.isnan(m.motion[rows]).any():
                expected = 1.0
            else:
                a, a1, a2 = m.motion[rows]
                s = float(np.max(np.abs(a - (2 * a1 - a2)) / std))
                expected = 1.0 + 4.0 * min(s, 1.0)
                departures += s > 1e-3
            assert weight[b].reshape(-1)[j] == pytest.approx(expected, rel=1e-5)
            checked += 1
    assert checked > 100 and departures > 0  # the tiny flights do bend
    # a window's first two motions still get their trajectory's departure (not a restart at 0)
    assert (weight[:, 0, :2] > 1.0).any()
    # the flip negates components: the weights are the same
    np.testing.assert_allclose(training_batch(ds, 0.5, flip=True)["loss_weight"].numpy(), weight)


def test_validation_and_the_default_never_weight(dataset):
    assert "loss_weight" not in training_batch(window_set(dataset, weight=0.0))
    val = window_set(dataset, weight=4.0, split="val")
    assert "loss_weight" not in val.batch(np.arange(len(val)))


def test_the_first_motion_weight_multiplies_each_windows_first_motion_only(dataset):
    manifest = Manifest(dataset)

    def weights(first: float, surprise: float, split: str = "train"):
        config = DataConfig(val_fraction=0.0 if split == "train" else 0.5, surprise_weight=surprise,
                            first_motion_weight=first, frames=6)
        ds = WindowDataset(manifest, split, config, Normalizer.from_stats(manifest.stats, config.position_scale),
                           noise_dim=48)
        batch = training_batch(ds, start_u=0.5) if split == "train" else ds.batch(np.arange(len(ds)))
        return batch.get("loss_weight")

    alone = weights(30.0, 0.0).numpy().reshape(len(FRAMES), -1)
    assert (alone[:, 0] == 30.0).all() and (alone[:, 1:] == 1.0).all()
    surprise = weights(1.0, 4.0).numpy().reshape(len(FRAMES), -1)
    both = weights(30.0, 4.0).numpy().reshape(len(FRAMES), -1)
    np.testing.assert_allclose(both[:, 0], 30.0 * surprise[:, 0], rtol=1e-6)  # mid-trajectory: they multiply
    np.testing.assert_allclose(both[:, 1:], surprise[:, 1:], rtol=1e-6)
    assert weights(1.0, 0.0) is None  # the default: no weight at all
    assert weights(30.0, 0.0, split="val") is None  # validation never weights


def test_the_weighted_l1_is_the_weighted_mean_over_what_counts():
    pred = torch.tensor([[[1.0, 0.0], [2.0, 2.0], [0.0, 0.0]]])   # (1, 3 motions, 2 components)
    target = torch.tensor([[[0.0, 0.0], [0.0, 1.0], [9.0, 9.0]]])
    mask = torch.tensor([[[True, True], [True, False], [False, False]]])
    weight = torch.tensor([[1.0, 3.0, 5.0]])
    out = masked_l1(pred, target, mask, weight)
    # counted: (motion 0: |1|, |0|) × 1, (motion 1: |2|) × 3 → (1 + 0 + 6) / (1 + 1 + 3)
    assert float(out["err_sum"]) == pytest.approx(7.0)
    assert float(out["count"]) == pytest.approx(5.0)
    assert float(out["loss"]) == pytest.approx(7.0 / 5.0)
    same = masked_l1(pred, target, mask, torch.ones(1, 3))
    plain = masked_l1(pred, target, mask)
    assert float(same["loss"]) == pytest.approx(float(plain["loss"]))


@pytest.mark.parametrize("model_class, config_class", [(DVGFormer, DVGFormerConfig), (RT1Baseline, RT1Config)])
def test_each_model_counts_what_it_sums(dataset, model_class, config_class):
    """``count_targets`` (the trainer's global normalisation) equals ``forward``'s count, and
    the weighted loss is above the plain one where departures are badly predicted."""
    from train.features import FeatureExtractor, features_for

    ds = window_set(dataset, weight=4.0)
    ds.features = features_for(ds.m, FeatureExtractor.tiny(seed=0, hidden=32), dataset.parent / "features",
                               log=lambda *a: None)
    torch.manual_seed(0)
    model = model_class(config_class(**TINY, max_frames=6) if model_class is DVGFormer
                        else config_class(**TINY)).eval()
    batch = training_batch(ds, start_u=0.5)
    with torch.no_grad():
        weighted = model(batch)
        plain = model({k: v for k, v in batch.items() if k != "loss_weight"})
    assert float(model.count_targets(batch)) == pytest.approx(float(weighted["count"]))
    assert float(weighted["count"]) > float(plain["count"])
    torch.testing.assert_close(weighted["pred"], plain["pred"])  # the weight changes the loss only


def settings(**extra) -> list[str]:
    base = {"model": "dvgformer", "backbones": "tiny", "batch_size": 4, "grad_accum": 1, "progress": "false",
            "log_every": 1, "eval_every": 1000, "checkpoint_every": 1000, "data.val_fraction": 0.0,
            "dvgformer.hidden_size": 48, "dvgformer.n_layer": 2, "dvgformer.n_head": 2, "dvgformer.dropout": 0.0}
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]


def test_init_from_starts_from_the_checkpoints_weights(dataset, tmp_path):
    first = tmp_path / "first"
    Trainer(dataset, first, load_config(None, settings(max_steps=3, lr=1e-3)), log=lambda *a: None).run()
    # lr 0: the fine-tuning run's one step changes nothing, so its checkpoint is its start
    logs = []
    tuned = load_config(None, settings(max_steps=1, lr=0.0, init_from=str(first / "checkpoint"),
                                       **{"data.surprise_weight": 4.0}))
    Trainer(dataset, tmp_path / "tuned", tuned, log=logs.append).run()
    a, b = read_checkpoint(first / "checkpoint"), read_checkpoint(tmp_path / "tuned" / "checkpoint")
    assert a.weights.keys() == b.weights.keys()
    for name in a.weights:
        torch.testing.assert_close(b.weights[name], a.weights[name], msg=name)
    assert b.meta["step"] == 1 and any("init_from" in line for line in logs)
    # and a fresh start differs
    fresh = tmp_path / "fresh"
    Trainer(dataset, fresh, load_config(None, settings(max_steps=1, lr=0.0, seed=5)), log=lambda *a: None).run()
    assert any(not torch.equal(read_checkpoint(fresh / "checkpoint").weights[k], a.weights[k]) for k in a.weights)


def test_init_from_another_architecture_or_kind_names_the_checkpoint(dataset, tmp_path):
    first = tmp_path / "first"
    Trainer(dataset, first, load_config(None, settings(max_steps=1)), log=lambda *a: None).run()
    wider = load_config(None, settings(max_steps=1, init_from=str(first), **{"dvgformer.hidden_size": 64}))
    with pytest.raises(ValueError, match=r"init_from: .*checkpoint.json has another architecture.*hidden_size"):
        Trainer(dataset, tmp_path / "wider", wider, log=lambda *a: None).run()
    rt1 = load_config(None, settings(max_steps=1, model="rt1", init_from=str(first)))
    with pytest.raises(ValueError, match=r"init_from: .* holds a dvgformer model, this run trains rt1"):
        Trainer(dataset, tmp_path / "rt1", rt1, log=lambda *a: None).run()


def test_init_normalizer_fine_tunes_on_another_dataset_in_the_checkpoints_units(dataset, tmp_path):
    first = tmp_path / "first"
    Trainer(dataset, first, load_config(None, settings(max_steps=1)), log=lambda *a: None).run()
    other = make_tiny_manifest(tmp_path / "other", videos=2, per_video=2, frames=(70, 52, 44, 48))
    assert Manifest(other).stats["motion_mean"] != Manifest(dataset).stats["motion_mean"]
    plain = load_config(None, settings(max_steps=1, init_from=str(first)))
    with pytest.raises(ValueError, match=r"init_from: .* was trained with normalisation .*init_normalizer = true"):
        Trainer(other, tmp_path / "plain", plain, log=lambda *a: None).run()
    kept = load_config(None, settings(max_steps=1, init_from=str(first), init_normalizer="true"))
    logs = []
    Trainer(other, tmp_path / "kept", kept, log=logs.append).run()
    assert read_checkpoint(tmp_path / "kept" / "checkpoint").meta["normalizer"] == \
        read_checkpoint(first / "checkpoint").meta["normalizer"]
    assert any("init_normalizer" in line for line in logs)
    # scored on another dataset (reference-l1 --checkpoint, select-checkpoint --dataset): the plain
    # checkpoint is refused before any set-up, so no feature cache is built for that set
    from app.reference_commands import checkpoint_reports

    before = sorted(p.name for p in other.parent.iterdir())
    with pytest.raises(ValueError, match=r"first.*checkpoint.*not the dataset it was trained on"):
        checkpoint_reports(str(other), [str(first / "checkpoint")])
    assert sorted(p.name for p in other.parent.iterdir()) == before
    alone = load_config(None, settings(max_steps=1, init_normalizer="true"))
    with pytest.raises(ValueError, match="init_normalizer = true needs init_from"):
        Trainer(other, tmp_path / "alone", alone, log=lambda *a: None).run()


def test_metric_depth_says_how_near_and_the_default_only_the_shape():
    torch.manual_seed(0)
    depth = torch.rand(2, 5, 9) * 0.1 + 0.02  # inverse depth, 1/m: things 8-50 m away
    dino = torch.zeros(2, 45, 32)
    relative = ImageTokenizer(32, 16, (5, 9))
    metric = ImageTokenizer(32, 16, (5, 9), depth_scale_m=10.0)
    metric.load_state_dict(relative.state_dict())
    with torch.no_grad():
        # twice as near everywhere: the same shape, so the same tokens by default
        torch.testing.assert_close(relative(dino, 2 * depth), relative(dino, depth))
        assert not torch.allclose(metric(dino, 2 * depth), metric(dino, depth))
        # metric: the branch reads depth × 10 m (what the plain branch reads, unnormalised)
        raw = ImageTokenizer(32, 16, (5, 9), scale_invariant_depth=False)
        raw.load_state_dict(relative.state_dict())
        torch.testing.assert_close(metric(dino, depth), raw(dino, 10 * depth))


def test_metric_depth_without_the_rendered_stand_in_is_refused(dataset, tmp_path):
    config = load_config(None, settings(max_steps=1, **{"dvgformer.depth_scale_m": 10}))
    with pytest.raises(ValueError, match=r'dvgformer.depth_scale_m = 10.0: metric depth needs depth = "rendered"'):
        Trainer(dataset, tmp_path / "metric", config, log=lambda *a: None).run()


def scored_sets(dataset) -> tuple[WindowDataset, WindowDataset]:
    """The training and validation windows ``reference_l1`` scores (6 images each), the
    validation ones with their features."""
    from train.features import FeatureExtractor, features_for

    manifest = Manifest(dataset)
    config, norm = DataConfig(val_fraction=0.5, frames=6), Normalizer.from_stats(manifest.stats, 0.02)
    train_set = WindowDataset(manifest, "train", config, norm, noise_dim=48)
    val_set = WindowDataset(manifest, "val", config, norm, noise_dim=48)
    val_set.features = features_for(val_set.m, FeatureExtractor.tiny(seed=0, hidden=32), dataset.parent / "features",
                                    log=lambda *a: None)
    return train_set, val_set


def test_the_blindfolded_score_is_the_model_on_another_windows_images(dataset):
    """``reference_l1``'s ``model.other_images``: the same windows with the images of the
    window half the set away. A model that cannot see (a fresh residual DVGFormer: its
    head is zero, so it copies the previous motion) loses nothing; one that reads its
    images scores exactly what a hand-built blindfolded batch gives."""
    from train.reference import reference_l1

    train_set, val_set = scored_sets(dataset)
    n = len(val_set)
    assert n >= 4
    torch.manual_seed(0)
    copying = DVGFormer(DVGFormerConfig(**TINY, max_frames=6)).eval()
    blind = reference_l1(train_set, val_set, copying)["model"]
    assert blind["other_images"]["l1"] == blind["l1"]
    assert blind["other_images"]["minus_own"]["difference"] == 0.0

    seeing = DVGFormer(DVGFormerConfig(**TINY, max_frames=6, residual_motion=False)).eval()
    report = reference_l1(train_set, val_set, seeing, batch_size=3)["model"]
    own = val_set.batch(np.arange(n))
    other = val_set.batch((np.arange(n) + n // 2) % n)
    with torch.no_grad():
        by_hand = seeing({**own, "dino": other["dino"], "depth": other["depth"], "image_id": other["image_id"]})
    assert report["other_images"]["l1"] == pytest.approx(float(by_hand["loss"]), rel=1e-5)
    assert report["other_images"]["minus_own"]["difference"] == pytest.approx(
        float(by_hand["loss"]) - report["l1"], abs=1e-6)
    assert report["other_images"]["l1"] != report["l1"]


def noisy_set(dataset, noise: float) -> WindowDataset:
    manifest = Manifest(dataset)
    config = DataConfig(val_fraction=0.0, history_noise=noise, frames=6)
    return WindowDataset(manifest, "train", config, Normalizer.from_stats(manifest.stats, config.position_scale),
                         noise_dim=48)


def test_history_noise_perturbs_what_the_model_reads_never_the_targets(dataset):
    """``data.history_noise``: a random walk on the read motions, growing along the window
    to the set std at its end; targets, masks and the other draws are those of a run without it."""
    noisy, plain = noisy_set(dataset, 0.8), noisy_set(dataset, 0.0)
    n = 4000  # many draws of one window: the walk's spread at each motion
    drawn, clean = noisy.draw(np.random.default_rng(3), n), plain.draw(np.random.default_rng(3), n)
    assert "history_steps" not in clean and "history_steps" not in noisy.draw(np.random.default_rng(3), n, train=False)
    for key in clean:  # the stream of a run without noise is untouched
        np.testing.assert_array_equal(drawn[key], clean[key])
    drawn["start_u"][:] = 0.0
    drawn["flip"][:] = False
    batch = noisy.batch(np.zeros(n, np.int64), drawn)
    same = plain.batch(np.zeros(n, np.int64), {k: v for k, v in drawn.items() if k != "history_steps"})
    for key in same:
        torch.testing.assert_close(batch[key], same[key])  # targets and masks as without noise
    offset = (batch["motion_input"] - batch["motion"]).reshape(n, -1, 6).numpy()
    real = batch["motion_mask"].reshape(n, -1).numpy()[0]
    assert real.all()  # this window lies inside its trajectory
    steps = offset.shape[1]
    spread = offset.std(0).mean(-1)  # per motion, over the draws
    assert spread[-1] == pytest.approx(0.8, rel=0.06)
    assert spread[steps // 4 - 1] == pytest.approx(0.8 * np.sqrt(steps // 4 / steps), rel=0.06)  # a random walk
    assert not noisy.batch(np.arange(len(noisy))).keys() & {"motion_input"}  # validation: never


def test_the_model_reads_motion_input_and_is_scored_on_motion(dataset):
    from train.features import FeatureExtractor, features_for

    ds = noisy_set(dataset, 0.5)
    ds.features = features_for(ds.m, FeatureExtractor.tiny(seed=0, hidden=32), dataset.parent / "features",
                               log=lambda *a: None)
    torch.manual_seed(0)
    model = DVGFormer(DVGFormerConfig(**TINY, max_frames=6, residual_base="linear")).eval()
    batch = ds.batch(np.arange(len(ds)), ds.draw(np.random.default_rng(0), len(ds)))
    with torch.no_grad():
        noisy = model(batch)
        clean = model({k: v for k, v in batch.items() if k != "motion_input"})
        read_as_target = model({**batch, "motion": batch["motion_input"]})
    # reading the noisy history gives the prediction made from it; the target is `motion`
    torch.testing.assert_close(noisy["pred"], read_as_target["pred"])
    assert not torch.allclose(noisy["pred"], clean["pred"])
    expected = masked_l1(noisy["pred"], batch["motion"], batch["loss_mask"])
    torch.testing.assert_close(noisy["loss"], expected["loss"])


def test_future_mean_by_hand():
    """``future_mean``: the mean of the H·K motions from each frame's first; it counts only
    where all of them are in the window and counted in that component."""
    from train.model import future_mean

    motion = torch.arange(12.0).reshape(1, 4, 3, 1).expand(1, 4, 3, 2).clone()  # a_i = i, T 4, K 3
    mask = torch.ones(1, 4, 3, 2, dtype=torch.bool)
    mask[0, 3, 1, 1] = False  # motion 10's second component does not count
    mean, counts = future_mean(motion, mask, 2)
    # frame 0: motions 0…5 → 2.5; frame 1: 3…8 → 5.5; frame 2: 6…11 → 8.5; frame 3 runs past the window
    assert mean[0, :3, 0].tolist() == [2.5, 5.5, 8.5]
    assert counts[0, :, 0].tolist() == [True, True, True, False]
    assert counts[0, :, 1].tolist() == [True, True, False, False]


def test_anticipation_is_a_training_loss_only(dataset):
    """``dvgformer.anticipation_frames``: in training the loss adds the head's L1 against
    the mean of the next H frames' motions (weighted, in the motion L1's units); the
    predicted motions, the count and the validation loss are those of the same model
    without it. The head starts at zero: it first guesses the motion before the frame."""
    from train.features import FeatureExtractor, features_for
    from train.model import future_mean, previous_motions

    ds = window_set(dataset, weight=0.0)
    ds.features = features_for(ds.m, FeatureExtractor.tiny(seed=0, hidden=32), dataset.parent / "features",
                               log=lambda *a: None)
    batch = training_batch(ds, start_u=0.5)
    torch.manual_seed(0)
    plain = DVGFormer(DVGFormerConfig(**TINY, max_frames=6))
    torch.manual_seed(0)
    model = DVGFormer(DVGFormerConfig(**TINY, max_frames=6, anticipation_frames=2, anticipation_weight=0.5))
    model.load_state_dict(plain.state_dict(), strict=False)  # the same weights, plus the zero head
    assert set(model.state_dict()) - set(plain.state_dict()) == {"anticipation_head.weight",
                                                                 "anticipation_head.bias"}
    with torch.no_grad():
        for m in (plain, model):
            m.eval()
        evaluated = model(batch)
        torch.testing.assert_close(evaluated["loss"], plain(batch)["loss"])
        assert "anticipation_l1" not in evaluated
    for m in (plain, model):
        m.train()
    mine, theirs = model(batch), plain(batch)
    torch.testing.assert_close(mine["pred"].detach(), theirs["pred"].detach())
    assert float(mine["count"]) == float(theirs["count"])
    target, counts = future_mean(batch["motion"], batch["loss_mask"], 2)
    guess = previous_motions(batch["motion"])[:, :, 0]  # the zero head
    by_hand = torch.where(counts, (guess - target).abs(), 0.0).sum()
    assert float(mine["anticipation_l1"]) == pytest.approx(float(by_hand / counts.sum()), rel=1e-5)
    assert float(mine["err_sum"]) == pytest.approx(float(theirs["err_sum"]) + 0.5 * 5 * float(by_hand), rel=1e-5)
    # and it trains the model: the head gets a gradient, and through it the backbone
    mine["loss"].backward()
    assert model.anticipation_head.weight.grad.abs().sum() > 0


def test_a_run_with_anticipation_saves_a_checkpoint_inference_loads(dataset, tmp_path):
    from train.checkpoint import load_model

    run = tmp_path / "anticipating"
    Trainer(dataset, run, load_config(None, settings(max_steps=2, **{"dvgformer.anticipation_frames": 3})),
            log=lambda *a: None).run()
    saved = read_checkpoint(run / "checkpoint")
    assert saved.meta["model_config"]["anticipation_frames"] == 3
    assert "anticipation_head.weight" in saved.weights
    model = load_model(run / "checkpoint")[0]
    assert model.config.anticipation_frames == 3
    # a checkpoint from before the field: no head
    assert DVGFormerConfig.from_dict({k: v for k, v in saved.meta["model_config"].items()
                                      if not k.startswith("anticipation")}).anticipation_frames == 0


def test_reference_l1_scores_the_anticipation_head_beside_copying_and_blindfolded(dataset):
    """``model.anticipation``: a zero head guesses the motion before the frame, so it scores
    what copying scores and loses nothing blind-folded; a head that reads its input scores
    exactly what its guesses give by hand."""
    from train.model import future_mean
    from train.reference import reference_l1

    train_set, val_set = scored_sets(dataset)
    torch.manual_seed(0)
    model = DVGFormer(DVGFormerConfig(**TINY, max_frames=6, anticipation_frames=2)).eval()
    zero = reference_l1(train_set, val_set, model)["model"]["anticipation"]
    assert zero["frames"] == 2 and zero["model_l1"] == zero["copy_l1"] > 0
    assert zero["other_minus_own"]["difference"] == 0.0 and zero["minus_copy"]["difference"] == 0.0
    with torch.no_grad():
        model.anticipation_head.weight.normal_(0, 0.1)
    report = reference_l1(train_set, val_set, model, batch_size=3)["model"]["anticipation"]
    batch = val_set.batch(np.arange(len(val_set)))
    with torch.no_grad():
        hidden, read = model.frame_hidden(batch)
        guess = model.anticipation(hidden[:, :, model.config.boa_index], read)
    target, counts = future_mean(batch["motion"], batch["loss_mask"], 2)
    by_hand = torch.where(counts, (guess - target).abs(), 0.0).sum() / counts.sum()
    assert report["model_l1"] == pytest.approx(float(by_hand), rel=1e-5)
    assert report["copy_l1"] == pytest.approx(zero["copy_l1"], rel=1e-6)  # other batches: float32 sums
    assert report["other_images_l1"] != report["model_l1"]


def test_boa_sees_the_depth_grid_per_cell_and_decodes_as_it_trains():
    """``dvgformer.boa_sees_depth``: zero-initialised, the model computes what it does
    without it; trained (random last layer), ``<BoA>``'s input tells a depth grid from its
    mirror, and KV-cache decoding still equals teacher forcing."""
    from train.infer import generate

    torch.manual_seed(0)
    plain = DVGFormer(DVGFormerConfig(**TINY, max_frames=6)).eval()
    torch.manual_seed(0)
    model = DVGFormer(DVGFormerConfig(**TINY, max_frames=6, boa_sees_depth=True)).eval()
    model.load_state_dict(plain.state_dict(), strict=False)
    assert {k.split(".")[0] for k in set(model.state_dict()) - set(plain.state_dict())} == {"depth_view"}
    g = torch.Generator().manual_seed(3)
    dino, depth = torch.randn(6, 2, 45, 32, generator=g), torch.rand(6, 2, 5, 9, generator=g) + 0.1
    for m in (plain, model):  # heads with weights, as training gives them
        torch.manual_seed(1)
        m.head.reset_parameters()
    norm = Normalizer([0.0] * 6, [1.0] * 6)
    noise = torch.randn(2, 48, generator=g)
    features = lambda t, p, q: (dino[t], depth[t])
    torch.testing.assert_close(generate(model, norm, features, 6, noise)["motions"],
                               generate(plain, norm, features, 6, noise)["motions"])
    with torch.no_grad():
        model.depth_view[-1].weight.normal_(0, 0.3)
    left = depth[:1, :1]  # (1, 1, 5, 9)
    boa = lambda d: model.boa_tokens(torch.zeros(1, 1, 1, 6), (1, 1, 1), d)
    assert (boa(left) - boa(left.flip(-1))).abs().max() > 1e-3
    assert (plain.boa_tokens(torch.zeros(1, 1, 1, 6), (1, 1, 1), left)
            - plain.boa_tokens(torch.zeros(1, 1, 1, 6), (1, 1, 1), left.flip(-1))).abs().max() == 0
    cached = generate(model, norm, features, 6, noise)
    full = generate(model, norm, features, 6, noise, use_cache=False)
    torch.testing.assert_close(cached["motions"], full["motions"], atol=1e-5, rtol=0)
    pose = norm.pose_tokens(cached["positions"][:, :-1:5], cached["quats"][:, :-1:5])
    batch = {"pose": pose, "dino": dino.transpose(0, 1), "depth": depth.transpose(0, 1), "motion": cached["motions"],
             "noise": noise, "motion_mask": torch.ones(2, 6, 5, dtype=torch.bool), "fpv": torch.tensor([2, 2])}
    with torch.no_grad():
        torch.testing.assert_close(model(batch)["pred"], cached["motions"], atol=1e-5, rtol=0)
    # a checkpoint from before the field has no such input
    assert DVGFormerConfig.from_dict({k: v for k, v in model.config.to_dict().items()
                                      if k != "boa_sees_depth"}).boa_sees_depth is False


def _anticipating_model(head_std: float, seed: int):
    """A tiny DVGFormer with an anticipation head (random heads of ``head_std``), 6 frames of
    random features for 2 paths, and the guess its head makes at each ``<BoA>`` of a flown
    path teacher-forced: (model, norm, noise, features, guess_on(flown))."""
    torch.manual_seed(0)
    model = DVGFormer(DVGFormerConfig(**TINY, max_frames=6, anticipation_frames=2)).eval()
    with torch.no_grad():
        model.head.weight.normal_(0, 0.05)
        model.anticipation_head.weight.normal_(0, head_std)
    g = torch.Generator().manual_seed(seed)
    dino, depth = torch.randn(6, 2, 45, 32, generator=g), torch.rand(6, 2, 5, 9, generator=g) + 0.1
    features = lambda t, p, q: (dino[t], depth[t])
    norm, noise = Normalizer([0.0] * 6, [1.0] * 6), torch.randn(2, 48, generator=g)

    def guess_on(flown: dict) -> torch.Tensor:
        pose = norm.pose_tokens(flown["positions"][:, :-1:5], flown["quats"][:, :-1:5])
        batch = {"pose": pose, "dino": dino.transpose(0, 1), "depth": depth.transpose(0, 1),
                 "motion": flown["motions"], "noise": noise, "motion_mask": torch.ones(2, 6, 5, dtype=torch.bool),
                 "fpv": torch.tensor([2, 2])}
        with torch.no_grad():
            hidden, read = model.frame_hidden(batch)
            return model.anticipation(hidden[:, :, model.config.boa_index], read)  # (B, T, 6)
    return model, norm, noise, features, guess_on


def test_foresight_flies_the_anticipation_heads_guess_and_keeps_what_it_flew():
    """``foresight = 1``: every motion flown is the anticipation head's guess at its frame's
    ``<BoA>``, and the context holds the flown motions: teacher-forced on the path it flew,
    the model's head guesses exactly those motions (KV cache or not). A blend flies the
    share of each; a model without the head is refused."""
    from app.sim_commands import foresight_factory
    from train.infer import LearnedPolicy, generate

    model, norm, noise, features, guess_on = _anticipating_model(0.05, 3)
    flown = generate(model, norm, features, 6, noise, foresight=1.0)
    assert (flown["motions"] - flown["motions"][:, :, :1]).abs().max() == 0  # one guess per frame
    uncached = generate(model, norm, features, 6, noise, foresight=1.0, use_cache=False)
    torch.testing.assert_close(uncached["motions"], flown["motions"], atol=1e-5, rtol=0)
    guess = guess_on(flown)
    torch.testing.assert_close(guess, flown["motions"][:, :, 0], atol=1e-5, rtol=0)
    own = generate(model, norm, features, 6, noise)["motions"]
    half = generate(model, norm, features, 1, noise, foresight=0.5)["motions"]  # frame 0: same context
    torch.testing.assert_close(half, 0.5 * own[:, :1] + 0.5 * flown["motions"][:, :1], atol=1e-5, rtol=0)
    plain = DVGFormer(DVGFormerConfig(**TINY, max_frames=6)).eval()
    with pytest.raises(ValueError, match="anticipation head"):
        generate(plain, norm, features, 1, noise, foresight=1.0)
    with pytest.raises(ValueError, match="anticipation head"):
        LearnedPolicy(plain, norm, None, foresight=0.5)
    with pytest.raises(ValueError, match="BLEND"):
        foresight_factory("runs/x/checkpoint@1.5")


def test_ramped_foresight_eases_each_frame_from_the_last_flown_motion_to_the_guess():
    """``ramp``: motion k of a frame goes (k + 1)/K of the way from the previous frame's last
    flown motion to the foresight blend, so the frame ends on it; the first frame (nothing
    flown before it) is not ramped. Teacher-forced on the path it flew, the head guesses
    each frame's target again (the context holds the ramped motions), cache or not. The
    CLI flies it as ``dvgformer-foresight-ramp:CKPT@BLEND``; a ramp needs a blend."""
    from app.sim_commands import foresight_spec
    from train.infer import generate

    model, norm, noise, features, guess_on = _anticipating_model(0.5, 4)
    stepped = generate(model, norm, features, 6, noise, foresight=1.0)["motions"]
    ramped = generate(model, norm, features, 6, noise, foresight=1.0, ramp=True)
    flown = ramped["motions"]
    torch.testing.assert_close(flown[:, 0], stepped[:, 0], atol=1e-6, rtol=0)
    torch.testing.assert_close(generate(model, norm, features, 6, noise, foresight=1.0, ramp=True,
                                        use_cache=False)["motions"], flown, atol=1e-5, rtol=0)
    guess = guess_on(ramped)
    K = flown.shape[2]
    for t in range(1, 6):
        last = flown[:, t - 1, -1]
        for k in range(K):
            torch.testing.assert_close(flown[:, t, k], last + (k + 1) / K * (guess[:, t] - last), atol=1e-5, rtol=0)
    # the ramp is a real change: the stepped path jumps further between frames than the ramped one
    jump = lambda m: (m[:, 1:, 0] - m[:, :-1, -1]).abs().max()
    assert jump(flown) < jump(stepped)
    from sim.evaluate import POLICIES
    from app.sim_commands import add_parsers
    import argparse
    add_parsers(argparse.ArgumentParser().add_subparsers())
    assert POLICIES["dvgformer-foresight-ramp"].keywords == {"ramp": True}
    assert foresight_spec("runs/x/checkpoint@0.5") == ("runs/x/checkpoint", 0.5)
    with pytest.raises(ValueError, match="foresight > 0"):
        generate(model, norm, features, 1, noise, ramp=True)
