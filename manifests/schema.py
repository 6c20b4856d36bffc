"""The columns every manifest row has, whatever its stage.

A stage adds its own typed payload columns (``Stage.columns``). ``status`` is ``ok``,
``dropped`` (with ``reason``) or ``failed`` (with ``error_class``, ``error_message``,
``attempt`` and ``host``). ``data_version`` hashes the payload only, so downstream item
keys change exactly when upstream content changes, not when it is merely recomputed.
"""
from __future__ import annotations

import pyarrow as pa

STATUSES = ("ok", "dropped", "failed")

BASE_COLUMNS: dict[str, pa.DataType] = {
    "item_key": pa.string(),
    "row_index": pa.int32(),
    "row_id": pa.string(),
    "input_id": pa.string(),
    "data_version": pa.string(),
    "status": pa.string(),
    "reason": pa.string(),
    "error_class": pa.string(),
    "error_message": pa.string(),
    "attempt": pa.int32(),
    "host": pa.string(),
    "elapsed_s": pa.float64(),
    "finished_at": pa.string(),
}

# Columns that differ between two runs of the same work; everything else must match.
VOLATILE_COLUMNS = ("host", "elapsed_s", "finished_at", "attempt")


def arrow_schema(payload: dict[str, pa.DataType]) -> pa.Schema:
    clash = set(payload) & set(BASE_COLUMNS)
    if clash:
        raise ValueError(f"stage columns shadow base columns: {sorted(clash)}")
    return pa.schema([pa.field(n, t) for n, t in {**BASE_COLUMNS, **payload}.items()])
