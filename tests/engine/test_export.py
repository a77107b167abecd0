"""Exporters: the rigged baked GLB (read back with pygltflib and trimesh, skinned from its own
arrays, and checked by the Khronos glTF validator when node is available), OBJ/PLY posed
meshes, JSON/CSV parameters, the model file, and `handstudio export`."""
from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import trimesh

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.files.export import (GLTF_FROM_ENGINE, bake_hand, baked_skin_weights,
                                            export, glb_bytes, load_export_source, parameters_csv,
                                            parameters_dict, posed_limit_mesh, rigid_groups,
                                            source_from_result)
from handstudio.engine.fit.result import FitResult, save_result
from handstudio.engine.model.hand_model import load_model
from handstudio.engine.model.kinematics import forward_kinematics, pose_vertices, shape_mesh
from handstudio.engine.model.template import load_template, mirror_model, mirror_pose
from handstudio.engine.surface.loop import surface_for
from tests.glb_reader import read_glb_arrays, skin_glb_vertices, world_matrices

BETA = [1.04]


def _pose(model, seed, scale=0.6):
    rng = np.random.default_rng(seed)
    th = model.zero_pose()
    th[6:] = scale * rng.uniform(model.theta_min[6:], model.theta_max[6:])
    th[6:] = np.clip(th[6:], model.theta_min[6:], model.theta_max[6:])
    th[0:3] = [0.4, -0.3, 2.8]
    th[3:6] = [0.03, -0.02, 0.55]
    return th


def make_result(model=None, n_frames=2, n_points=150, seed=0) -> FitResult:
    """A FitResult built directly (no fitting): points sampled on the posed limit surface."""
    model = model or load_template()
    surf = surface_for(model)
    rng = np.random.default_rng(seed)
    thetas = np.array([_pose(model, seed + i) for i in range(n_frames)])
    pts, nrm, fcs, bys, dst = [], [], [], [], []
    for th in thetas:
        P = pose_vertices(model, th, BETA)
        f, b = surf.sample(P, n_points, rng)
        ev = surf.evaluate(f, b, P)
        d = rng.normal(0, 0.001, n_points)
        pts.append(ev.points + d[:, None] * ev.normals)
        nrm.append(ev.normals)
        fcs.append(f)
        bys.append(b)
        dst.append(np.abs(d))
    return FitResult(model=model, beta=np.array(BETA), thetas=thetas, init_thetas=thetas * 0.9,
                     init_method="user", points=pts, normals=nrm, faces=fcs, barys=bys,
                     distances=dst, sources=tuple(f"frame{i}.ply" for i in range(n_frames)),
                     report={"iterations": 7, "converged": True})


@pytest.fixture(scope="module")
def model():
    return load_template()


@pytest.fixture(scope="module")
def result(model):
    return make_result(model)


@pytest.fixture(scope="module")
def glb(result):
    return glb_bytes(result.model, result.beta, result.thetas[1], level=2)


# ---- baking ------------------------------------------------------------------------------
def test_baked_weights_are_convex_top4(model):
    bk = bake_hand(model, BETA, level=2)
    A = bk.operator
    assert A.shape == (len(bk.vertices), model.n_vertices)
    assert np.allclose(np.asarray(A.sum(1)).ravel(), 1.0, atol=1e-9)    # convex rows
    assert np.allclose(bk.weights.sum(1), 1.0, atol=1e-12)
    assert np.all(bk.weights >= 0) and np.all(np.diff(bk.weights, axis=1) <= 1e-15)
    assert bk.joints.min() >= 0 and bk.joints.max() < model.n_bones
    # where a vertex has <= 4 influences after merging rigidly attached bones (metacarpals,
    # tips) into their parents, the kept weights are exactly the baked ones
    g = rigid_groups(model)
    G = np.zeros((model.n_bones, model.n_bones))
    G[np.arange(model.n_bones), g] = 1.0
    full = np.asarray(A @ model.weights) @ G
    dense = np.zeros_like(full)
    for k in range(4):
        np.add.at(dense, (np.arange(len(dense)), bk.joints[:, k]), bk.weights[:, k])
    few = (full > 1e-12).sum(1) <= 4
    assert 0 < np.sum(~few) < len(few)          # the truncation is exercised
    assert np.allclose(dense[few], full[few], atol=1e-12)
    # rigid grouping does not change eq. (7) in any pose: A_b equals the group's A
    pose = forward_kinematics(model, _pose(model, 3), BETA)
    assert np.allclose(pose.A, pose.A[g], atol=1e-12)
    # vertices on the limit surface of V(beta); normals unit and outward
    assert np.allclose(bk.vertices, A @ shape_mesh(model, BETA))
    assert np.allclose(np.linalg.norm(bk.normals, axis=1), 1.0)
    tm = trimesh.Trimesh(bk.vertices, bk.faces, process=False)
    assert tm.volume > 0
    assert np.mean(np.sum(tm.vertex_normals * bk.normals, 1) > 0.9) > 0.99


def test_top_k_renormalisation():
    import scipy.sparse as sp
    W = np.array([[0.5, 0.2, 0.1, 0.1, 0.1], [0, 0, 1.0, 0, 0]])
    I2 = sp.identity(2, format="csr")
    j, w = baked_skin_weights(I2, W)
    assert j[0, 0] == 0 and np.isclose(w[0].sum(), 1) and np.isclose(w[0, 0], 0.5 / 0.9)
    assert j[1, 0] == 2 and w[1, 0] == 1.0 and np.all(w[1, 1:] == 0) and np.all(j[1, 1:] == 0)
    # with the chain 0-1-2-3-4 the dropped bone 4 hands its weight to its kept parent 3
    j, w = baked_skin_weights(I2, W, parents=np.array([-1, 0, 1, 2, 3]))
    assert list(j[0]) == [0, 1, 3, 2] and np.allclose(w[0], [0.5, 0.2, 0.2, 0.1])
    # grouping: bone 4 moves rigidly with bone 1
    j, w = baked_skin_weights(I2, W, groups=np.array([0, 1, 2, 3, 1]))
    assert list(j[0]) == [0, 1, 2, 3] and np.allclose(w[0], [0.5, 0.3, 0.1, 0.1])


def _skin_reference(A, weights, n=4, parents=None, groups=None):
    """baked_skin_weights step by step in numpy arrays (the reference the compiled
    row-by-row reduction must reproduce)."""
    Wb = np.clip(np.asarray(A @ np.asarray(weights, float)), 0.0, None)
    N, B = Wb.shape
    if groups is not None:
        G = np.zeros((B, B))
        G[np.arange(B), np.asarray(groups)] = 1.0
        Wb = Wb @ G
    n_keep = min(n, B)
    top = np.argsort(-Wb, axis=1, kind="stable")[:, :n_keep]
    w = np.take_along_axis(Wb, top, axis=1)
    if parents is not None and n_keep < B:
        kept = np.zeros((N, B), bool)
        np.put_along_axis(kept, top, w > 0, axis=1)
        dropped = Wb * ~kept
        for b in range(B - 1, -1, -1):
            p = parents[b]
            if p < 0:
                continue
            move = dropped[:, b] > 0
            to_kept = move & kept[:, p]
            slot = np.argmax(top == p, axis=1)
            w[to_kept, slot[to_kept]] += dropped[to_kept, b]
            up = move & ~kept[:, p]
            dropped[up, p] += dropped[up, b]
            dropped[move, b] = 0.0
        order = np.argsort(-w, axis=1, kind="stable")
        top = np.take_along_axis(top, order, axis=1)
        w = np.take_along_axis(w, order, axis=1)
    w = w / w.sum(1, keepdims=True)
    joints = np.where(w > 0, top, 0)
    if n_keep < n:
        joints = np.pad(joints, ((0, 0), (0, n - n_keep)))
        w = np.pad(w, ((0, 0), (0, n - n_keep)))
    return joints, w


def test_skin_reduction_matches_the_array_reference():
    """The compiled reduction against the numpy reference on weights full of ties (values
    from a small set), zeros and tiny negatives, with and without chains and groups."""
    import scipy.sparse as sp
    rng = np.random.default_rng(4)
    B = 9
    parents = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7])
    groups = np.array([0, 1, 2, 2, 4, 5, 5, 7, 7])
    W = rng.choice([0.0, 0.0, 0.1, 0.2, 0.25, 0.5], size=(400, B))
    W[rng.random(W.shape) < 0.05] = -1e-17
    W[W.sum(1) <= 0, 0] = 1.0
    I = sp.identity(len(W), format="csr")
    for kw in ({}, {"parents": parents}, {"groups": groups},
               {"parents": parents, "groups": groups}, {"n": 12, "parents": parents}):
        j, w = baked_skin_weights(I, W, **kw)
        rj, rw = _skin_reference(I, W, **kw)
        assert np.array_equal(j, rj), kw
        assert np.allclose(w, rw, rtol=0, atol=1e-15), kw
    with pytest.raises(HandStudioError, match="no skin weight"):
        baked_skin_weights(I, np.zeros((len(W), B)))


@pytest.mark.parametrize("level", [0, 1, 3])
def test_bake_matches_the_limit_operator(level):
    """bake_hand's one-stencil-per-vertex kernel gives what the (N, M) limit operator A
    defines: A V, the surface's own normals at each vertex's coordinate, and
    baked_skin_weights(A, alpha) (the shipped model: K = 3, learned weights)."""
    from handstudio.engine.model.store import default_model
    model = default_model()
    beta = model.default_beta() + 0.05
    bk = bake_hand(model, beta, level=level)
    surf = surface_for(model)
    A, F, f0, b0 = surf.limit_mesh_operator(level)
    assert (bk.operator != A).nnz == 0
    V = shape_mesh(model, beta)
    assert np.array_equal(bk.faces, F)
    assert np.allclose(bk.vertices, A @ V, rtol=0, atol=1e-15)
    assert np.allclose(bk.normals, surf.evaluate(f0, b0, V).normals, rtol=0, atol=1e-15)
    j, w = _skin_reference(A, model.weights, parents=model.parents, groups=rigid_groups(model))
    assert np.array_equal(bk.joints, j)
    assert np.allclose(bk.weights, w, rtol=0, atol=1e-12)


def test_glb_file_is_framed_as_pygltflib_frames_it(tmp_path, result, model):
    """The streamed GLB is byte for byte the file pygltflib writes for the same document
    (its save_to_bytes after loading it), and write_glb writes exactly glb_bytes."""
    from handstudio.engine.files.export import write_glb
    data = glb_bytes(model, result.beta, result.thetas[0], level=1, name="hand")
    assert b"".join(pygltflib.GLTF2.load_from_bytes(data).save_to_bytes()) == data
    out = write_glb(tmp_path / "hand.glb", model, result.beta, result.thetas[0], level=1)
    assert out.read_bytes() == data


# ---- GLB read back -----------------------------------------------------------------------
def test_glb_reads_back_with_pygltflib(glb, result, model):
    doc = pygltflib.GLTF2.load_from_bytes(glb)
    assert doc.asset.version == "2.0"
    arr = read_glb_arrays(glb)
    bk = bake_hand(model, result.beta, level=2)
    N = len(bk.vertices)
    assert arr["positions"].shape == (N, 3) and arr["normals"].shape == (N, 3)
    assert arr["indices"].shape == bk.faces.shape and np.array_equal(arr["indices"], bk.faces)
    assert arr["joints"].shape == (N, 4) and arr["joints"].max() < model.n_bones
    assert np.allclose(arr["weights"].sum(1), 1.0, atol=2e-7)
    assert np.allclose(np.linalg.norm(arr["normals"], axis=1), 1.0, atol=1e-6)
    # positions are the baked rest mesh in glTF axes (180 deg about x)
    assert np.allclose(arr["positions"], bk.vertices @ GLTF_FROM_ENGINE.T, atol=1e-7)
    # the skeleton: node names, hierarchy = model.parents, IBM x rest world = I
    jn = arr["joint_nodes"]
    assert [doc.nodes[i].name for i in jn] == list(model.bone_names)
    par = arr["node_parent"]
    for b, p in enumerate(model.parents):
        assert par[jn[b]] == (jn[p] if p >= 0 else doc.skins[0].skeleton)
    W = world_matrices(par, arr["node_local"])
    prod = W[jn] @ arr["inverse_bind"]
    assert np.abs(prod - np.eye(4)).max() < 1e-5
    # the mesh node is a scene root without a transform (the validator's recommendation)
    mesh_node = next(i for i, n in enumerate(doc.nodes) if n.mesh is not None)
    assert par[mesh_node] == -1 and doc.nodes[mesh_node].skin == 0
    assert arr["extras"]["handstudio"]["beta"] == pytest.approx(list(result.beta))


def test_glb_loads_in_trimesh(glb, model):
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    geoms = list(scene.geometry.values())
    assert len(geoms) == 1
    g = geoms[0]
    bk = bake_hand(model, BETA, level=2)
    assert g.vertices.shape == bk.vertices.shape and len(g.faces) == len(bk.faces)
    assert g.is_watertight and g.volume > 0
    assert np.allclose(g.vertices, bk.vertices @ GLTF_FROM_ENGINE.T, atol=1e-6)


def _baked_vs_limit(model, th, beta, level, pose_as="animation"):
    data = glb_bytes(model, beta, th, level=level, pose_as=pose_as)
    arr = read_glb_arrays(data)
    X = skin_glb_vertices(arr, animated=(pose_as == "animation")) @ GLTF_FROM_ENGINE  # back to engine axes
    P, _, _ = posed_limit_mesh(model, th, beta, level)
    return np.linalg.norm(X - P, axis=1) * 1000.0


def test_glb_skinning_reproduces_posed_limit_mesh(result, model):
    """LBS of the baked mesh with the glb's own arrays vs the limit of the posed control
    mesh: close (baking is approximate), and exact in the rest pose."""
    for i, th in enumerate(result.thetas):
        e = _baked_vs_limit(model, th, result.beta, 2)
        assert e.max() < 2.0, (i, e.max())
        assert e.mean() < 0.4
    # the pose really moved the hand: the skinned mesh is far from the rest mesh
    P, _, _ = posed_limit_mesh(model, result.thetas[0], result.beta, 2)
    R, _, _ = posed_limit_mesh(model, None, result.beta, 2)
    assert np.linalg.norm(P - R, axis=1).mean() > 0.1
    e0 = _baked_vs_limit(model, model.zero_pose(), result.beta, 2)
    assert e0.max() < 1e-3                                   # float32 only
    # the same pose as node transforms instead of an animation
    en = _baked_vs_limit(model, result.thetas[0], result.beta, 2, pose_as="nodes")
    assert en.max() < 2.0


def test_glb_rest_has_no_animation(model):
    data = glb_bytes(model, BETA, None, level=1)
    doc = pygltflib.GLTF2.load_from_bytes(data)
    assert not doc.animations
    arr = read_glb_arrays(data)
    assert np.allclose(skin_glb_vertices(arr), arr["positions"], atol=1e-6)


def test_left_hand_glb_skins_correctly():
    left = mirror_model(load_template())
    th = mirror_pose(_pose(load_template(), 5))
    e = _baked_vs_limit(left, th, BETA, 1)
    assert e.max() < 2.5


# ---- the Khronos validator (node + npm package gltf-validator) ----------------------------
_VALIDATE_JS = r"""
const fs = require('fs');
const v = require(process.argv[2]);
const files = process.argv.slice(3);
(async () => {
  const out = [];
  for (const f of files) {
    out.push(await v.validateBytes(new Uint8Array(fs.readFileSync(f)), {maxIssues: 200}));
  }
  console.log(JSON.stringify(out));
})().catch(e => { console.error(String(e)); process.exit(3); });
"""


# Where the npm packages are looked for, in order: the environment variable, the venv's npm
# folder (.ci/run: npm install --prefix .venv/npm gltf-validator@2.0.0-dev.3.10
# three@0.187.0), and the per-user folders docs/project-format.md names.
NPM_PACKAGES = {"gltf-validator": ("HANDSTUDIO_GLTF_VALIDATOR", "gltf-validator", "package.json"),
                "three": ("HANDSTUDIO_THREEJS", "threejs", "examples/jsm/loaders/GLTFLoader.js")}


def _npm_package(name: str) -> str | None:
    env, cache, marker = NPM_PACKAGES[name]
    cand = [os.environ.get(env, ""), str(Path(sys.prefix) / "npm" / "node_modules" / name),
            str(Path.home() / f".cache/handstudio/{cache}/node_modules/{name}")]
    for c in cand:
        if c and (Path(c) / marker).is_file():
            return c
    return None


def _node_and(name: str) -> tuple:
    """(node, package folder), or a skip naming what is missing."""
    node, mod = shutil.which("node"), _npm_package(name)
    if node is None:
        pytest.skip(f"node is not on PATH (the {name} test runs it; .ci/run installs "
                    f"Debian's nodejs)")
    if mod is None:
        pytest.skip(f"the npm package {name} is not installed (npm install --prefix "
                    f"{Path(sys.prefix) / 'npm'} {name}; or set {NPM_PACKAGES[name][0]})")
    return node, mod


def validate_glbs(paths) -> list:
    """The Khronos validator's report of each file (one node process for all)."""
    node, mod = _node_and("gltf-validator")
    js = Path(paths[0]).parent / "validate.js"
    js.write_text(_VALIDATE_JS)
    out = subprocess.run([node, str(js), mod, *map(str, paths)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


HANDS, LEVELS, POSES = ("right", "left"), (0, 1, 2, 3), ("animation", "nodes", "rest")


@pytest.fixture(scope="module")
def validator_reports(tmp_path_factory, result):
    """The validator's report of every variant (posed by an animation, by the nodes, the
    rest pose) at every level 0-3, of the right hand and the mirrored left hand."""
    _node_and("gltf-validator")
    folder = tmp_path_factory.mktemp("validator")
    left = make_result(mirror_model(load_template()))
    files = {}
    for hand, res in zip(HANDS, (result, left)):
        for level in LEVELS:
            for pose in POSES:
                out = folder / f"{hand}-{level}-{pose}.glb"
                export(source_from_result(res), "glb", out, frame=1, level=level,
                       rest=(pose == "rest"), pose_as="animation" if pose == "rest" else pose)
                files[hand, level, pose] = out
    return dict(zip(files, validate_glbs(list(files.values()))))


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("level", LEVELS)
@pytest.mark.parametrize("hand", HANDS)
def test_khronos_validator_accepts_glb(validator_reports, hand, level, pose):
    """docs/project-format.md: 0 errors, warnings, infos and hints, for every variant, at
    levels 0 to 3, for both hands."""
    rep = validator_reports[hand, level, pose]
    issues = rep["issues"]
    counts = {k: issues[k] for k in ("numErrors", "numWarnings", "numInfos", "numHints")}
    assert counts == dict.fromkeys(counts, 0), issues["messages"]
    assert rep["info"]["hasSkins"] and rep["info"]["maxInfluences"] == 4
    assert rep["info"]["animationCount"] == (1 if pose == "animation" else 0)


_THREE_JS = r"""
import fs from 'fs';
import path from 'path';
import { pathToFileURL } from 'url';
const root = process.argv[2];
const THREE = await import(pathToFileURL(path.join(root, 'build/three.module.js')).href);
const { GLTFLoader } = await import(pathToFileURL(path.join(root, 'examples/jsm/loaders/GLTFLoader.js')).href);
const buf = fs.readFileSync(process.argv[3]);
const ab = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
new GLTFLoader().parse(ab, '', (gltf) => {
  const scene = gltf.scene;
  if (gltf.animations.length) {
    const mixer = new THREE.AnimationMixer(scene);
    for (const clip of gltf.animations) mixer.clipAction(clip).play();
    mixer.update(0);
  }
  scene.updateMatrixWorld(true);
  let mesh = null;
  scene.traverse(o => { if (o.isSkinnedMesh) mesh = o; });
  mesh.skeleton.update();
  const pos = mesh.geometry.attributes.position;
  const out = [];
  const v = new THREE.Vector3();
  for (let i = 0; i < pos.count; i++) {
    v.fromBufferAttribute(pos, i);
    mesh.applyBoneTransform(i, v);
    v.applyMatrix4(mesh.matrixWorld);
    out.push(v.x, v.y, v.z);
  }
  console.log(JSON.stringify({count: pos.count, bones: mesh.skeleton.bones.length,
                              animations: gltf.animations.length, skinned: out}));
}, (e) => { console.error(String(e)); process.exit(3); });
"""


def test_threejs_loads_and_skins_the_glb(tmp_path, result, model):
    """three.js's GLTFLoader + AnimationMixer + SkinnedMesh.applyBoneTransform (run in node)
    put the vertices where the engine's posed limit mesh is."""
    node, mod = _node_and("three")
    out = tmp_path / "hand.glb"
    export(source_from_result(result), "glb", out, frame=0, level=1)
    js = tmp_path / "load.mjs"
    js.write_text(_THREE_JS)
    run = subprocess.run([node, str(js), mod, str(out)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    rep = json.loads(run.stdout)
    assert rep["bones"] == model.n_bones and rep["animations"] == 1
    X = np.array(rep["skinned"]).reshape(-1, 3)
    ours = skin_glb_vertices(read_glb_arrays(out.read_bytes()))
    assert X.shape == ours.shape and np.abs(X - ours).max() < 1e-5
    P, _, _ = posed_limit_mesh(model, result.thetas[0], result.beta, 1)
    assert np.linalg.norm(X @ GLTF_FROM_ENGINE - P, axis=1).max() < 2e-3


# ---- OBJ / PLY -------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_posed_mesh_files(tmp_path, result, model, fmt):
    out = tmp_path / f"hand.{fmt}"
    export(source_from_result(result), fmt, out, frame=1, level=1)
    X, N, F = posed_limit_mesh(model, result.thetas[1], result.beta, 1)
    tm = trimesh.load(out, process=False)
    assert tm.vertices.shape == X.shape and np.array_equal(tm.faces, F)
    assert np.allclose(tm.vertices, X, atol=1e-6)
    assert np.allclose(tm.vertex_normals, N, atol=1e-5)
    assert tm.is_watertight and tm.volume > 0
    # the posed limit mesh is the limit surface of the posed control mesh
    surf = surface_for(model)
    _, _, f0, b0 = surf.limit_mesh_operator(1)
    ev = surf.evaluate(f0[:50], b0[:50], pose_vertices(model, result.thetas[1], result.beta))
    assert np.allclose(X[:50], ev.points, atol=1e-12)
    # no temp files left beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


def test_rest_mesh(tmp_path, result, model):
    out = tmp_path / "rest.obj"
    export(source_from_result(result), "obj", out, rest=True, level=0)
    tm = trimesh.load(out, process=False)
    assert np.allclose(tm.vertices, bake_hand(model, result.beta, 0).vertices, atol=1e-7)


# ---- parameters, model -----------------------------------------------------------------
def test_parameters_json_and_csv(tmp_path, result, model):
    src = source_from_result(result)
    export(src, "json", tmp_path / "p.json")
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["beta"] == pytest.approx(list(result.beta))
    assert doc["dof_names"] == list(model.dof_names)
    assert len(doc["frames"]) == 2
    for i, fr in enumerate(doc["frames"]):
        assert [fr["theta"][n] for n in model.dof_names] == pytest.approx(list(result.thetas[i]))
        rmse = np.sqrt(np.mean((result.distances[i] * 1000) ** 2))
        assert fr["rmse_mm"] == pytest.approx(rmse)
        assert fr["source"] == f"frame{i}.ply"
    assert doc["errors"]["n_points"] == 300
    export(src, "csv", tmp_path / "p.csv")
    rows = list(csv.DictReader((tmp_path / "p.csv").open()))
    assert len(rows) == 2
    for i, row in enumerate(rows):
        assert int(row["frame"]) == i and row["source"] == f"frame{i}.ply"
        assert [float(row[n]) for n in model.dof_names] == list(result.thetas[i])  # exact (repr)
        assert float(row["beta_1"]) == result.beta[0]
        assert float(row["rmse_mm"]) == pytest.approx(doc["frames"][i]["rmse_mm"])
    assert parameters_csv(src).splitlines()[0].startswith("frame,source,global-rx")
    assert parameters_dict(src)["fit"]["iterations"] == 7


def test_model_export(tmp_path, result):
    export(source_from_result(result), "model", tmp_path / "m.npz")
    m = load_model(tmp_path / "m.npz")
    assert np.array_equal(m.V, result.model.V) and m.dof_names == result.model.dof_names


def test_bad_arguments(result):
    src = source_from_result(result)
    with pytest.raises(HandStudioError, match="frame 5 does not exist"):
        export(src, "glb", "/nonexistent/x.glb", frame=5)
    with pytest.raises(HandStudioError, match="level"):
        export(src, "obj", "/nonexistent/x.obj", level=9)
    with pytest.raises(HandStudioError, match="unknown export format"):
        export(src, "fbx", "/nonexistent/x.fbx")


# ---- the command line --------------------------------------------------------------------
@pytest.fixture
def result_file(tmp_path, result):
    p = tmp_path / "fit.npz"
    save_result(result, p)
    return p


def _cli(*argv):
    from handstudio.app.cli import main
    return main(["export", *map(str, argv)])


def test_cli_exports_every_format(tmp_path, result_file, result, capsys):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("hand.glb", "hand.obj", "hand.ply", "p.json", "p.csv", "model.npz"):
        assert _cli(result_file, "--out", out / name, "--frame", "1", "--level", "1") == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["hand.glb", "hand.obj", "hand.ply", "p.json", "p.csv", "model.npz"])
    arr = read_glb_arrays((out / "hand.glb").read_bytes())
    assert arr["extras"]["handstudio"]["frame"] == 1
    assert arr["extras"]["handstudio"]["pose"] == pytest.approx(list(result.thetas[1]))
    assert _cli(result_file, "--format", "glb", "--out", out / "rest.bin", "--rest") == 0
    assert not pygltflib.GLTF2.load_from_bytes((out / "rest.bin").read_bytes()).animations
    assert "wrote" in capsys.readouterr().out


def test_cli_errors_are_one_line_and_write_nothing(tmp_path, result_file, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    cases = [
        ((bad, "--out", tmp_path / "a.glb"), "bad.npz"),
        ((tmp_path / "missing.npz", "--out", tmp_path / "a.glb"), "no such file"),
        ((result_file, "--out", tmp_path), "is a folder"),
        ((result_file, "--out", tmp_path / "a.glb", "--frame", "7"), "frame 7 does not exist"),
        ((result_file, "--out", tmp_path / "nope" / "a.glb"), "does not exist"),
        ((result_file, "--out", tmp_path / "a.xyz"), "--format"),
        ((result_file, "--out", result_file, "--format", "json"), "is the input file"),
        ((result_file, "--out", tmp_path / "a.obj", "--level", "9"), "--level"),
    ]
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv, msg in cases:
        assert _cli(*argv) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert _cli(result_file, "--out", tmp_path / "new" / "a.csv", "--mkdir") == 0
    assert (tmp_path / "new" / "a.csv").is_file()


def test_cli_keeps_existing_output_when_export_fails(tmp_path, result_file, monkeypatch):
    out = tmp_path / "hand.glb"
    out.write_bytes(b"old")
    import handstudio.engine.files.export as ex

    def boom(*a, **k):            # fails half-way through writing the (streamed) file
        yield b"glTF partial"
        raise HandStudioError("simulated failure")
    monkeypatch.setattr(ex, "_glb_pieces", boom)
    assert _cli(result_file, "--out", out) == 2
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.npz", "hand.glb"]


def test_export_source_from_model_file(tmp_path, model):
    from handstudio.engine.model.hand_model import save_model
    save_model(model, tmp_path / "m.npz")
    src = load_export_source(tmp_path / "m.npz")
    assert src.n_frames == 0
    assert _cli(tmp_path / "m.npz", "--out", tmp_path / "m.glb") == 0
    with pytest.raises(HandStudioError, match="no fitted poses"):
        export(src, "csv", tmp_path / "x.csv")


def test_fit_then_export(tmp_path, model):
    """A real (small, fast) fit of a synthetic cloud, saved, exported from the command line."""
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.fit.subject import fit_subject

    surf = surface_for(model)
    th = _pose(model, 0, 0.3)
    P = pose_vertices(model, th, [1.05])
    f, b = surf.sample(P, 300, 0)
    ev = surf.evaluate(f, b, P)
    init = th.copy()
    init[6:] = 0.0
    res = fit_subject(model, [Frame(points=ev.points, normals=ev.normals, source="synthetic")], init=init)
    assert res.report["rmse_mm"] < 2.0
    save_result(res, tmp_path / "fit.npz")
    assert _cli(tmp_path / "fit.npz", "--out", tmp_path / "hand.glb") == 0
    arr = read_glb_arrays((tmp_path / "hand.glb").read_bytes())
    X = skin_glb_vertices(arr) @ GLTF_FROM_ENGINE
    Pl, _, _ = posed_limit_mesh(model, res.thetas[0], res.beta, 2)
    assert np.linalg.norm(X - Pl, axis=1).max() < 2e-3
    # the exported hand lies on the points as well as the fit did (baking adds < 0.5 mm)
    import igl
    d2, _, _ = igl.point_mesh_squared_distance(ev.points, X, arr["indices"])
    assert np.sqrt(np.mean(d2)) * 1000 < res.report["rmse_mm"] + 0.5
