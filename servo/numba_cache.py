"""Numba's on-disk cache, kept honest about the files a compiled function depends on.

Numba keys a cached function on the source file that defines it (its modification time
and size) and nothing else: "cache invalidation fails to recognize changes in symbols
defined in another file" (numba's Notes on Caching).  ``servo/kernel.py`` inlines the
dynamics of ``servo/dynamics.py``, ``twin/ik.py`` the kinematics and field of
``twin/kinematics.py`` and ``twin/magnetics.py``: an edit there alone would leave the old
machine code in use, silently.  :func:`invalidate_on_change` keeps a digest of those
files beside the cache and flushes the module's cached functions when it changes, before
anything has been compiled or loaded.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Sequence
from pathlib import Path


def _cached_dispatchers(module_name: str) -> list:
    from numba.core.registry import CPUDispatcher  # noqa: PLC0415 - numba is imported anyway

    mod = sys.modules[module_name]
    out = []
    for v in vars(mod).values():
        if isinstance(v, CPUDispatcher) and v.py_func.__module__ == module_name:
            cache = getattr(v, "_cache", None)
            if cache is not None and getattr(cache, "_cache_path", None):
                out.append(v)
    return out


def invalidate_on_change(module_name: str, deps: Sequence[str | Path]) -> bool:
    """Flush ``module_name``'s numba-cached functions if the files ``deps`` changed since
    their cache was written.  Call it at the end of the module, after its ``@njit``
    definitions.  Returns whether it flushed.  Never raises: a cache it cannot read or
    write is left to numba (at worst a recompile)."""
    try:
        disps = _cached_dispatchers(module_name)
        if not disps:
            return False
        h = hashlib.sha256()
        for d in deps:
            h.update(Path(d).read_bytes())
        digest = h.hexdigest()
        cache_dir = Path(disps[0]._cache._cache_path)
        stem = Path(sys.modules[module_name].__file__ or module_name).stem
        stamp = cache_dir / f"{stem}.deps.sha256"
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return False
        for disp in disps:
            disp._cache.flush()
        cache_dir.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest + "\n")
        return True
    except Exception:  # noqa: BLE001 - the cache is an optimization, never a failure
        return False
