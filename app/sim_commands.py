"""``pipeline synth`` and ``pipeline evaluate`` (the flight simulator). Filled in by the
simulator work; ``add_parsers`` registers subcommands with ``set_defaults(func=...)``."""
from __future__ import annotations


def add_parsers(sub) -> None:
    pass
