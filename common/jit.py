"""The one way the project compiles its hot code: :func:`kernel`, a numba ``njit`` with the project's settings.

Why numba (issue 10): a tick of the bilateral pair is ~150 small float operations spread over plants, sensors,
observers, laws, the link model and the node's policy; in Python objects it cost 24-185 us, on a 100 us
real-time budget and in sweeps that need thousands of runs. Compiled, the same code (one implementation, still
read as its equation) runs in tens to hundreds of nanoseconds.

Settings, and why:

* ``cache=True``: compiled code is written next to the sources (``__pycache__``) or to ``$NUMBA_CACHE_DIR``,
  so only the first run on a fresh checkout compiles; later imports load it in well under a second.
* ``fastmath=False`` and numpy's error model: the same IEEE operations in the same order as the Python
  reading, so the compiled and uncompiled runs agree bit for bit (tests compare them).
* ``nogil=True``: a kernel never holds the GIL, so Zenoh's and telemetry's threads run beside a loop.

Debugging: ``NUMBA_DISABLE_JIT=1`` runs every kernel as the plain Python it is written in (slow, but
steppable in a debugger); numba reads it at import. :data:`JIT_DISABLED` says which mode this process is in.

Compile time is the user's time: :func:`announce` prints once, before the first compilation in a process,
what is being compiled and why it takes a while (a cold cache takes tens of seconds on a loaded 2-core
machine), so no run is ever silently stuck. Real-time processes compile (or load from the cache) before their
start time, never inside their loop.
"""

from __future__ import annotations

import os
import sys
import time

import numba

__all__ = ["JIT_DISABLED", "kernel", "announce"]

#: True when ``NUMBA_DISABLE_JIT=1``: kernels run as plain Python
JIT_DISABLED = bool(int(os.environ.get("NUMBA_DISABLE_JIT", "0") or "0"))

_OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
_announced = False


def kernel(fn=None, **overrides):
    """Compile ``fn`` with the project's settings (``@kernel`` or ``@kernel(inline="always")``)."""
    opts = dict(_OPTIONS, **overrides)
    if fn is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(fn)


def announce(what: str, stream=None) -> float:
    """Print once per process that compiled code is being prepared (``what``: for whom), and return the
    monotonic time it started, for the caller's "ready in N s" line."""
    global _announced
    t0 = time.monotonic()
    if not _announced and not JIT_DISABLED:
        _announced = True
        print(f"teleop: preparing the compiled simulation core for {what} (the first run on a fresh checkout "
              f"compiles it: up to a minute on a loaded machine; cached afterwards)",
              file=stream or sys.stderr, flush=True)
    return t0
