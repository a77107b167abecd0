"""Fuzzing the archive and JSON readers (models, fit results, projects, export sources,
pose files, camera.json) with hypothesis, seeded and bounded (tests/engine/fuzz_targets.py),
each loop in a child process under a memory cap (tests/hostile.py): an escape, a crash, a
blow-up or a hang fails the test, not the machine. The point-cloud and depth readers are
fuzzed by tests/engine/test_fuzz_loaders.py."""
import pytest

from tests.conftest import PYTEST_TIMEOUT_S
from tests.hostile import run_capped

# the child's own limit, below pytest's timeout: a hung loop is reported as "hang" by the
# test (and its child killed) rather than by pytest-timeout
CHILD_TIMEOUT_S = 0.8 * PYTEST_TIMEOUT_S


@pytest.mark.parametrize("kind", ["model", "result", "project", "export", "pose", "camera"])
def test_fuzzed_files_load_or_say_why(kind):
    out = run_capped("tests.engine.fuzz_targets:fuzz", kind, timeout=CHILD_TIMEOUT_S)
    assert out.kind == "ok", out.message
