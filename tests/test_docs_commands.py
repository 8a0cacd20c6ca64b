"""Every command README.md and docs/ show is a real command: each ``teleop ...``, ``teleop-master``/``-slave``/
``-link ...`` line is parsed by the program's own argument parser (nothing runs), and each ``make TARGET`` is a
target of the Makefile. (The issue found `make bench --only sweep` in README: make rejects the flag.)

Placeholders the documents use (``S``, ``DIR``, ``NAME``, ``HOST`` ...) are filled with plausible values;
syntax summaries (``[--session S]``, ``get|set``, ``...``) are not commands and are skipped.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGS = ("teleop", "teleop-master", "teleop-slave", "teleop-link")

#: placeholder -> a value the parser accepts
FILL = {"S": "demo1", "DIR": "/tmp/teleop-doc-dir", "NAME": "fig5.4", "HOST": "127.0.0.1",
        "SLAVE_HOST": "127.0.0.1", "RELAY_HOST": "127.0.0.1", "MASTER_DIR": "/tmp/m", "SLAVE_DIR": "/tmp/s",
        "FILE.toml": "x.toml", "FILE": "x", "URL": "rerun+http://127.0.0.1:9876/proxy", "PORT": "8090",
        "KEY=VALUE": "duration_s=1", "N": "2"}


def _commands() -> list[tuple[str, int, str, bool]]:
    """(document, line number, command, fenced) for every command shown: inline code and lines of fenced
    blocks."""
    out = []
    for doc in DOCS:
        fenced = False
        for n, line in enumerate(doc.read_text(encoding="utf-8").splitlines(), 1):
            if line.strip().startswith("```"):
                fenced = not fenced
                continue
            spans = [line.strip()] if fenced else re.findall(r"`([^`]+)`", line)
            for span in spans:
                span = span.strip().removeprefix("$ ").strip()
                span = re.sub(r"^(\./)?\.venv/bin/", "", span)
                span = re.sub(r"^(\S+/)?python3? -m (teleop\.cli|teleop)\b", "teleop", span)
                first = span.split(" ", 1)[0]
                if first in PROGS or first == "make":
                    out.append((doc.relative_to(ROOT).as_posix(), n, span, fenced))
    return out


def _skip(cmd: str) -> bool:
    # syntax summaries, elisions and prose, not commands
    return any(t in cmd for t in ("...", "…", "[", "|", "<", "FLAGS", "ARGS]")) or cmd.endswith(("--", "-"))


def _argv(cmd: str) -> list[str]:
    cmd = cmd.split(" # ", 1)[0].split("   (", 1)[0].strip()
    try:
        words = shlex.split(cmd)
    except ValueError:
        return []
    return [FILL.get(w, w) for w in words]


def _parser(prog: str):
    if prog == "teleop":
        from teleop.cli import build_parser
        return build_parser()
    if prog in ("teleop-master", "teleop-slave"):
        from link.process import build_parser
        return build_parser(prog.split("-", 1)[1])
    from link.relay import build_parser
    return build_parser()


def _make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text(encoding="utf-8")
    return set(re.findall(r"^([A-Za-z][\w.-]*)\s*:(?!=)", text, re.M))


CMDS = [c for c in _commands() if not _skip(c[2])]


class _Rejected(Exception):
    pass


def _raise(self, message):
    raise _Rejected(message)


#: what a command's name mentioned in prose lacks (``teleop metrics`` in a sentence): not an error there; in a
#: fenced block, where a reader copies it, it is
_INCOMPLETE = ("the following arguments are required", "expected one argument")


def test_the_documents_show_commands():
    assert len(CMDS) > 30, CMDS                  # the scan itself works (README shows make demo, make test, ...)
    assert any(c[2].startswith("make demo") for c in CMDS) and any(c[2].startswith("make test") for c in CMDS)


def test_a_wrong_command_is_caught(monkeypatch):
    """The constructed failing case: the two kinds of error the issue found in README."""
    with pytest.raises(pytest.fail.Exception, match="make takes no such flag"):
        test_each_command_is_real("README.md", 1, "make bench --only sweep", True, monkeypatch)
    with pytest.raises(pytest.fail.Exception, match="rejected by teleop's parser"):
        test_each_command_is_real("README.md", 1, "teleop demo --rerun-mode serve", True, monkeypatch)


@pytest.mark.parametrize("doc,line,cmd,fenced", CMDS, ids=[f"{d}:{n}" for d, n, _, _ in CMDS])
def test_each_command_is_real(doc, line, cmd, fenced, monkeypatch):
    argv = _argv(cmd)
    assert argv, f"{doc}:{line}: cannot split {cmd!r}"
    if argv[0] == "make":
        targets = [a for a in argv[1:] if "=" not in a and not a.startswith("-")]
        flags = [a for a in argv[1:] if a.startswith("-")]
        if flags:
            pytest.fail(f"{doc}:{line}: {cmd!r}: make takes no such flag (pass it as ARGS=\"...\")")
        missing = [t for t in targets if t not in _make_targets()]
        if missing:
            pytest.fail(f"{doc}:{line}: {cmd!r}: no Makefile target {missing}")
        return
    parser = _parser(argv[0])
    args = argv[1:]
    if not args:
        return                                   # the bare program name, as prose
    import argparse
    monkeypatch.setattr(type(parser), "error", _raise)
    monkeypatch.setattr(argparse.ArgumentParser, "error", _raise)
    try:
        parser.parse_args(args)
    except _Rejected as e:
        msg = str(e)
        if not fenced and any(m in msg for m in _INCOMPLETE):
            return                               # a command named in a sentence, its arguments left out
        pytest.fail(f"{doc}:{line}: {cmd!r} is rejected by {argv[0]}'s parser: {msg}")
    except SystemExit as e:                      # --help, --version
        assert e.code == 0, f"{doc}:{line}: {cmd!r}: exit {e.code}"
