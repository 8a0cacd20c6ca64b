"""Provenance of a run: the project's git commit and the versions of Python and the dependencies.

Every run folder records these (experiment summaries, sweeps, the side processes' summaries); the keys they sit
under (``commit``, ``versions``) are the ones the determinism comparison treats as volatile.
"""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
from pathlib import Path

_DISTS = ("numpy", "scipy", "numba", "matplotlib", "msgpack", "eclipse-zenoh", "rerun-sdk", "teleop-smc")
_SOURCE_DIR = Path(__file__).resolve().parent.parent   # the checkout holding common/


def _git(*args: str) -> str | None:
    try:
        p = subprocess.run(["git", "--no-optional-locks", "-C", str(_SOURCE_DIR), *args],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() if p.returncode == 0 else None


def git_commit() -> dict | str:
    """``{"sha": ..., "dirty": bool}`` of the project checkout, or ``"unknown"`` (not a git checkout,
    no commit yet, or git missing).  Read-only: no index refresh is written."""
    sha = _git("rev-parse", "--verify", "--quiet", "HEAD")
    if not sha:
        return "unknown"
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"sha": sha, "dirty": bool(status) if status is not None else "unknown"}


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for d in _DISTS:
        try:
            out[d] = importlib.metadata.version(d)
        except importlib.metadata.PackageNotFoundError:
            out[d] = "not installed"
    return out


