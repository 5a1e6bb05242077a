"""Optional just-in-time compilation of the numerical kernels with numba.

The kernels in ``ecu.kernels`` are plain Python over floats and numpy arrays; numba compiles
them to machine code (the 0.1 ms Euler loops of the plant and the observer run ~50x faster),
and without numba, or with ``CLUTCH_NO_JIT=1`` in the environment, the very same functions run
as Python. The results agree to rounding (a test compares both).

numba caches the machine code on disk (``cache=True``: ``__pycache__`` beside each source)
and invalidates a function's entry when its own source file changes, but not when a
function it calls from another file does (a documented limit of numba's cache): an edited
``ecu.controller.decide`` would leave the cached ``ecu.core.sample_step``, which compiles
it in, running the old decision. So a stamp of every file with compiled functions
(``KERNEL_SOURCES``) is kept beside the cache, and when any of them changed, the cache
entries of all of them are removed before the first compiled call (``refresh_cache``).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

JIT_ENABLED = False


def _passthrough(fn: F) -> F:
    return fn


#: every module with functions compiled through ``njit``, relative to the repository root
#: (a test checks the list against the sources)
KERNEL_SOURCES = ("ecu/kernels.py", "ecu/controller.py", "ecu/core.py", "ecu/valves.py",
                  "sim_bus/plant_kernels.py", "sim_bus/cosim_kernels.py")
STAMP_NAME = "clutch-kernel-sources.sha256"


def refresh_cache(root: Path, sources: tuple[str, ...] = KERNEL_SOURCES) -> bool:
    """Remove numba's cache entries (``__pycache__/<module>.*.nbi|nbc``) of every file of
    ``sources`` under ``root`` when any of those files changed since the stamp was written;
    return whether it did. Concurrent processes may remove the same entries: numba
    tolerates missing cache files and compiles afresh."""
    files = [root / name for name in sources if (root / name).is_file()]
    if not files:
        return False
    digest = hashlib.sha256(b"".join(f.read_bytes() for f in files)).hexdigest()
    stamp = files[0].parent / "__pycache__" / STAMP_NAME
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass  # no stamp yet: the entries, if any, may be stale
    try:
        for f in files:
            for entry in (f.parent / "__pycache__").glob(f"{f.stem}.*.nb[ic]"):
                entry.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        tmp = stamp.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(digest)
        tmp.replace(stamp)
    except OSError:  # a read-only installation: numba caches elsewhere, per file
        return False
    return True


njit: Callable[[F], F] = _passthrough
if os.environ.get("CLUTCH_NO_JIT", "") in ("", "0"):
    try:
        import numba

        refresh_cache(Path(__file__).resolve().parent.parent)

        def njit(fn: F) -> F:
            return numba.njit(cache=True, nogil=True)(fn)  # type: ignore[return-value]

        JIT_ENABLED = True
    except ImportError:  # pragma: no cover - numba is a dependency; this is the fallback
        pass
