"""Test-wide setup: importing :mod:`common` first pins BLAS to one thread before numpy loads.

Fixtures: ``load_harness`` (a test run beside the load harness, teleop/load.py); with ``TELEOP_TEST_LOAD`` set,
every test of the session runs beside it (see :func:`load_harness`).
"""

import os

import common  # noqa: F401
import pytest


def pytest_sessionstart(session):
    """Compile (or load) the simulation core once before any test: test processes started together on a cold
    cache (a fresh checkout) would each compile it for about 100 s (`make test` has done this already)."""
    from teleop.warm import warm

    warm(quiet=True)

#: Bound of the session-wide harness of TELEOP_TEST_LOAD; a new one starts before the next test after it ran out.
SESSION_LOAD_BOUND_S = 600.0
#: Bound of the harness of one test using ``load_harness``.
TEST_LOAD_BOUND_S = 120.0
_SESSION_LOAD_REPORTS = pytest.StashKey[list]()


def _env_load_options() -> dict | None:
    """Harness options from TELEOP_TEST_LOAD (workers per CPU; unset, empty or 0: off) and TELEOP_TEST_LOAD_VIEWER."""
    text = os.environ.get("TELEOP_TEST_LOAD", "").strip()
    if text in ("", "0"):
        return None
    try:
        factor = float(text)
    except ValueError:
        raise pytest.UsageError(f"TELEOP_TEST_LOAD: expected workers per CPU (e.g. 3), got {text!r}") from None
    return {"factor": factor, "viewer": os.environ.get("TELEOP_TEST_LOAD_VIEWER", "").strip() not in ("", "0")}


class _SessionLoad:
    """The session's harness: started before the first test, renewed when its bound ran out, reports kept."""

    def __init__(self, options: dict) -> None:
        from teleop.load import LoadError, LoadHarness

        try:
            LoadHarness(duration_s=SESSION_LOAD_BOUND_S, **options)  # check the options once, before any test
        except LoadError as e:
            raise pytest.UsageError(f"TELEOP_TEST_LOAD: {e}") from None
        self.options = options
        self.current = None
        self.reports: list[dict] = []
        self.leftovers: list[int] = []

    def ensure(self):
        from teleop.load import LoadHarness

        if self.current is not None and not self.current.running:
            self._end_current()
        if self.current is None:
            self.current = LoadHarness(duration_s=SESSION_LOAD_BOUND_S, **self.options).start()
        return self.current

    def _end_current(self) -> None:
        self.reports.append(self.current.stop())
        self.leftovers += self.current.leftovers()
        self.current = None

    def finish(self) -> None:
        if self.current is not None:
            self._end_current()


@pytest.fixture(scope="session")
def _session_load(request):
    options = _env_load_options()
    if options is None:
        yield None
        return
    from teleop.load import summary_lines

    sl = _SessionLoad(options)
    yield sl
    sl.finish()
    request.config.stash[_SESSION_LOAD_REPORTS] = [summary_lines(r) for r in sl.reports]
    assert not sl.leftovers, f"the load harness left processes behind: {sl.leftovers}"


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """With TELEOP_TEST_LOAD: the load each session harness measured."""
    for lines in config.stash.get(_SESSION_LOAD_REPORTS, []):
        terminalreporter.write_line("TELEOP_TEST_LOAD " + "\n".join(lines))


@pytest.fixture(autouse=True)
def _load_beside_every_test(_session_load):
    if _session_load is not None:
        _session_load.ensure()
    yield


@pytest.fixture
def load_harness(request, _session_load):
    """A running :class:`teleop.load.LoadHarness` beside the test; stopped after it, asserting nothing is left.

    Default: 3 busy workers per CPU (teleop.load.DEFAULT_FACTOR) for at most TEST_LOAD_BOUND_S s. Other options
    through indirect parametrisation::

        @pytest.mark.parametrize("load_harness", [{"factor": 3, "viewer": True}], indirect=True)
        def test_x(load_harness):
            ...  # a side streams to load_harness.viewer_url; load_harness.snapshot() is the load so far

    The measured load is added to the test's report (a "load harness" section, shown when the test fails).

    ``TELEOP_TEST_LOAD=FACTOR`` (e.g. ``TELEOP_TEST_LOAD=3 .venv/bin/python -m pytest tests/link``) runs every
    test of the session beside one harness of FACTOR workers per CPU (renewed every SESSION_LOAD_BOUND_S s;
    ``TELEOP_TEST_LOAD_VIEWER=1`` adds a Rerun viewer); this fixture then yields that harness (options given by
    parametrisation are ignored: the load does not stack), and the session prints each harness's measured load at
    its end and fails if a process was left behind.
    """
    if _session_load is not None:
        yield _session_load.ensure()
        return
    from teleop.load import LoadHarness, summary_lines

    options = {"duration_s": TEST_LOAD_BOUND_S, **(getattr(request, "param", None) or {})}
    h = LoadHarness(**options).start()
    try:
        yield h
    finally:
        report = h.stop()
        request.node.add_report_section("teardown", "load harness", "\n".join(summary_lines(report)))
        left = h.leftovers()
    assert not left, f"the load harness left processes behind: {left}"
