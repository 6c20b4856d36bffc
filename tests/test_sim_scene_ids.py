"""Stable scene identities (issue 17 item 6): a scene type's seeds come from a fixed per-type
id (``sim.scenes.SCENE_TYPE_IDS``), not from its position in ``SCENE_TYPES``, so adding a
type changes no other type's scenes or starts."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

import sim.env
import sim.scenes
from sim.env import StartConfig, load_world, sample_start, start_rng
from sim.scenes import SCENE_TYPE_IDS, SCENE_TYPES, STYLES, SceneConfig, SceneId, make_scene

TINY = SceneConfig(size_m=120.0, cell_m=4.0)
STARTS = StartConfig(clear_ahead_m=10.0)
OLD_ORDER = ("arctic", "canyon", "cliff", "coast", "desert", "forest", "mountain", "plain", "river",
             "snowy_mountain", "city")
"""``SCENE_TYPES`` when seeds were ``SCENE_TYPES.index(kind)``: the ids keep those numbers."""


def fingerprint(kind: str) -> tuple[str, list]:
    """A hash of the scene's mesh and colours, and the first two start poses on it."""
    sid = SceneId(kind, 1_000_000 + 17)
    scene = make_scene(kind, sid.seed, TINY)
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes()
                                     for a in (scene.vertices, scene.faces, scene.colors, scene.materials)))
    world = load_world(sid, TINY)
    starts = [np.r_[sample_start(world, start_rng(sid, k, False), STARTS)[:2]].round(9).tolist() for k in range(2)]
    return digest.hexdigest(), starts


def test_type_ids_are_the_old_positions_so_committed_scenes_and_starts_stay():
    assert SCENE_TYPE_IDS == {kind: i for i, kind in enumerate(OLD_ORDER)}
    assert set(SCENE_TYPE_IDS) == set(SCENE_TYPES)
    assert len(set(SCENE_TYPE_IDS.values())) == len(SCENE_TYPE_IDS)
    with pytest.raises(ValueError, match="'badlands' has no id.*next unused number there: 11"):
        sim.scenes.scene_type_id("badlands")


def test_adding_a_scene_type_changes_no_existing_type(monkeypatch):
    before = {kind: fingerprint(kind) for kind in SCENE_TYPES}
    sim.env._WORLDS.clear()
    # a new type inserted in alphabetical order (between arctic and canyon), with the next id
    types = ("arctic", "badlands") + tuple(k for k in SCENE_TYPES if k != "arctic")
    monkeypatch.setattr(sim.scenes, "SCENE_TYPES", types)
    monkeypatch.setattr(sim.env, "SCENE_TYPES", types)
    monkeypatch.setitem(SCENE_TYPE_IDS, "badlands", 11)
    monkeypatch.setitem(STYLES, "badlands", STYLES["desert"])
    heights = sim.scenes._heights  # the new type's terrain: the desert's shape (its own seeds)
    monkeypatch.setattr(sim.scenes, "_heights",
                        lambda kind, grid, rng: heights("desert" if kind == "badlands" else kind, grid, rng))
    try:
        after = {kind: fingerprint(kind) for kind in OLD_ORDER}
        assert after == before
        # and the new type is a scene of its own, not a copy of the one whose style it borrows
        assert fingerprint("badlands")[0] != before["desert"][0]
    finally:
        sim.env._WORLDS.clear()
