"""The final manifest has one owner (issue 17): ``dataset/`` builds, stores, writes and
reads it; pose maths live in ``poses/`` with torch twins in ``train/``; one image route
from a picture to a model."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import train.testing
from tests.test_layers import ROOT

OWNERS = {"dataset", "poses"}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


def definitions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
    return names


def test_no_frame_table_schema_image_store_or_relative_pose_code_outside_dataset_and_poses():
    """What makes a final manifest is defined once: no module outside ``dataset/`` and
    ``poses/`` defines the tables, the image store, the sample or the relative pose, and
    none builds ``FRAME_SCHEMA`` rows itself (``pa.Table.from_pydict(..., schema=FRAME_SCHEMA)``)."""
    owned = {"FRAME_SCHEMA", "TRAJECTORY_COLUMNS", "TRAJECTORY_SCHEMA", "VIEW_SCHEMA", "MOTION_COLUMNS",
             "store_jpeg", "store_image", "write_image", "store_depth", "normalized_path", "relative_to_first",
             "relative_to", "unit_scale", "frame_table"}
    bad = []
    for path in sorted(ROOT.glob("*/**/*.py")):
        package = path.relative_to(ROOT).parts[0]
        if package in OWNERS or package in ("tests", "bench", "docs", ".venv") or package.startswith("."):
            continue
        text = path.read_text()
        for name in definitions(path) & owned:
            bad.append(f"{path.relative_to(ROOT)} defines {name}")
        if "schema=FRAME_SCHEMA" in text:
            bad.append(f"{path.relative_to(ROOT)} builds a frame table")
        if '"bji,btj->bti"' in text or "@ R0" in text:
            bad.append(f"{path.relative_to(ROOT)} re-references poses by hand")
    assert not bad, "\n".join(bad)


def test_every_writer_builds_frames_with_the_one_sample_builder():
    users = {"stages/normalize.py", "sim/synth.py", "app/import_release.py", "train/testing.py"}
    for rel in users:
        text = (ROOT / rel).read_text()
        assert "from dataset.sample import" in text and "frame_table(" in text, rel


def test_relative_pose_numpy_and_torch_twins_agree_on_random_poses():
    from poses.path import relative_to
    from poses.quaternion import canonical, normalise
    from train.geometry import canonical as torch_canonical
    from train.geometry import rereference

    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(4, 7, 3)) * 10, normalise(rng.normal(size=(4, 7, 4)))
    p0, q0 = rng.normal(size=(4, 3)) * 10, normalise(rng.normal(size=(4, 4)))
    a_p, a_q = relative_to(p0, q0, p, q)
    b_p, b_q = rereference(*(torch.from_numpy(x) for x in (p, q, p0, q0)))
    np.testing.assert_allclose(a_p, b_p.numpy(), atol=1e-10)
    np.testing.assert_allclose(a_q, b_q.numpy(), atol=1e-12)
    np.testing.assert_array_equal(canonical(a_q), torch_canonical(torch.from_numpy(a_q)).numpy())
    assert (canonical(a_q)[..., 0] >= 0).all()
    # and the origin itself comes out as the identity
    o_p, o_q = relative_to(p0, q0, p0[:, None], q0[:, None])
    np.testing.assert_allclose(o_p, 0, atol=1e-12)
    np.testing.assert_allclose(np.abs(o_q[..., 0]), 1, atol=1e-12)


@pytest.mark.parametrize("image_fps", [1, 3, 5])
def test_any_image_rate_trains_on_the_right_image_rows(tmp_path, image_fps):
    """An export at ``image_fps`` (normalize's param: 15 / image_fps motions per image)
    records it; the reader checks it and training takes its windows from those rows."""
    from dataset.reader import Manifest
    from train.data import DataConfig, Normalizer, WindowDataset
    from train.testing import make_tiny_manifest
    from train.trainer import Trainer, load_config

    per_image = 15 // image_fps
    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(61, 47),
                                 motions_per_image=per_image)
    m = Manifest(dataset)
    assert m.motions_per_image == per_image and m.n_images.tolist() == [-(-61 // per_image), -(-47 // per_image)]
    config = DataConfig(frames=4, motions_per_frame=per_image, val_fraction=0.0, flip_prob=0.0)
    windows = WindowDataset(m, "all", config, Normalizer.from_stats(m.stats, 0.02))
    batch = windows.batch([0])
    image_rows = m.offset[0] + np.arange(4) * per_image  # window 0 starts at the first image
    assert batch["image_id"][0].tolist() == m.image_id[image_rows].tolist()
    assert (batch["image_id"][0] >= 0).all()  # every one of them is an image row
    with pytest.raises(ValueError, match=f"has an image every {per_image} frames"):
        WindowDataset(m, "all", DataConfig(frames=4, motions_per_frame=per_image + 1), Normalizer.from_stats(m.stats, 0.02))
    # and the trainer takes the rate from the export, whatever the config's default
    settings = ["backbones=tiny", "batch_size=2", "grad_accum=1", "max_steps=1", "progress=false",
                "data.val_fraction=0", "dvgformer.hidden_size=32", "dvgformer.n_layer=1", "dvgformer.n_head=2"]
    trainer = Trainer(dataset, tmp_path / "run", load_config(None, settings), log=lambda *a: None)
    trainer.run()
    assert trainer.config.data.motions_per_frame == per_image == trainer.model.config.motions_per_frame
    # the simulator flies 5 motions per image: a model of another rate is refused by name, not flown
    from app.cli import main
    from train.infer import LearnedPolicy

    checkpoint = tmp_path / "run" / "checkpoint"
    if per_image == 5:
        assert LearnedPolicy.from_checkpoint(checkpoint).model.config.motions_per_frame == 5
    else:
        with pytest.raises(ValueError, match=f"predicts {per_image} motions per image"):
            LearnedPolicy.from_checkpoint(checkpoint)
        assert main(["evaluate", "--policy", f"dvgformer:{checkpoint}", "--out", str(tmp_path / "r")]) == 2
        assert not (tmp_path / "r").exists()


def test_a_manifest_whose_images_disagree_with_its_stats_is_refused(tmp_path):
    import json

    from dataset.reader import Manifest
    from train.testing import make_tiny_manifest

    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(30, 20))
    stats = json.loads((dataset / "stats.json").read_text())
    stats["motions_per_image"] = 3
    import os
    real = (dataset / "stats.json").resolve()
    os.chmod(real, 0o644)
    real.write_text(json.dumps(stats))
    with pytest.raises(ValueError, match="frame 3 lacks an image.*every 3 frames"):
        Manifest(dataset)


def test_one_image_route_gives_equal_features_for_the_export_and_the_policy(tmp_path):
    """A rendered frame through the export (stored JPEG, read back as training reads it)
    and through the policy's observation route gives the same features; a render of
    another size is an error, not a squash."""
    from dataset.images import ImageSizeError, observation, store_jpeg
    from sim.render import make_camera
    from sim.scenes import SceneConfig
    from sim.env import load_world
    from sim.scenes import scene_ids
    from train.features import FeatureExtractor, read_images

    scene = scene_ids("eval", 1, ("plain",))[0]
    world = load_world(scene, SceneConfig(size_m=240.0))
    camera = make_camera("168x294")
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # looking along +x, level
    center = np.array([0.0, 0.0, 40.0])
    image, _ = world.renderer.render(R, center, camera)
    _, rel = store_jpeg(image, tmp_path, 95)
    extractor = FeatureExtractor.tiny(0, 32)
    trained = extractor(read_images([tmp_path / rel]))
    flown = extractor(observation(image, (168, 294), 95)[None])
    for a, b in zip(trained, flown):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    raw = extractor(image[None])  # the render as it is, without the JPEG round trip: not what training saw
    assert not torch.equal(raw[0], trained[0])
    with pytest.raises(ImageSizeError, match="render at 168x294"):
        observation(world.renderer.render(R, center, make_camera("225x400"))[0], (168, 294), 95)


def test_a_learned_policy_is_one_module_and_one_registration(tmp_path, capsys):
    """tests/toy_policy.py registers a model; `pipeline train --model linear_toy` trains it
    and `pipeline evaluate --policy linear_toy:RUN/checkpoint` flies it, by name alone."""
    import json

    import tests.toy_policy  # noqa: F401  (the registration)
    from app.cli import main
    from train.testing import make_tiny_manifest

    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(45, 40))
    run = tmp_path / "toy"
    args = ["train", "--dataset", str(dataset), "--model", "linear_toy", "--out", str(run)]
    for s in ("backbones=tiny", "batch_size=2", "grad_accum=1", "max_steps=2", "progress=false", "data.val_fraction=0"):
        args += ["--set", s]
    assert main(args) == 0
    assert json.loads((run / "checkpoint" / "checkpoint.json").read_text())["model_kind"] == "linear_toy"
    out = tmp_path / "eval"
    assert main(["evaluate", "--policy", f"linear_toy:{run / 'checkpoint'}", "--policy", "straight", "--scenes", "1",
                 "--starts", "1", "--seconds", "1", "--kinds", "plain", "--jobs", "1", "--no-plots",
                 "--no-progress", "--scene-size", "240", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    toy = [label for label in report["summary"]["policies"] if label.startswith("toy")]
    assert toy and report["summary"]["policies"][toy[0]]["episodes"] == 1
    assert toy[0] in report["learned"]
