"""Shared pytest set-up.

Engine tests need no display and import no Qt. GUI tests (anything using the `qtbot` or
`qapp` fixtures) need an X display: run them under Xvfb with QT_QPA_PLATFORM=xcb (see the
README's test command); without a display they are skipped with that reason instead of
letting Qt abort the whole run. tests/app/conftest.py sets QT_QPA_PLATFORM=xcb when unset.

Hypothesis runs under one profile, "handstudio" (loaded here, so it is the default of every
`@settings(...)` in the suite, and of tests/engine/fuzz_targets.py's child processes):
derandomized (the same examples on every run and machine: a failure in CI reproduces
locally), no example database, and a per-example deadline of HYPOTHESIS_DEADLINE_S, far
above any example's time on a slow machine and below pytest's timeout (pyproject's
[tool.pytest.ini_options] timeout), so a pathologically slow example is reported with its
input before pytest-timeout stops the test. HANDSTUDIO_FUZZ_EXAMPLES (more examples, for a
long fuzzing run by hand) also switches derandomisation off in tests/engine/test_fuzz_loaders.py.
"""
from __future__ import annotations

import datetime
import os

import pytest
from hypothesis import settings as hypothesis_settings

PYTEST_TIMEOUT_S = 600           # pyproject.toml [tool.pytest.ini_options] timeout
HYPOTHESIS_DEADLINE_S = 120      # per example; below PYTEST_TIMEOUT_S
hypothesis_settings.register_profile(
    "handstudio", derandomize=True, database=None,
    deadline=datetime.timedelta(seconds=HYPOTHESIS_DEADLINE_S))
hypothesis_settings.load_profile("handstudio")


def pytest_sessionfinish(session, exitstatus):
    """Under .ci/run (HANDSTUDIO_CI_NO_SKIPS=1) a skipped test fails the run: CI installs
    everything the tests need, so a skip there is a missing install step, not a pass."""
    if os.environ.get("HANDSTUDIO_CI_NO_SKIPS") != "1":
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if skipped and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter):
    skipped = terminalreporter.stats.get("skipped", [])
    if os.environ.get("HANDSTUDIO_CI_NO_SKIPS") == "1" and skipped:
        terminalreporter.write_line(
            f"HANDSTUDIO_CI_NO_SKIPS=1: {len(skipped)} test(s) skipped in CI (reasons above): "
            f"the run fails", red=True)


def pytest_configure(config):
    timeout = config.getini("timeout")
    if timeout and float(timeout) != PYTEST_TIMEOUT_S:
        raise pytest.UsageError(f"tests/conftest.py: PYTEST_TIMEOUT_S is {PYTEST_TIMEOUT_S}, "
                                f"pyproject.toml's pytest timeout {timeout}: keep them equal")


GUI_FIXTURES = {"qtbot", "qapp", "window"}


def _display_available() -> bool:
    platform = os.environ.get("QT_QPA_PLATFORM", "xcb")
    if platform.startswith("offscreen") or platform.startswith("minimal"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def pytest_collection_modifyitems(config, items):
    if _display_available():
        return
    skip = pytest.mark.skip(reason="GUI test needs an X display: run under xvfb-run with "
                                   "QT_QPA_PLATFORM=xcb (README test command)")
    for item in items:
        if GUI_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="session")
def _isolated_settings(tmp_path_factory):
    """Keep QSettings of test runs away from the user's own settings."""
    path = tmp_path_factory.mktemp("settings") / "handstudio.ini"
    old = os.environ.get("HANDSTUDIO_SETTINGS")
    os.environ["HANDSTUDIO_SETTINGS"] = str(path)
    yield
    if old is None:
        os.environ.pop("HANDSTUDIO_SETTINGS", None)
    else:
        os.environ["HANDSTUDIO_SETTINGS"] = old
