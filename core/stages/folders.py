"""Folders that a stage writes whole: made fresh beside the old one, then put in its place."""

from __future__ import annotations

import shutil
from pathlib import Path


def replace_dir(tmp: Path, final: Path) -> None:
    """Put a finished temporary folder in place of `final` (the old one goes only when the new one is complete)."""
    old = final.with_name(f".{final.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if final.is_symlink() or final.is_file():
        final.unlink()
    elif final.exists():
        final.rename(old)
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)


def fresh_dir(path: Path) -> Path:
    """`path` as an empty folder (what was there is removed)."""
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


__all__ = ["fresh_dir", "replace_dir"]
