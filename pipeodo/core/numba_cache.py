"""Purge of numba's on-disk caches that a change in another file has made stale.

numba keys the cache of a compiled function by its own source file only (path, size and
modification time). A kernel that calls, or inlines, a numba function defined in another file
carries that callee's compiled code in its own cache, so after the callee's file changes it
keeps running the old code. A package whose kernels call across files therefore calls
:func:`purge_stale_caches` from its ``__init__`` with the files its kernels depend on: when
their contents change, every numba cache of the package is removed and recompiled on next use.

Imports nothing beyond the standard library (numba itself is not needed to purge).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Iterable

log = logging.getLogger(__name__)

STAMP_NAME = "numba-deps.sha1"
_CACHE_SUFFIXES = (".nbi", ".nbc")


def dependency_hash(dependency_files: Iterable[Path]) -> str:
    """SHA-1 of the concatenated contents of ``dependency_files`` (in the given order)."""
    return hashlib.sha1(b"".join(Path(p).read_bytes() for p in dependency_files)).hexdigest()


def purge_stale_caches(package_dir: Path, dependency_files: Iterable[Path]) -> bool:
    """Remove the numba caches (``*.nbi``, ``*.nbc``) under every ``__pycache__`` of ``package_dir``
    when the contents of ``dependency_files`` differ from the last call's; True if it purged.

    The hash is kept in ``package_dir/__pycache__/numba-deps.sha1``; the first call (no stamp)
    purges too. On a read-only install nothing is written (numba then compiles in memory or uses
    its own cache directory) and False is returned.
    """
    package_dir = Path(package_dir)
    try:
        digest = dependency_hash(dependency_files)
        stamp = package_dir / "__pycache__" / STAMP_NAME
        if stamp.exists() and stamp.read_text() == digest:
            return False
        for cache_dir in package_dir.rglob("__pycache__"):
            for f in cache_dir.iterdir():
                if f.suffix in _CACHE_SUFFIXES:
                    f.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError as exc:  # read-only install or a file gone: nothing to purge here
        log.debug("numba cache purge skipped for %s: %s", package_dir, exc)
        return False
    return True
