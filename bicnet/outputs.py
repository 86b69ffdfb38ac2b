"""The files a command will write, checked before it does any work.

A path that cannot be written (a directory, a folder that does not exist, no permission) is an
error that names it, raised before a minute of simulation or training, and no folder is created
on the way: a typo in a path should not leave a new directory tree behind.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def output_file(path: str | os.PathLike, flag: str, suffix: str | None = None) -> Path:
    """``path`` as a file this command may write (ValueError naming ``flag`` and the problem if not);
    ``suffix`` (".gif", ".png"): the extension the file must have."""
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"{flag} {path}: is a directory; give a file name, e.g. {out / ('out' + (suffix or ''))}")
    if suffix is not None and out.suffix.lower() != suffix:
        raise ValueError(f"{flag} {path}: the file is written as {suffix[1:].upper()}, so its name must end in "
                         f"{suffix}")
    folder = out.parent
    if not folder.is_dir():
        raise ValueError(f"{flag} {path}: the folder {folder} does not exist (create it first)")
    if not _writable(folder) or (out.exists() and not _can_append(out)):
        raise ValueError(f"{flag} {path}: not writable (permission denied or a read-only file system)")
    return out


def output_dir(path: str | os.PathLike, flag: str) -> Path:
    """``path`` as a directory this command may create or write into: an existing directory, or one
    whose nearest existing parent is a writable directory (ValueError naming ``flag`` if not)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{flag} {path}: is a file, not a directory")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{flag} {path}: {existing} is a file, not a directory")
    if not _writable(existing):
        raise ValueError(f"{flag} {path}: {existing} is not writable (permission denied or a read-only file system)")
    return out


def _writable(folder: Path) -> bool:
    """Whether a file can be created in ``folder``: tried, since permission bits do not tell for root
    or on a read-only mount."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _can_append(path: Path) -> bool:
    try:
        with open(path, "ab"):
            return True
    except OSError:
        return False
