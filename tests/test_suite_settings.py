"""The suite's own settings: Hypothesis derandomized with a deadline below pytest's timeout
(tests/conftest.py), in this process and in the fuzz loops' child processes."""
import datetime
import subprocess
import sys
from pathlib import Path

from hypothesis import settings

from tests.conftest import HYPOTHESIS_DEADLINE_S, PYTEST_TIMEOUT_S

ROOT = Path(__file__).resolve().parents[1]


def test_hypothesis_profile_is_derandomized_with_a_deadline_below_the_timeout():
    for s in (settings.default, settings()):
        assert s.derandomize and s.database is None
        assert s.deadline == datetime.timedelta(seconds=HYPOTHESIS_DEADLINE_S)
    assert HYPOTHESIS_DEADLINE_S < PYTEST_TIMEOUT_S
    from tests.engine.test_fuzz_loaders import SETTINGS
    assert SETTINGS.derandomize and SETTINGS.deadline == settings.default.deadline


def test_fuzz_child_processes_use_the_same_profile():
    code = ("from tests.engine.fuzz_targets import SETTINGS as S; "
            "print(S.derandomize, S.database is None, S.deadline.total_seconds())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["True", "True", str(float(HYPOTHESIS_DEADLINE_S))]
