"""DVGFormer and the RT-1 baseline: token layout, size, loss masking, decoding."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import train.testing
from poses.path import integrate as integrate_np
from train.baseline import RT1Baseline, RT1Config
from train.data import Normalizer
from train.geometry import integrate, rereference
from train.infer import generate
from train.model import DVGFormer, DVGFormerConfig, parameter_count, previous_motions

TINY = dict(hidden_size=48, n_layer=2, n_head=2, dino_dim=32, dropout=0.0)
NORM = Normalizer([0.0, 0, 1, 0, 0, 0], [0.1, 0.05, 0.1, 0.003, 0.02, 0.004], 0.02)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


def tiny_model(seed=0, head=1.0, **kw):
    """A tiny DVGFormer. With residual motions the correction head starts at zero (the
    model copies the previous motion); ``head`` gives it random weights instead, as
    training would (× ``head``), so that every input reaches the predictions; None keeps
    the initialisation."""
    torch.manual_seed(seed)
    model = DVGFormer(DVGFormerConfig(**{**TINY, **kw})).eval()
    if head is not None:
        model.head.reset_parameters()
        with torch.no_grad():
            model.head.weight.mul_(head)
            model.head.bias.mul_(head)
    return model


def decoding_model(residual):
    """For open-loop generation (``residual``: False, True or a ``residual_base``): a
    residual head making corrections of the size a trained one makes (the change from one
    15-fps motion to the next), not ones that random-walk the motions to ±100 in 150 steps;
    smaller still on the linear base, whose corrections accumulate twice."""
    base = residual if isinstance(residual, str) else "previous"
    head = 1.0 if not residual else (0.1 if base == "previous" else 0.002)
    return tiny_model(residual_motion=bool(residual), residual_base=base, head=head)


BOTH = pytest.mark.parametrize("residual", [True, "linear", False], ids=["residual", "residual-linear", "direct"])


def random_batch(B=3, T=30, C=32, d=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(B, T, 4, generator=g)
    return {"pose": torch.cat([torch.randn(B, T, 3, generator=g), q / q.norm(dim=-1, keepdim=True)], -1),
            "dino": torch.randn(B, T, 45, C, generator=g), "depth": torch.rand(B, T, 5, 9, generator=g) + 0.1,
            "motion": torch.randn(B, T, 5, 6, generator=g), "motion_mask": torch.ones(B, T, 5, dtype=torch.bool),
            "frame_mask": torch.ones(B, T, dtype=torch.bool), "noise": torch.randn(B, d, generator=g),
            "fpv": torch.tensor([0, 1, 2][:B]), "targets": torch.arange(T).expand(B, T).clone()}


def test_parameter_count_of_the_full_config():
    model = DVGFormer(DVGFormerConfig())
    trainable = parameter_count(model)
    gpt2 = parameter_count(model.transformer)
    print(f"\nDVGFormer (12 layers, 6 heads, 384-d): {trainable:,} trainable parameters "
          f"({gpt2:,} in GPT-2 blocks, {trainable - gpt2:,} in tokenizers, embeddings and head)")
    assert trainable == 24_867_078
    # The paper's "≈ 40 M" is this GPT-2 with its stock 50,257-token embedding table (unused
    # with inputs_embeds; we give it one row) and 1,024 learned positions: 41.0 M.
    stock = gpt2 + 50_257 * 384 + 1_024 * 384
    assert 40e6 < stock < 42e6
    frozen = parameter_count(model, trainable=False) - trainable
    assert frozen == model.transformer.wpe.weight.numel() + model.transformer.wte.weight.numel()
    assert not model.transformer.wpe.weight.any()


@BOTH
def test_token_layout_and_what_predicts_what(residual):
    c = DVGFormerConfig(**TINY)
    assert (c.tokens_per_frame, c.boa_index, c.image_tokens, c.max_tokens) == (52, 46, 45, 2 + 30 * 52)
    model = tiny_model(residual_motion=residual)
    b = random_batch(B=1, T=4)
    frames = model.frame_tokens(b["pose"], b["dino"], b["depth"], b["motion"])
    assert frames.shape == (1, 4, 52, 48)
    # position embedding: frame index on even channels, sub-frame index on odd ones
    pe = model.position(torch.tensor(2), torch.tensor(7))
    assert torch.equal(pe[0::2], model.frame_pe.weight[2]) and torch.equal(pe[1::2], model.sub_pe.weight[7])
    # causality: motion a_t^k changes only the predictions of a_t^{k+1} and later
    base = model(b)["pred"]
    b2 = {**b, "motion": b["motion"].clone()}
    b2["motion"][0, 2, 1] += 1.0
    changed = (model(b2)["pred"] - base).abs().amax(-1)[0] > 1e-6  # (T, 5)
    expected = torch.zeros(4, 5, dtype=torch.bool)
    expected[2, 2:] = True
    expected[3:] = True
    assert torch.equal(changed, expected)
    # the <FPV> token and the <Cond> noise both reach every prediction
    assert (model({**b, "fpv": torch.tensor([0])})["pred"] - model({**b, "fpv": torch.tensor([1])})["pred"]).abs().max() > 1e-4
    other_noise = torch.randn(1, 48, generator=torch.Generator().manual_seed(9))
    assert (model({**b, "noise": other_noise})["pred"] - base).abs().max() > 1e-4


def test_residual_motion_starts_as_copy_previous_and_boa_sees_the_previous_motion():
    model = tiny_model(residual_motion=True, head=None)
    assert not model.head.weight.any() and not model.head.bias.any()
    b = random_batch(B=2, T=4)
    previous = previous_motions(b["motion"])
    # the motion before a_t^0 is a_{t-1}^4, before a_t^k it is a_t^{k-1}; before the first, zero
    assert torch.equal(previous[:, 2, 0], b["motion"][:, 1, 4]) and torch.equal(previous[:, 2, 3], b["motion"][:, 2, 2])
    assert not previous[:, 0, 0].any()
    with torch.no_grad():
        out = model(b)
    assert torch.equal(out["pred"], previous)  # untrained: exactly the copy-previous predictor
    # <BoA> of frame t carries a_{t-1}^4 as input, and nothing else of the motions
    boa = lambda batch: model.frame_tokens(batch["pose"], batch["dino"], batch["depth"], batch["motion"])[:, :, 46]
    b2 = {**b, "motion": b["motion"].clone()}
    b2["motion"][:, 1, 4] += 1.0
    b2["motion"][:, 2, 1] += 1.0
    changed = (boa(b2) - boa(b)).abs().amax(-1) > 1e-6  # (B, T)
    assert changed[:, 2].all() and not changed[:, [0, 1, 3]].any()
    direct = tiny_model(residual_motion=False)
    tokens = lambda m, batch: m.frame_tokens(batch["pose"], batch["dino"], batch["depth"], batch["motion"])[:, :, 46]
    assert torch.equal(tokens(direct, b2), tokens(direct, b))  # the paper's <BoA>: a constant token


def test_the_linear_base_starts_as_the_linear_reference_predictor():
    from train.model import motion_base
    from train.reference import reference_predictions

    b = random_batch(B=2, T=4)
    linear = motion_base(b["motion"], "linear")
    flat, motion = linear.flatten(1, 2), b["motion"].flatten(1, 2)
    assert not flat[:, 0].any() and torch.equal(flat[:, 1], motion[:, 0])
    assert torch.allclose(flat[:, 7], 2 * motion[:, 6] - motion[:, 5])  # across a frame boundary too (k = 0 of frame 1: 7 = 5 + 2)
    assert torch.equal(linear, reference_predictions(b["motion"], np.zeros(6))["linear"])
    model = tiny_model(residual_motion=True, residual_base="linear", head=None)
    with torch.no_grad():
        assert torch.equal(model(b)["pred"], linear)  # untrained: exactly the linear predictor
    with pytest.raises(ValueError, match="residual_base"):
        motion_base(b["motion"], "cubic")


def test_a_config_saved_before_residual_motion_keeps_direct_prediction():
    saved = DVGFormerConfig(**TINY).to_dict()
    del saved["residual_motion"], saved["release_layout"]  # a checkpoint's model_config from before the fields
    # (the model registry builds a checkpoint's model through DVGFormerConfig.from_dict)
    model = DVGFormer(DVGFormerConfig.from_dict(saved))
    assert not model.config.residual_motion and not model.config.release_layout
    assert model.head.weight.any()  # the direct head keeps its random initialisation
    assert DVGFormerConfig(**TINY).residual_motion  # new training: residual
    assert DVGFormerConfig.from_dict(DVGFormerConfig(**TINY).to_dict()).residual_motion


def test_padding_is_excluded_from_the_loss():
    """A batch padded to 30 frames and its unpadded twin give the same loss."""
    for model in (tiny_model(), RT1Baseline(RT1Config(**TINY)).eval()):
        short = random_batch(B=2, T=12)
        short["motion_mask"][1, 11, 3:] = False  # the trajectory ends mid-frame
        padded = {k: v.clone() for k, v in random_batch(B=2, T=30, seed=1).items()}  # garbage after frame 12
        for k in ("pose", "dino", "depth", "motion", "motion_mask", "frame_mask"):
            padded[k][:, :12] = short[k]
        padded["motion_mask"][:, 12:] = False
        padded["frame_mask"][:, 12:] = False
        padded["noise"], padded["fpv"] = short["noise"], short["fpv"]
        padded["targets"] = torch.arange(30).expand(2, 30).clone()
        a, b = model(short), model(padded)
        assert torch.equal(a["count"], b["count"])
        assert abs(a["loss"].item() - b["loss"].item()) < 1e-6, model.kind
        assert torch.equal(model.count_targets(padded), b["count"])


def test_vectorised_integration_matches_the_pose_library():
    rng = np.random.default_rng(0)
    v, w = rng.normal(size=(300, 3)), rng.normal(size=(300, 3)) * 0.2
    q0 = rng.normal(size=4)
    q0 /= np.linalg.norm(q0)
    p, q = integrate_np([1.0, 2, 3], q0, v, w)
    tp, tq = integrate(torch.tensor([1.0, 2, 3], dtype=torch.float64), torch.tensor(q0), torch.tensor(v), torch.tensor(w))
    np.testing.assert_allclose(tp.numpy(), p, atol=1e-10)
    np.testing.assert_allclose(np.abs((tq.numpy() * q).sum(1)), 1, atol=1e-12)


def close(a, b, tol):
    """|a − b| ≤ tol · (1 + |b|) everywhere: float32 rounding grows with the motions' size
    (the linear base's open-loop motions reach ≈ 20 in 150 steps)."""
    return bool(((a - b).abs() <= tol * (1 + b.abs())).all())


def fixed_features(n, B, C=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    dino, depth = torch.randn(n, B, 45, C, generator=g), torch.rand(n, B, 5, 9, generator=g) + 0.1
    return lambda t, p, q: (dino[t], depth[t])


@BOTH
def test_kv_cache_generation_equals_full_recomputation_and_teacher_forcing(residual):
    model = decoding_model(residual)
    features = fixed_features(30, 2)
    noise = torch.randn(2, 48, generator=torch.Generator().manual_seed(1))
    cached = generate(model, NORM, features, 30, noise, fpv=True)
    full = generate(model, NORM, features, 30, noise, fpv=True, use_cache=False)
    assert close(cached["motions"], full["motions"], 1e-5)
    # and decoding follows the training layout: teacher forcing reproduces every motion
    pose = NORM.pose_tokens(cached["positions"][:, :-1:5], cached["quats"][:, :-1:5])
    dino = torch.stack([features(t, None, None)[0] for t in range(30)], 1)
    depth = torch.stack([features(t, None, None)[1] for t in range(30)], 1)
    batch = {"pose": pose, "dino": dino, "depth": depth, "motion": cached["motions"], "noise": noise,
             "motion_mask": torch.ones(2, 30, 5, dtype=torch.bool), "fpv": torch.tensor([1, 1])}
    with torch.no_grad():
        assert close(model(batch)["pred"], cached["motions"], 1e-5)


def test_cond_noise_controls_the_path():
    model = tiny_model()
    features = fixed_features(10, 1)
    z1, z2 = torch.randn(2, 1, 48, generator=torch.Generator().manual_seed(5))
    a, b, c = (generate(model, NORM, features, 10, z) for z in (z1, z1.clone(), z2))
    assert torch.equal(a["positions"], b["positions"])
    assert (a["positions"] - c["positions"]).abs().max() > 1e-3


@BOTH
def test_chunked_twenty_seconds_are_continuous_at_the_chunk_boundary(residual):
    model = decoding_model(residual)
    features = fixed_features(60, 1)
    noise = torch.randn(1, 48, generator=torch.Generator().manual_seed(2))
    out = generate(model, NORM, features, 60, noise)  # 20 s: chunks start at frames 0, 15, 30
    decoder = out["decoder"]
    assert decoder.rebuilds == 2 and decoder.chunk_start == 30
    positions, raw = out["positions"][0].double(), out["raw_motions"][0].flatten(0, 1).double()
    # one path, never restarted: it is the integration of all 300 motions from the start
    p, q = integrate_np(np.zeros(3), [1, 0, 0, 0], raw[:, :3].numpy(), raw[:, 3:].numpy())
    np.testing.assert_allclose(positions.numpy(), p, atol=1e-3)
    steps = positions.diff(dim=0).norm(dim=-1)
    np.testing.assert_allclose(steps.numpy(), raw[:, :3].norm(dim=-1).numpy(), rtol=1e-4)  # no jump anywhere
    # the frames after a boundary are what a fresh 10-s window would see: the last 15
    # frames, poses re-referenced to their first, the same noise; teacher-forced from
    # there, the model predicts the motions the chunked decoder produced
    start = 30
    frames = decoder.frames[start:]
    fp = torch.stack([f["position"] for f in frames], 1)
    fq = torch.stack([f["quat"] for f in frames], 1)
    rp, rq = rereference(fp, fq, fp[:, 0], fq[:, 0])
    assert rp[:, 0].abs().max() < 1e-5
    batch = {"pose": NORM.pose_tokens(rp, rq), "dino": torch.stack([f["dino"] for f in frames], 1),
             "depth": torch.stack([f["depth"] for f in frames], 1), "motion": out["motions"][:, start:],
             "motion_mask": torch.ones(1, 30, 5, dtype=torch.bool), "noise": noise, "fpv": torch.tensor([2])}
    with torch.no_grad():
        pred = model(batch)["pred"]
    assert close(pred[:, 15:], out["motions"][:, start + 15:], 1e-4)


def test_rt1_sees_six_frames_of_images_only():
    model = RT1Baseline(RT1Config(**TINY)).eval()
    b = random_batch(B=1, T=12)
    b["targets"] = torch.tensor([[8]])
    base = model(b)["pred"]
    for key, frame, changes in [("dino", 3, True), ("dino", 2, False), ("pose", 8, False), ("motion", 7, False),
                                ("dino", 9, False)]:
        b2 = {**b, key: b[key].clone()}
        b2[key][0, frame] += 1.0
        assert ((model(b2)["pred"] - base).abs().max() > 1e-5) == changes, (key, frame)


def test_a_run_from_before_residual_motion_resumes_only_as_direct(tmp_path):
    """A checkpoint whose config has no residual_motion trained direct predictions: resuming
    it under today's default is refused, naming the field; with the --set it resumes."""
    import json

    from train.trainer import Trainer, load_config

    dataset = train.testing.make_tiny_manifest(tmp_path / "work", videos=2, per_video=1, frames=(40, 30))
    sets = ["backbones=tiny", "batch_size=2", "grad_accum=1", "max_steps=2", "progress=false",
            "data.val_fraction=0.0", "dvgformer.hidden_size=32", "dvgformer.n_layer=1", "dvgformer.n_head=2",
            "dvgformer.dropout=0.0", "dvgformer.residual_motion=false"]
    run = tmp_path / "run"
    Trainer(dataset, run, load_config(None, sets), log=lambda *a: None).run(stop_after=1)  # "killed" after step 1
    marker = run / "checkpoint" / "checkpoint.json"
    meta = json.loads(marker.read_text())
    for config in (meta["train_config"]["dvgformer"], meta["model_config"]):  # as written before the fields
        del config["residual_motion"], config["release_layout"]
    marker.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"config \(dvgformer\.residual_motion: checkpoint False, now True\)"):
        Trainer(dataset, run, load_config(None, sets[:-1]), resume=True, log=lambda *a: None).run()
    assert Trainer(dataset, run, load_config(None, sets), resume=True, log=lambda *a: None).run()["steps"] == 2
