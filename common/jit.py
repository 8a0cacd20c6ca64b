"""The one way the project compiles its hot code: :func:`kernel`, a numba ``njit`` with the project's settings.

Why numba (issue 10): a tick of the bilateral pair is ~150 small float operations spread over plants, sensors,
observers, laws, the link model and the node's policy; in Python objects it cost 24-185 us, on a 100 us
real-time budget and in sweeps that need thousands of runs. Compiled, the same code (one implementation, still
read as its equation) runs in tens to hundreds of nanoseconds.

Settings, and why:

* ``cache=True``: compiled code is written to ``.numba-cache/<digest>/`` at the repository's root (or to
  ``$NUMBA_CACHE_DIR/teleop-<digest>/``), so only the first run of a given source tree compiles; later imports
  load it in well under a second. ``<digest>`` is a hash of every source file that defines or calls kernels
  (:func:`sources_digest`). Why not numba's own invalidation: numba keys a function's cache entry on its own
  file's time stamp only, so a kernel that calls a kernel of another file (the fused driver calls the sides'
  steps, the node calls the link model's) kept running the callee's *old* code after the callee's file changed
  (seen: a replay of a changed slave law gave the old law's figures, bit for bit, until the cache was cleared).
  A changed source tree therefore compiles afresh (tens of seconds to minutes on 2 cores; ``make warm``) and
  never runs stale code; the newest few trees' caches are kept, older ones removed.
* ``fastmath=False`` and numpy's error model: the same IEEE operations in the same order as the Python
  reading, so the compiled and uncompiled runs agree bit for bit (tests compare them).
* ``nogil=True``: a kernel never holds the GIL, so Zenoh's and telemetry's threads run beside a loop.
* no reference counting (numba's ``_nrt=False``) unless the kernel allocates (``@kernel(allocates=True)``):
  with numba's runtime (NRT) on, every array argument a kernel passes on to another kernel, and every view
  (``P[o:o + n]``) it makes, costs an atomic increment and decrement through a call into the runtime that LLVM
  cannot remove (its reference-count pruning gives up on branchy code): ~300 such calls a tick, ~40 % of the
  fused lockstep loop's compiled time (perf, issue 10). A kernel's arrays all belong to its Python caller,
  which holds them for the call, so the kernels need no counts; only a kernel that creates an array (the
  plant's split step and its matrix exponential, a sensor's noise block) must count, and says so. Without the
  runtime numba refuses to compile an allocation (``np.empty`` and the like fail to type), so a kernel that
  allocates and does not say so fails loudly at compilation, never at run time. Not caught: a kernel that is
  handed an array a callee created (a returned matrix) must count too, or the array is never freed; only
  the split step's chain returns arrays, and all of it says ``allocates=True``. The setting is explicit on
  every kernel, because numba hands a caller's setting on to the callees that do not set their own.
* ``forceinline=False`` unless a kernel asks (``@kernel(forceinline=True)``: LLVM's ``alwaysinline``): a call
  from one kernel to another passes each array as its whole descriptor (7 words for a vector, 9 for a
  matrix) on the stack, which for the small per-tick helpers (the link's heap moves, the receiver, the
  sensors, observers, drive, trajectories, ...) cost more than their work. Inlined by LLVM, after numba
  compiled the helper once, rather than by numba (``inline="always"``, which retypes the helper's code at
  every call site: the same speed, ~10-20 % more cold compilation). Explicit on every kernel, as above (a
  callee inherits a caller's setting otherwise).

Debugging: ``NUMBA_DISABLE_JIT=1`` runs every kernel as the plain Python it is written in (slow, but
steppable in a debugger); numba reads it at import. :data:`JIT_DISABLED` says which mode this process is in.

Compile time is the user's time: :func:`announce` prints once, before the first compilation in a process,
what is being compiled and why it takes a while (a cold cache takes tens of seconds on a loaded 2-core
machine), so no run is ever silently stuck. Real-time processes compile (or load from the cache) before their
start time, never inside their loop.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import time
from pathlib import Path

import numba

__all__ = ["JIT_DISABLED", "CACHE_DIR", "kernel", "announce", "sources_digest"]

#: True when ``NUMBA_DISABLE_JIT=1``: kernels run as plain Python
JIT_DISABLED = bool(int(os.environ.get("NUMBA_DISABLE_JIT", "0") or "0"))

_ROOT = Path(__file__).resolve().parent.parent
#: the packages whose modules may define or call kernels (a module that does imports this one)
_PACKAGES = ("common", "link", "master", "slave", "experiments", "teleop", "bench")
_KEEP_TREES = 3


def sources_digest(root: Path = _ROOT) -> str:
    """A hash of every module under the project's packages that mentions this module (defines or calls
    kernels), with the numba and Python versions: the key of the compiled-code cache (module docstring)."""
    h = hashlib.sha256(f"numba {numba.__version__} python {sys.version_info[:3]}".encode())
    for pkg in _PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            text = path.read_bytes()
            if b"common.jit" in text or b"@kernel" in text:
                h.update(str(path.relative_to(root)).encode() + b"\0" + text + b"\0")
    return h.hexdigest()[:16]


def _cache_dir() -> Path:
    digest = sources_digest()
    user = os.environ.get("NUMBA_CACHE_DIR", "").strip()
    base = Path(user) if user else _ROOT / ".numba-cache"
    name = ("teleop-" if user else "") + digest
    if base.name == name:        # a child process handed this process's own setting
        return base
    here = base / name
    if not here.is_dir():
        try:
            here.mkdir(parents=True, exist_ok=True)
            # keep the newest few source trees' caches (switching branches back and forth), drop the rest
            olds = sorted((d for d in base.iterdir() if d.is_dir() and d != here
                           and (d.name.startswith("teleop-") or not user)),
                          key=lambda d: d.stat().st_mtime, reverse=True)
            for d in olds[_KEEP_TREES - 1:]:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass         # a read-only tree: numba then falls back to its own locators, and says so
    return here


#: where compiled code is cached for this source tree
CACHE_DIR = _cache_dir()
numba.config.CACHE_DIR = str(CACHE_DIR)

_OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy", forceinline=False)
_announced = False


def kernel(fn=None, *, allocates: bool = False, **overrides):
    """Compile ``fn`` with the project's settings (``@kernel``; ``@kernel(allocates=True)`` for a kernel that
    creates arrays: it runs with numba's reference counting; ``@kernel(forceinline=True)`` for a small kernel
    on a hot path: see the module's docstring)."""
    opts = dict(_OPTIONS, _nrt=bool(allocates), **overrides)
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
