"""What a HandModel derives (limit surface, kinematic chain, finger paths, sample stencils)
it owns in its cache (engine.model.hand_model.ModelCache, engine.core.memo.Memo): built
once per model, shared by with_basis copies where only the basis changes, never between
models made otherwise, and built once when threads ask at once."""
import copy
import pickle
import threading
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.core.memo import Memo
from handstudio.engine.fit import fast_init as fi
from handstudio.engine.fit.ik import chain_dofs
from handstudio.engine.model.hand_model import load_model, save_model
from handstudio.engine.model.kinematics import forward_kinematics
from handstudio.engine.model.template import load_template, mirror_model
from handstudio.engine.surface import loop
from handstudio.engine.surface.loop import LoopSurface, surface_for


@pytest.fixture()
def model(tmp_path):
    """A fresh model (its own empty cache), loaded from a copy of the template's file."""
    path = tmp_path / "hand.npz"
    save_model(load_template(), path)
    return load_model(path)


def test_the_surface_is_built_once_per_model_and_shared_by_basis_copies(model, tmp_path):
    surf = surface_for(model)
    assert isinstance(surf, LoopSurface) and surface_for(model) is surf
    assert not surf.faces.flags.writeable and not np.shares_memory(surf.faces, model.faces)
    copy_ = model.with_basis(model.V * 1.1, model.L * 1.1)
    assert surface_for(copy_) is surf                       # same faces: the same surface
    mirrored = mirror_model(model)                          # faces reversed: its own
    assert surface_for(mirrored) is not surf
    np.testing.assert_array_equal(surface_for(mirrored).faces, mirrored.faces)
    save_model(model, tmp_path / "again.npz")
    assert surface_for(load_model(tmp_path / "again.npz")) is not surf   # no global cache


def _cached_stencils(model, n):
    return model.cache.basis.get(("fast_init.stencils", n), lambda: pytest.fail("not cached"))


def test_the_basis_cache_is_not_shared_by_copies_with_another_shape(model, tmp_path):
    fi.PosedSamples(model, model.default_beta(), 64)
    W = _cached_stencils(model, 64)[0]
    fi.PosedSamples(model, model.default_beta(), 64)
    assert _cached_stencils(model, 64)[0] is W                # built once
    moved = model.V.copy()
    moved[0] += 0.01 * np.sin(np.arange(moved[0].size)).reshape(moved[0].shape)
    other = model.with_basis(moved, model.L)
    assert ("fast_init.stencils", 64) not in other.cache.basis
    fi.PosedSamples(other, other.default_beta(), 64)
    W2 = _cached_stencils(other, 64)[0]
    assert W2 is not W
    save_model(other, tmp_path / "other.npz")                # the same hand, its own cache
    same = load_model(tmp_path / "other.npz")
    fi.PosedSamples(same, same.default_beta(), 64)
    assert abs(W2 - _cached_stencils(same, 64)[0]).max() == 0.0   # other's own mean shape
    assert abs(W2 - W).max() > 0.0


def test_the_chain_and_finger_paths_live_in_the_topology_cache(model):
    forward_kinematics(model, model.zero_pose())
    assert "kinematic_chain" in model.cache.topology
    tip = int(np.flatnonzero([n.endswith("tip") for n in model.bone_names])[0])
    dofs = chain_dofs(model, tip)
    assert len(dofs) and ("ik.chain_dofs", tip) in model.cache.topology
    looser = replace(model, dof_bone=model.dof_bone.copy())   # a new DOF table: a new chain
    assert "kinematic_chain" not in looser.cache.topology
    np.testing.assert_array_equal(chain_dofs(looser, tip), dofs)


def test_threads_asking_at_once_wait_for_one_build(model, monkeypatch):
    real = LoopSurface.build
    calls, guard, second = [], threading.Lock(), threading.Event()

    def build(*args, **kwargs):
        with guard:
            calls.append(1)
            if len(calls) > 1:
                second.set()
        second.wait(1.0)             # (were the build not guarded, a second one starts now)
        return real(*args, **kwargs)

    monkeypatch.setattr(loop.LoopSurface, "build", staticmethod(build))
    start = threading.Barrier(4)
    got = []

    def ask():
        start.wait()
        got.append(surface_for(model))

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert len(got) == 4 and all(s is got[0] for s in got)
    assert len(calls) == 1


def test_a_pickled_or_deep_copied_model_starts_with_an_empty_cache(model):
    surface_for(model)
    forward_kinematics(model, model.zero_pose())
    for other in (pickle.loads(pickle.dumps(model)), copy.deepcopy(model)):
        assert len(other.cache.topology) == 0 and len(other.cache.basis) == 0
        np.testing.assert_array_equal(other.V, model.V)
    assert len(model.cache.topology) >= 2


def test_a_failed_build_leaves_no_entry():
    memo = Memo()

    def bad():
        raise ValueError("no")

    with pytest.raises(ValueError):
        memo.get("k", bad)
    assert "k" not in memo
    assert memo.get("k", lambda: 3) == 3 and memo.get("k", lambda: 4) == 3
