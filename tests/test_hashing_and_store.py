import json
import os

import pyarrow as pa
import pytest

from manifests.hashing import ItemKeyer, canonical_json, sha256_json
from manifests.store import ManifestStore


def test_canonical_json_ignores_key_order_and_whitespace():
    a = {"b": [1, 2], "a": {"y": 1.5, "x": "é"}}
    b = json.loads('{ "a": {"x": "é", "y": 1.5}, "b": [1, 2] }')
    assert canonical_json(a) == canonical_json(b) == '{"a":{"x":"é","y":1.5},"b":[1,2]}'


def test_item_keyer_equals_hash_of_full_document():
    keyer = ItemKeyer("shot-split", "3", {"threshold": 27.0, "langs": ["en"]}, {"av": "18.1"})
    for version in ["abc", "0" * 64, 'quote"and\\slash']:
        expected = sha256_json({"stage": "shot-split", "code_version": "3",
                                "params": {"threshold": 27.0, "langs": ["en"]},
                                "libraries": {"av": "18.1"}, "input": version})
        assert keyer.key(version) == expected
    assert ItemKeyer("shot-split", "4", {"threshold": 27.0, "langs": ["en"]}, {"av": "18.1"}).key("abc") \
        != keyer.key("abc")


def _rows(key, n, status="ok"):
    return [{"item_key": key, "row_index": i, "row_id": f"{key}-{i}", "status": status,
             "value": f"{key}:{i}"} for i in range(n)]


def test_store_latest_part_supersedes_and_orphans_are_invisible(tmp_path):
    store = ManifestStore(tmp_path / "m", {"value": pa.string()})
    store.append(_rows("a", 2, "failed") + _rows("b", 1))
    store.append(_rows("a", 3))  # a retry of item a
    # A kill between writing a part and its commit marker leaves an orphan part.
    orphan = tmp_path / "m" / "part-00000099-deadbeef.parquet"
    orphan.write_bytes(b"half written")
    (tmp_path / "m" / ".tmp-123-part.parquet").write_bytes(b"junk")
    table = ManifestStore(tmp_path / "m", {"value": pa.string()}).read()
    assert sorted(zip(table["item_key"].to_pylist(), table["status"].to_pylist())) == \
        [("a", "ok")] * 3 + [("b", "ok")]
    removed = store.recover()
    assert sorted(removed) == [".tmp-123-part.parquet", orphan.name]
    assert not orphan.exists()
    view = store.view({"a"})
    assert view["value"].to_pylist() == ["a:0", "a:1", "a:2"]


def test_store_rejects_rows_that_do_not_fit_the_schema(tmp_path):
    store = ManifestStore(tmp_path / "m", {"value": pa.int64()})
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError)):
        store.append([{"item_key": "a", "row_index": 0, "value": "not a number"}])
    assert store.committed_parts() == []
    assert [p for p in os.listdir(tmp_path / "m") if not p.startswith(".")] == []
