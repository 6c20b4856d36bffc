"""Result folders that are old or new, never a mix, and never someone else's.

Every command that writes a result folder (``pipeline evaluate --out R``, a training
run's checkpoint, a synthetic set's or an import's export) builds it whole in a staging
folder beside its target, named ``.staging-<target name>-<id>``, then publishes it with
``publish_folder``: one ``renameat2(RENAME_EXCHANGE)`` swaps the finished folder with the
old one, so a reader (or a ``kill -9``) sees either the old folder or the new one, then
the old one, now under the staging name, is removed. A killed command leaves at most a
staging folder, which the next command on that target removes (``clear_staging``) before
it starts.

What it did not create it does not delete: a target that exists and does not carry the
command's marker file (``report.json`` for a report, ``checkpoint.json`` for a
checkpoint, ...) is refused with ``ForeignFolderError`` naming it.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import uuid
from pathlib import Path

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
_libc = None


class ForeignFolderError(ValueError):
    """The target exists and was not made by the command that would replace it."""


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux ≥ 3.15). False where the call is missing
    or the filesystem does not support it."""
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    fn = getattr(_libc, "renameat2", None)
    if fn is None:
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def staging_folder(target: str | Path) -> Path:
    """A fresh empty staging folder beside ``target`` (same filesystem, so rename works)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    folder = target.parent / f".staging-{target.name}-{uuid.uuid4().hex[:8]}"
    folder.mkdir()
    return folder


def clear_staging(target: str | Path) -> list[Path]:
    """Remove the staging folders a killed command left for ``target``; returns them."""
    target = Path(target)
    if not target.parent.is_dir():
        return []
    left = sorted(target.parent.glob(f".staging-{target.name}-*"))
    for folder in left:
        shutil.rmtree(folder, ignore_errors=True)
    return left


def check_replaceable(target: str | Path, marker: str, what: str) -> None:
    """Raise ``ForeignFolderError`` unless ``target`` is absent, an empty folder, or a
    folder holding ``marker`` (one this kind of command wrote)."""
    target = Path(target)
    if not target.exists() and not target.is_symlink():
        return
    if not target.is_dir():
        raise ForeignFolderError(f"{target} exists and is not a folder: give another path for the {what}")
    if any(target.iterdir()) and not (target / marker).exists():
        raise ForeignFolderError(f"{target} is a folder this command did not write (no {marker} in it): "
                                 f"it is left alone; move it away or give another path for the {what}")


def publish_folder(staging: Path, target: str | Path, marker: str, what: str) -> Path:
    """Replace ``target`` by the finished ``staging`` folder in one step; returns ``target``.
    ``marker`` and ``what`` as in ``check_replaceable`` (checked again here: the target may
    have changed since the command started)."""
    target = Path(target)
    check_replaceable(target, marker, what)
    if not target.exists():
        os.rename(staging, target)
    elif _exchange(staging, target):
        shutil.rmtree(staging)  # now the old folder
    else:  # no RENAME_EXCHANGE here: a short window with no target, never a mix
        old = target.parent / f".staging-{target.name}-old-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        os.rename(staging, target)
        shutil.rmtree(old)
    return target
