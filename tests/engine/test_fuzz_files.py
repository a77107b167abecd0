"""Fuzzing the archive and JSON readers (models, fit results, projects, export sources,
pose files, camera.json) with hypothesis, seeded and bounded (tests/engine/fuzz_targets.py),
each loop in a child process under a memory cap (tests/hostile.py): an escape, a crash, a
blow-up or a hang fails the test, not the machine. The point-cloud and depth readers are
fuzzed by tests/engine/test_fuzz_loaders.py."""
import pytest

from tests.hostile import run_capped


@pytest.mark.parametrize("kind", ["model", "result", "project", "export", "pose", "camera"])
def test_fuzzed_files_load_or_say_why(kind):
    out = run_capped("tests.engine.fuzz_targets:fuzz", kind, timeout=900)
    assert out.kind == "ok", out.message
