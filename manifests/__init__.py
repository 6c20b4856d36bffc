"""Manifests: content hashing and atomic, sharded Parquet storage of stage rows."""
