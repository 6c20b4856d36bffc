"""The reference predictors (train/reference.py): constant, copy-previous, linear
extrapolation, on the models' own validation windows, targets and loss mask."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

import train.testing
from app.cli import main
from train.data import DataConfig, Manifest, Normalizer, WindowDataset
from train.reference import _L1, reference_l1, reference_predictions
from train.testing import make_tiny_manifest

FRAMES = (160, 45, 50, 40, 60, 33)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_tiny_manifest(tmp_path_factory.mktemp("work"), videos=3, per_video=2, frames=FRAMES)


def test_hand_computed_on_one_window():
    """Motions a_i = i² (every component), i = 0 … 9, over two frames of five."""
    a = torch.arange(10.0) ** 2
    motion = a.reshape(1, 2, 5, 1).expand(1, 2, 5, 6)
    pred = reference_predictions(motion, np.full(6, 3.0))
    # copy-previous: 0 first (nothing before the window), then a_{i-1}; across the frame
    # boundary too (a_1^0 is predicted as a_0^4)
    assert pred["copy_previous"][0, :, :, 0].flatten().tolist() == [0, 0, 1, 4, 9, 16, 25, 36, 49, 64]
    # linear: 0, then a_0 (one motion before), then 2a_{i-1} − a_{i-2} = i² − 2
    assert pred["linear"][0, :, :, 0].flatten().tolist() == [0, 0, 2, 7, 14, 23, 34, 47, 62, 79]
    assert (pred["constant"] == 3.0).all()
    mask = torch.ones(1, 2, 5, 6, dtype=torch.bool)
    mask[0, 1, 4, :3] = False  # the last motion's translation does not count
    scores = {}
    for name, p in pred.items():
        s = _L1(5)
        s.add(p, motion, mask)
        scores[name] = s.result()
    # |error| per motion — copy: 0, 1, 3, 5, …, 17 (2i − 1); linear: 0, 1, 2, …, 2; the
    # last motion counts 3 components of 6: L1 = (6·Σ_{i<9} e_i + 3·e_9) / 57
    copy_err = [0] + [2 * i - 1 for i in range(1, 10)]
    lin_err = [0, 1] + [2] * 8
    const_err = [abs(i * i - 3) for i in range(10)]
    for name, err in (("copy_previous", copy_err), ("linear", lin_err), ("constant", const_err)):
        assert scores[name]["l1"] == pytest.approx((6 * sum(err[:9]) + 3 * err[9]) / 57, rel=1e-6), name
    # by the index k in the frame: k = 0 holds motions 0 and 5
    assert scores["copy_previous"]["l1_by_k"][0] == pytest.approx((0 + 9) / 2)
    assert scores["linear"]["l1_by_k"][4] == pytest.approx((2 * 6 + 2 * 3) / 9)


def by_hand(m: Manifest, norm: Normalizer, config: DataConfig, train_traj, val_traj) -> dict:
    """The three L1s, computed the long way: one trajectory, one window, one motion at a time."""
    K, T = config.motions_per_frame, config.frames
    translation = np.array([True, True, True, False, False, False])

    def counts(k):
        return ~translation | m.translation_observable[k] | (not config.mask_unobservable_translation)

    values = [[] for _ in range(6)]
    for k in train_traj:
        for row in range(m.offset[k], m.offset[k] + m.n_frames[k]):
            if not np.isnan(m.motion[row]).any():
                for j in np.flatnonzero(counts(k)):
                    values[j].append(norm.normalise_motions(m.motion[row])[j])
    median = np.array([np.median(v) for v in values])
    err = {"constant": 0.0, "copy_previous": 0.0, "linear": 0.0}
    count = 0
    for k in val_traj:
        n_images = -(-m.n_frames[k] // K)
        for first_image in range(0, n_images, T):
            start = m.offset[k] + first_image * K
            stop = min(start + T * K, m.offset[k] + m.n_frames[k])
            window = [None if np.isnan(m.motion[r]).any() else norm.normalise_motions(m.motion[r])
                      for r in range(start, stop)]
            seen = lambda i: np.zeros(6) if i < 0 or window[i] is None else window[i]  # noqa: E731
            for i, target in enumerate(window):
                if target is None:
                    continue
                guesses = {"constant": median, "copy_previous": seen(i - 1),
                           "linear": seen(i - 1) if i < 2 else 2 * seen(i - 1) - seen(i - 2)}
                for name, guess in guesses.items():
                    err[name] += np.abs(guess - target)[counts(k)].sum()
                count += int(counts(k).sum())
    return {name: e / count for name, e in err.items()} | {"count": count, "median": median}


def test_the_report_equals_a_computation_by_hand_on_a_tiny_manifest(dataset):
    m = Manifest(dataset)
    m.translation_observable[[1, 4]] = False  # two pans: their translation does not count
    config = DataConfig(val_fraction=0.5)
    norm = Normalizer.from_stats(m.stats, config.position_scale)
    train_set, val_set = WindowDataset(m, "train", config, norm), WindowDataset(m, "val", config, norm)
    val_traj = sorted(set(val_set.window_traj))
    assert len(val_set) > len(val_traj)  # a trajectory longer than 10 s: two windows, the second restarts
    assert (~m.translation_observable[val_traj]).any()
    report = reference_l1(train_set, val_set)
    expected = by_hand(m, norm, config, sorted(set(train_set.window_traj)), val_traj)
    assert report["counted_components"] == expected["count"]
    np.testing.assert_allclose(report["constant_median"], expected["median"], rtol=1e-12)
    for name in ("constant", "copy_previous", "linear"):
        assert report[name]["l1"] == pytest.approx(expected[name], rel=1e-5), name
    # smooth synthetic paths: linear extrapolation < copy-previous < constant
    assert report["linear"]["l1"] < report["copy_previous"]["l1"] < report["constant"]["l1"]


def test_pipeline_train_writes_the_report_and_the_command_gives_the_same(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    sets = {"model": "dvgformer", "backbones": "tiny", "batch_size": 2, "grad_accum": 1, "max_steps": 3,
            "progress": "false", "log_every": 1, "eval_every": 1000, "checkpoint_every": 1000,
            "data.val_fraction": 0.5, "dvgformer.hidden_size": 32, "dvgformer.n_layer": 1,
            "dvgformer.n_head": 2, "dvgformer.dropout": 0.0}
    args = [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    assert main(["train", "--dataset", str(dataset), "--out", str(out), *args]) == 0
    report = json.loads((out / "reference_l1.json").read_text())
    with (out / "metrics.csv").open() as f:
        final_val = float(list(csv.DictReader(f))[-1]["val_loss"])
    # the model scored beside the references is scored exactly as validation scores it
    assert report["model"]["kind"] == "dvgformer"
    assert report["model"]["l1"] == pytest.approx(final_val, rel=1e-5)
    # and against each predictor on the same windows, with a paired interval around the difference
    for name in ("constant", "copy_previous", "linear"):
        minus = report["model"]["minus"][name]
        assert minus["difference"] == pytest.approx(report["model"]["l1"] - report[name]["l1"], abs=1e-6)
        assert minus["interval95"][0] <= minus["difference"] <= minus["interval95"][1]
        assert minus["windows"] == report["val_windows"]
    capsys.readouterr()
    assert main(["reference-l1", "--dataset", str(dataset), "--out", str(tmp_path / "ref.json"), *args]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert alone == json.loads((tmp_path / "ref.json").read_text())
    for name in ("constant", "copy_previous", "linear"):
        assert alone[name] == report[name]
    assert main(["reference-l1", "--dataset", str(dataset), "--set", "data.val_fraction=0"]) == 2
    assert "no validation windows" in capsys.readouterr().err
    # a saved checkpoint re-scored later: the report training wrote, blindfolded score included
    assert main(["reference-l1", "--dataset", str(dataset), "--checkpoint", str(out / "checkpoint")]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["model"]["l1"] == pytest.approx(report["model"]["l1"], rel=1e-5)
    assert again["model"]["other_images"]["l1"] == pytest.approx(report["model"]["other_images"]["l1"], rel=1e-5)
    assert again["model"]["departures"]["steps"] == report["model"]["departures"]["steps"]
    assert again["model"]["departures"]["agree"] == pytest.approx(report["model"]["departures"]["agree"], abs=1e-9)
    first = report["model"]["first_motion"]
    assert first["windows"] == report["val_windows"]
    assert again["model"]["first_motion"]["model_l1"] == pytest.approx(first["model_l1"], rel=1e-5)
    assert main(["reference-l1", "--dataset", str(dataset), "--checkpoint", str(out / "checkpoint"), *args]) == 2
    assert "leave out --config and --set" in capsys.readouterr().err


def test_the_paired_interval_resamples_windows_and_cancels_their_difficulty():
    from train.reference import paired_l1_difference

    rng = np.random.default_rng(0)
    count = rng.integers(50, 100, 40).astype(float)
    hard = rng.uniform(0.1, 10.0, 40) * count  # windows of very different difficulty
    better = paired_l1_difference(0.9 * hard, hard, count)  # a: 10 % less error on every window
    assert better["difference"] == pytest.approx(-0.1 * hard.sum() / count.sum())
    assert better["interval95"][1] < 0 and better["windows"] == 40  # paired: clearly below 0
    same = paired_l1_difference(hard, hard, count)
    assert same["difference"] == 0 and same["interval95"] == [0.0, 0.0]
    noise = paired_l1_difference(hard + rng.normal(0, 1, 40) * count, hard, count)
    assert noise["interval95"][0] < 0 < noise["interval95"][1]  # zero-mean noise: the interval straddles 0


def test_departure_steps_and_their_sign_agreement_by_hand():
    """``model.departures``: a step of 3 std on vz from motion 8 of a 10-motion window on
    departs from linear extrapolation at 8 (+3) and 9 (−3, predictable once 8 is seen):
    the onset is 8. Two spikes (ωx, −2 at motion 3 and +1.5 at motion 4, with their tails
    to 6) add an onset at 3, not 4 (it follows a departure). A model that departs + at 8
    and + at 3 agrees once in two; one that never departs (the linear base itself) agrees
    nowhere. A second window, the vz step with its translation out of the loss and a
    yaw-rate hold of 2 std that stops at motion 5 (departing −2 against its own sign), has
    none: a stop is not a start."""
    from train.model import motion_base
    from train.reference import _Departures

    motion = torch.zeros(2, 2, 5, 6)
    motion.view(2, 10, 6)[:, 8:, 2] = 3.0  # motion 8 = frame 1, k 3, on
    motion.view(2, 10, 6)[0, 3, 3] = -2.0  # linear base at 4: −4, at 5: 2·1.5 + 2 = 5
    motion.view(2, 10, 6)[0, 4, 3] = 1.5
    mask = torch.ones(2, 2, 5, 6, dtype=torch.bool)
    mask[1, :, :, :3] = False
    motion.view(2, 10, 6)[1, :5, 4] = 2.0
    base = motion_base(motion, "linear")
    flat = (motion - base).view(2, 10, 6)
    assert flat[0, :, 2].tolist() == [0, 0, 0, 0, 0, 0, 0, 0, 3, -3]
    assert flat[0, :, 3].tolist() == [0, 0, 0, -2, 5.5, -5, 1.5, 0, 0, 0]
    steps, component = _Departures.steps_of(motion, mask, base)
    assert steps[0].flatten().nonzero().flatten().tolist() == [3, 8]
    assert component[0].flatten()[[3, 8]].tolist() == [3, 2]
    assert (motion - base).view(2, 10, 6)[1, 5, 4] == -2.0 and not steps[1].any()
    pred = base.clone()
    pred.view(2, 10, 6)[0, 8, 2] += 1.0  # the flight's way (+)
    pred.view(2, 10, 6)[0, 3, 3] += 0.5  # the wrong way (the flight goes −)
    d = _Departures()
    d.add(motion, mask, base, pred, base)
    score = d.score()
    assert (score["steps"], score["windows"]) == (2, 1)
    assert score["agree"] == pytest.approx(1 / 2)
    assert score["other_images_agree"] == 0.0
    # Σ|error| over the 6 counted components at 3 and 8: linear 2 + 3, the model 2.5 + 2
    assert score["linear_l1"] == pytest.approx(5 / 12)
    assert score["l1"] == pytest.approx(4.5 / 12)
    assert score["minus_linear"]["difference"] == pytest.approx(-0.5 / 12)


def test_the_first_motion_scores_each_windows_history_free_motion_by_hand():
    """``model.first_motion``: only motion k = 0 of frame 0 of each window counts. Two
    windows, 2 components counted in the first (one masked out), 3 in the second."""
    from train.reference import _L1, first_motion_report

    target = torch.zeros(2, 2, 5, 3)
    target[:, :, :, :] = 9.0  # every other motion: far off, never counted
    target[0, 0, 0] = torch.tensor([1.0, 2.0, 4.0])
    target[1, 0, 0] = torch.tensor([-1.0, 0.0, 1.0])
    mask = torch.ones(2, 2, 5, 3, dtype=torch.bool)
    mask[0, 0, 0, 2] = False
    own = torch.zeros_like(target)
    own[0, 0, 0] = torch.tensor([1.0, 1.0, 0.0])  # errors 0, 1 (the third is masked)
    own[1, 0, 0] = torch.tensor([-1.0, 0.0, 0.0])  # errors 0, 0, 1
    blind = torch.zeros_like(target)  # errors 1, 2 and 1, 0, 1
    scores = {name: _L1(1) for name in ("model", "other_images", "constant", "mean")}
    head = lambda x: x[:, :1, :1]
    for name, pred in (("model", own), ("other_images", blind), ("constant", torch.full_like(target, 1.0)),
                       ("mean", torch.zeros_like(target))):
        scores[name].add(head(pred), head(target), head(mask))
    r = first_motion_report(scores)
    assert r["windows"] == 2
    assert r["model_l1"] == pytest.approx(2 / 5)
    assert r["other_images_l1"] == r["mean_l1"] == pytest.approx(5 / 5)
    assert r["constant_l1"] == pytest.approx((0 + 1 + 2 + 1 + 0) / 5)
    assert r["other_minus_own"]["difference"] == pytest.approx(3 / 5)
    assert r["minus_mean"]["difference"] == pytest.approx(-3 / 5)
