"""Numba set-up for the project's compiled kernels: one on-disk cache per version of the source.

numba's ``cache=True`` keys a cached function on its own file's time stamp only: a kernel that
calls a function of another module keeps the *old* callee compiled into it after that module
changed, silently. To rule that out, the cache directory is named after a hash of every project
source file that defines compiled code (any ``.py`` file of ``plant_emulator``, ``controller`` or
``hil`` that mentions ``njit``): change one and everything recompiles once, into a new directory.

The directory is ``$NUMBA_CACHE_DIR/<hash>`` if that variable is set, else
``$XDG_CACHE_HOME/hil-ehs/numba/<hash>`` (``~/.cache/...``). This module must be imported before
any ``@njit`` decorator runs; ``plant_emulator/__init__.py`` does it first thing.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numba

_PACKAGES = ("plant_emulator", "controller", "hil")


def source_hash() -> str:
    """Hash of the project's compiled sources (file names and contents), 16 hex digits."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256(numba.__version__.encode())
    for package in _PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            data = path.read_bytes()
            if b"njit" in data:
                digest.update(str(path.relative_to(root)).encode())
                digest.update(data)
    return digest.hexdigest()[:16]


def cache_dir() -> Path:
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base:
        return Path(base) / source_hash()
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "hil-ehs" / "numba" / source_hash()


def configure() -> Path:
    """Point numba's cache at this source version's directory (idempotent)."""
    path = cache_dir()
    numba.config.CACHE_DIR = str(path)  # type: ignore[attr-defined]
    return path


def direct(kernel: Any) -> Any:
    """The compiled kernel's own entry point, without the dispatcher's per-call type resolution
    (a few microseconds per call with many array arguments), once it has exactly one compiled
    signature; else the dispatcher itself. Call it after a warm-up call with the loop's types:
    the entry point can never trigger a compilation, it only takes those types."""
    overloads = getattr(kernel, "overloads", None)
    if not overloads or len(overloads) != 1:
        return kernel
    (compiled,) = overloads.values()
    return getattr(compiled, "entry_point", kernel)


CACHE_DIR = configure()
