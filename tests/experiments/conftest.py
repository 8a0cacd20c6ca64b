"""Shared by the experiments' tests."""

import contextlib
import io

import pytest


@pytest.fixture(scope="session")
def run_cli():
    """``run_cli(argv) -> (exit status, stdout, stderr)`` of ``teleop ARGV`` run in this process."""
    from teleop import cli

    def run(argv):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(argv)
        return code, out.getvalue(), err.getvalue()
    return run
