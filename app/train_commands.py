"""``pipeline train`` (DVGFormer and the RT-1-style baseline). Filled in by the training
work; ``add_parsers`` registers subcommands with ``set_defaults(func=...)``."""
from __future__ import annotations


def add_parsers(sub) -> None:
    pass
