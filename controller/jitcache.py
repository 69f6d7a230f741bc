"""(A copy of sim/jitcache.py: the real-time layer imports no other layer.)

Where numba keeps the compiled kernels of this project, keyed by the sources.

numba invalidates a cached function only when *its own* file changes, but a runner inlines
and links kernels from other files (and freezes their layout constants). So every kernel of
the project is cached in a folder named after a hash of all kernel sources: any change to any
of them starts a fresh cache, and stale machine code can never run. This must run before the
first ``@njit(cache=True)`` of the project is defined; ``sim/__init__.py`` and
``controller/__init__.py`` call it (a copy in controller, which imports no other layer).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

_ROOT = Path(__file__).resolve().parent.parent
_SOURCES = ("sim", "controller", "ocm/loop")


def sources_hash() -> str:
    h = hashlib.sha256()
    for entry in _SOURCES:
        p = _ROOT / entry
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            if f.exists():
                h.update(f.relative_to(_ROOT).as_posix().encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def configure() -> str:
    """Point numba's cache at <parent>/ocm-<hash>; parent: $NUMBA_CACHE_DIR or ~/.cache/ocm."""
    if getattr(numba.config, "_ocm_cache_dir", None):
        return numba.config._ocm_cache_dir
    parent = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "ocm"
    )
    path = os.path.join(parent, f"ocm-{sources_hash()}")
    numba.config.CACHE_DIR = path
    numba.config._ocm_cache_dir = path
    return path
