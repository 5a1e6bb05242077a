"""Optional just-in-time compilation of the numerical kernels with numba.

The kernels in ``ecu.kernels`` are plain Python over floats and numpy arrays; numba compiles
them to machine code (the 0.1 ms Euler loops of the plant and the observer run ~50x faster),
and without numba, or with ``CLUTCH_NO_JIT=1`` in the environment, the very same functions run
as Python. The results agree to rounding (a test compares both).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

JIT_ENABLED = False


def _passthrough(fn: F) -> F:
    return fn


njit: Callable[[F], F] = _passthrough
if os.environ.get("CLUTCH_NO_JIT", "") in ("", "0"):
    try:
        import numba

        def njit(fn: F) -> F:
            return numba.njit(cache=True, nogil=True)(fn)  # type: ignore[return-value]

        JIT_ENABLED = True
    except ImportError:  # pragma: no cover - numba is a dependency; this is the fallback
        pass
