"""Robustness of every reader against hostile and mutated files (issue 15), and trimesh
against the own PLY/OBJ readers (issue 12 item 8).

    python -m benchmarks.robustness [--mutants N] [--quick]

For each format it builds valid files of 1-4 MB, N deterministic mutants of them (byte
flips, truncations, splices, boundary numbers; zip members fuzzed behind an intact zip) and
the hostile files of issue 15 (declared counts far beyond the data, zip bombs, LZF bombs,
list elements before the vertices, deep JSON), and reads each in a worker process with a
10 s limit per input. It reports per format: inputs tried, escapes (any exception other than
HandStudioError), hangs (over 10 s), the peak traced memory of one read (tracemalloc: the
arrays and Python objects a reader allocates) and the largest ratio of that peak to the
file's size, the size counted as at least 1 MiB (a reader's fixed overhead is not
amplification), and the wall-clock and CPU seconds of the slowest read (a shared, busy
machine stretches wall-clock time; CPU time is what the reader itself spent). Goal: ratio
under 20 for every format, no input over 10 s.

Baselines in the same process: the pure-Python references of the two compiled loops
(engine.formats.cloud_kernels: PLY list skipping, LZF) on the issue's slow files, and trimesh
(trimesh.load) on the same PLY and OBJ files as the own readers.

Issue 20's cases (`issue20`, also alone with --cases): every case of the second hostile
pass as the command a user runs, each in a fresh interpreter with the heavy modules
imported first (so the memory counted is the command's own: its peak resident memory above
the process's after those imports, VmHWM reset through /proc/self/clear_refs), and the
case's folder hashed before and after. A bad input must give exit status 2 and one line
`handstudio: error: FILE: cause` naming the file and the cause, no traceback, within 10 s
and 20x the file's size (at least 1 MiB) in memory, nothing the user had changed, no lock
left; the cases that fit (an unreadable subject among good ones, --workers 1000, a noise
cloud, two frames of a 300,001-line ICVL labels file) are checked for their outcome and
timed. The lost-worker cases run `fit DATASET`, `eval` and `eval-joints` on a LocalCluster
of one worker process whose process is killed with SIGKILL at the first result, and
compare the results with an uninterrupted run's (bit for bit); `eval` is also cancelled and
resumed. The ICVL file's annotations are also read alone in a fresh interpreter (the
first two frames, and all 300,001: the read stops at frame 2's missing depth image after
every label is parsed and checked), with the resident memory they add.

The last line is one JSON object.
"""
from __future__ import annotations

from benchmarks._common import emit, header, load_report, pin_one_core  # noqa: I001

import argparse
import io
import json
import os
import select
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

LIMIT_S = 10.0
MiB = 1 << 20

# ---------------------------------------------------------------------------------------
# the worker: reads one file per request, answers with outcome, seconds, traced peak
# ---------------------------------------------------------------------------------------
READERS = {
    "icvl-first2": "benchmarks.robustness:_load_icvl_first2",     # read_in_child only
    "icvl-all": "benchmarks.robustness:_load_icvl_all",
    "points": "handstudio.engine.formats.clouds:load_points",
    "depth": "benchmarks.robustness:_load_depth",
    "model": "handstudio.engine.model.hand_model:load_model",
    "result": "handstudio.engine.fit.result:load_result",
    "project": "handstudio.engine.files.project:load_project",
    "pose": "benchmarks.robustness:_load_pose",
    "camera": "benchmarks.robustness:_load_camera",
    "trimesh": "benchmarks.robustness:_load_trimesh",
}


def _load_depth(path):
    from handstudio.engine.data.camera import Camera
    from handstudio.engine.formats.depth_image import load_depth_image
    return load_depth_image(path, Camera(640, 480, 500.0, 500.0, 320.0, 240.0, None, 1e-3))


def _load_pose(path):
    from handstudio.engine.formats.pose_file import load_pose_file
    return load_pose_file(path, 29)


def _load_camera(path):
    from handstudio.engine.formats.recording import read_recording
    return read_recording(Path(path).parent)


def _load_icvl_first2(path):
    from handstudio.engine.formats.datasets import open_dataset
    return open_dataset(path, "icvl", select=slice(0, 2))


def _load_icvl_all(path):
    from handstudio.engine.formats.datasets import open_dataset
    return open_dataset(path, "icvl")


def _load_trimesh(path):
    import trimesh
    return trimesh.load(path, process=False)


def worker() -> None:
    """Serve requests {"reader", "path"} on stdin, one JSON answer per line on stdout."""
    import importlib
    import tracemalloc

    from handstudio.engine.core.errors import HandStudioError

    funcs = {}
    tracemalloc.start()
    for line in sys.stdin:
        req = json.loads(line)
        key = READERS[req["reader"]]
        if key not in funcs:
            mod, _, fn = key.partition(":")
            funcs[key] = getattr(importlib.import_module(mod), fn)
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        t, c = time.perf_counter(), time.process_time()
        try:
            obj = funcs[key](req["path"])
            kind = "ok"
            del obj
        except HandStudioError:
            kind = "error"
        except Exception as e:  # noqa: BLE001 - an escape
            kind = "escape:" + type(e).__name__ + ": " + str(e)[:200]
        dt, cpu = time.perf_counter() - t, time.process_time() - c
        peak = tracemalloc.get_traced_memory()[1] - base
        print(json.dumps({"kind": kind, "seconds": dt, "cpu": cpu, "peak": peak}), flush=True)


class Worker:
    def __init__(self):
        self.proc = None

    def start(self):
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        self.proc = subprocess.Popen([sys.executable, "-m", "benchmarks.robustness", "--worker"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=env, bufsize=1)

    def ask(self, reader: str, path: Path, limit: float = LIMIT_S) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self.start()
            for f in WARM:                            # imports and numba kernels, not timed
                self.ask("points", f, 120.0)
        self.proc.stdin.write(json.dumps({"reader": reader, "path": str(path)}) + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], limit + 20.0)
        if not ready:
            self.proc.kill()
            self.proc.wait()
            self.proc = None
            return {"kind": "hang", "seconds": limit + 20.0, "cpu": 0.0, "peak": 0}
        line = self.proc.stdout.readline()
        if not line:
            self.proc = None
            return {"kind": "escape:worker died", "seconds": 0.0, "cpu": 0.0, "peak": 0}
        return json.loads(line)

    def close(self):
        if self.proc is not None:
            self.proc.stdin.close()
            self.proc.wait()


# ---------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------
def _npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def _npy_header(shape, descr="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False,
                                                "shape": tuple(shape)})
    return buf.getvalue()


def _zip(members: dict, bombs: dict = ()) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for n, c in members.items():
            zf.writestr(n, c)
        for n, shape in dict(bombs).items():
            info = zipfile.ZipInfo(n)
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as fh:
                fh.write(_npy_header(shape))
                left, chunk = int(np.prod(shape)) * 8, bytes(1 << 24)
                while left > 0:
                    fh.write(chunk[:min(left, len(chunk))])
                    left -= len(chunk)
    return buf.getvalue()


def valid_files(d: Path) -> dict:
    """{format: (reader, [(name, bytes)])} of valid files, 1-4 MB each where the format
    allows."""
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.files.project import FrameEntry, Project, SubjectEntry, save_project
    from handstudio.engine.fit.result import FitResult, save_result
    from handstudio.engine.formats.clouds import save_points
    from handstudio.engine.formats.obj import obj_text
    from handstudio.engine.formats.ply import ply_bytes
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template
    from PIL import Image
    from tests.engine.pcd_helpers import write_pcd

    rng = np.random.default_rng(0)
    n = 100_000
    p = rng.normal(size=(n, 3)) * 0.05 + [0, 0, 0.6]
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    out = {}

    def take(fmt, reader, name, writer):
        f = d / name
        writer(f)
        out.setdefault(fmt, (reader, []))[1].append((name, f.read_bytes()))

    take("ply-binary", "points", "b.ply", lambda f: save_points(f, p, nrm))
    take("ply-ascii", "points", "a.ply", lambda f: f.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n" % 40000 + "\n".join(
            f"{a:.6f} {b:.6f} {c:.6f}" for a, b, c in p[:40000]).encode() + b"\n"))
    m = load_template()
    V = m.V[0]
    take("ply-mesh", "points", "m.ply", lambda f: f.write_bytes(ply_bytes(V, m.faces, None)))
    take("obj", "points", "m.obj", lambda f: f.write_text(obj_text(np.tile(V, (40, 1)), m.faces)))
    take("xyz", "points", "c.xyz", lambda f: save_points(f, p[:40000], nrm[:40000]))
    take("csv", "points", "c.csv", lambda f: f.write_text(
        "x,y,z\n" + "\n".join(f"{a:.6f},{b:.6f},{c:.6f}" for a, b, c in p[:60000])))
    take("npy", "points", "c.npy", lambda f: save_points(f, p, nrm))
    take("npz", "points", "c.npz", lambda f: np.savez_compressed(f, points=p, normals=nrm))
    for mode in ("ascii", "binary", "binary_compressed"):
        take(f"pcd-{mode}", "points", f"{mode}.pcd",
             lambda f, mode=mode: write_pcd(f, p[:40000] if mode == "ascii" else p, None, mode=mode))
    z = rng.uniform(400, 900, (480, 640)).astype(np.uint16)
    take("png-depth", "depth", "d.png", lambda f: Image.fromarray(z).save(f))
    take("npy-depth", "depth", "d.npy", lambda f: np.save(f, z))
    take("model", "model", "model.npz", lambda f: save_model(m, f))
    k = 50_000
    res = FitResult(model=m, beta=m.default_beta(), thetas=np.zeros((2, m.n_dofs)),
                    init_thetas=np.zeros((2, m.n_dofs)), init_method="auto",
                    points=[p[:k], p[k:2 * k]], normals=[nrm[:k], None],
                    faces=[rng.integers(0, len(m.faces), k)] * 2, barys=[np.full((k, 2), 0.3)] * 2,
                    distances=[np.abs(rng.normal(size=k)) * 1e-3] * 2, sources=("a", "b"),
                    report={"rmse_mm": 1.0})
    take("result", "result", "r.npz", lambda f: save_result(res, f))
    proj = Project(model=m, subjects=tuple(SubjectEntry(f"s{i}", frames=(FrameEntry(
        frame=Frame(points=p[i * 20000:(i + 1) * 20000], normals=nrm[i * 20000:(i + 1) * 20000])),))
        for i in range(4)))
    take("project", "project", "p.hsproj", lambda f: save_project(f, proj))
    take("pose-json", "pose", "pose.json", lambda f: f.write_text(json.dumps({"theta": [[0.1] * 29] * 2000})))
    (d / "cam").mkdir(exist_ok=True)
    (d / "cam" / "0.xyz").write_text("0 0 0.5\n")
    take("camera-json", "camera", "cam/camera.json", lambda f: f.write_text(json.dumps(
        {"kind": "points", "frames": ["0.xyz"] * 20000, "timestamps": list(range(20000))})))
    take("trimesh-ply-mesh", "trimesh", "tm.ply", lambda f: f.write_bytes(ply_bytes(V, m.faces, None)))
    take("trimesh-ply-binary", "trimesh", "tb.ply", lambda f: save_points(f, p, nrm))
    take("trimesh-obj", "trimesh", "tm.obj", lambda f: f.write_text(obj_text(np.tile(V, (40, 1)), m.faces)))
    return out


def hostile_files() -> dict:
    """{format: [(name, bytes)]}: the issue's crafted files, small and declaring much."""
    from handstudio.engine.model.hand_model import FORMAT_VERSION, model_arrays
    from handstudio.engine.model.template import load_template

    h = {}
    big = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n" \
          b"property float y\nproperty float z\nend_header\n" + bytes(1 << 20)
    nf = 1_000_000
    face = np.zeros(nf, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    first = (b"ply\nformat binary_little_endian 1.0\n" + f"element face {nf}\n".encode()
             + b"property list uchar int vertex_indices\nelement vertex 3\nproperty float x\n"
             b"property float y\nproperty float z\nend_header\n" + face.tobytes()
             + np.zeros((3, 3), "<f4").tobytes())
    asc_first = (b"ply\nformat ascii 1.0\n" + f"element face {nf}\n".encode()
                 + b"property list uchar int vertex_indices\nelement vertex 1\nproperty float x\n"
                 b"property float y\nproperty float z\nend_header\n" + b"3 0 0 0\n" * nf + b"0 0 0.5\n")
    h["ply-binary"] = [("huge-count.ply", big), ("faces-first.ply", first)]
    h["ply-ascii"] = [("faces-first-ascii.ply", asc_first)]
    refs = bytes([0x00, 0x41]) + bytes([0xE0, 0xFF, 0x00]) * 700_000
    npts = (1 + 264 * 700_000) // 12
    lzf = (f"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS {npts}\nDATA binary_compressed\n"
           .encode() + struct.pack("<II", len(refs), npts * 12) + refs)
    h["pcd-binary_compressed"] = [("lzf-bomb.pcd", lzf)]
    h["pcd-binary"] = [("pcd-count.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 900000000\n"
                                          b"DATA binary\n" + bytes(1 << 20))]
    h["pcd-ascii"] = [("pcd-ascii-count.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 900000000\n"
                                               b"DATA ascii\n" + b"0 0 0\n" * 200_000)]
    h["xyz"] = [("zeros.xyz", b"0 0 0\n" * 400_000), ("nul.xyz", bytes(4 << 20))]
    h["npy"] = [("huge-header.npy", _npy_header((900_000_000, 3)) + bytes(1 << 20))]
    h["npz"] = [("bomb.npz", _zip({}, {"points.npy": (20_000_000, 3)}))]
    h["npy-depth"] = [("huge-depth.npy", _npy_header((100_000, 100_000), "<u2") + bytes(1 << 20))]
    from PIL import Image
    buf = io.BytesIO()
    Image.new("I;16", (16000, 16000)).save(buf, format="PNG")
    h["png-depth"] = [("huge-dims.png", buf.getvalue())]
    m = load_template()
    arr = model_arrays(m)
    arr.update(format_version=np.array(FORMAT_VERSION), kind=np.array("handstudio-model"))
    members = {k + ".npy": _npy(v) for k, v in arr.items()}
    h["model"] = [("model-bomb.npz", _zip(members, {"junk.npy": (20_000_000, 3)})),
                  ("model-deep-meta.npz", _zip({**members, "meta_json.npy": _npy(np.array("[" * 200_000 + "]" * 200_000))}))]
    proj = {"project.json": json.dumps({"kind": "handstudio-project", "schema_version": 1,
                                        "subjects": [{"name": "s", "frames": [{"embedded": "f/"}]}]}).encode()}
    h["project"] = [("project-bomb.hsproj", _zip(proj, {"f/points.npy": (20_000_000, 3)})),
                    ("deep.hsproj", _zip({"project.json": b"[" * 500_000 + b"]" * 500_000}))]
    h["pose-json"] = [("deep-pose.json", b"[" * 1_000_000 + b"]" * 1_000_000),
                      ("empty-lists.json", b"[" + b"[]," * 2_000_000 + b"[]]")]
    h["camera-json"] = [("cam/camera.json", b'{"kind": "points", "frames": [' + b'"0.xyz",' * 400_000 + b'"0.xyz"]}')]
    h["trimesh-ply-binary"] = [("t-huge-count.ply", big), ("t-faces-first.ply", first)]
    return h


def mutants(data: bytes, n: int, rng, is_zip: bool) -> list:
    out = []
    members = None
    if is_zip:
        with zipfile.ZipFile(io.BytesIO(data)) as zi:
            members = [(i.filename, zi.read(i)) for i in zi.infolist()]
    for k in range(n):
        if members is not None and k % 2:
            j = int(rng.integers(len(members)))
            name, c = members[j]
            c = _mutate(c, rng) if len(c) < (8 << 20) else c[:int(rng.integers(len(c)))]
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zo:
                for i, (nm, cc) in enumerate(members):
                    zo.writestr(nm, c if i == j else cc)
            out.append(buf.getvalue())
        else:
            out.append(_mutate(data, rng))
    return out


def _mutate(data: bytes, rng) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 8))):
        op = int(rng.integers(6))
        i = int(rng.integers(max(len(b), 1)))
        if op == 0 and b:
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 1:
            del b[i:]
        elif op == 2:
            b[i:i] = rng.bytes(int(rng.integers(1, 16)))
        elif op == 3 and b:                             # in the header region: counts, sizes
            j = int(rng.integers(min(len(b), 512)))
            b[j:j + 4] = [b"\xff\xff\xff\x7f", b"9999999999", b"-1", b"nan", b"1e308"][int(rng.integers(5))]
        elif op == 4 and b:
            j = min(len(b), i + int(rng.integers(1, 4096)))
            b[i:i] = b[i:j]
        elif op == 5:
            b[i:i + 2] = b"\n\n"
    return bytes(b)


# ---------------------------------------------------------------------------------------
# baselines of the compiled loops
# ---------------------------------------------------------------------------------------
def slow_loop_baselines() -> dict:
    from handstudio.engine.formats import cloud_kernels as ck
    from tests.engine.reference_numpy import lzf_reference, skip_list_element_reference

    nf = 1_000_000                                        # a 17 MB face element
    face = np.zeros(nf, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    data = face.tobytes()
    args = (0, nf, np.array([4], np.int64), np.array([1], np.int64), np.array([False]), False)
    arr = np.frombuffer(data, np.uint8)
    ck.skip_list_element(arr, *args)
    t = time.perf_counter()
    pos_fast = ck.skip_list_element(arr, *args)
    fast = time.perf_counter() - t
    t = time.perf_counter()
    pos_ref = skip_list_element_reference(data, *args)
    ref = time.perf_counter() - t
    assert pos_fast == pos_ref == len(data)
    refs = bytes([0x00, 0x41]) + bytes([0xE0, 0xFF, 0x00]) * 200_000      # 0.6 MB -> 53 MB
    usize = 1 + 264 * 200_000
    out = np.empty(usize, np.uint8)
    ck.lzf_kernel(np.frombuffer(refs, np.uint8), out)
    t = time.perf_counter()
    ck.lzf_kernel(np.frombuffer(refs, np.uint8), out)
    lfast = time.perf_counter() - t
    t = time.perf_counter()
    status, raw = lzf_reference(refs, usize)
    lref = time.perf_counter() - t
    assert status == ck.LZF_OK and raw == out.tobytes()
    return {"ply_list_skip_1M_faces_s": round(fast, 4), "ply_list_skip_python_s": round(ref, 3),
            "ply_list_skip_speedup": round(ref / fast, 1),
            "lzf_53MB_s": round(lfast, 4), "lzf_python_s": round(lref, 3),
            "lzf_speedup": round(lref / lfast, 1)}


WARM = None


def _warm_files(d: Path, made: bool = False) -> list:
    """Files the reader worker reads first (imports, numba kernels), not timed; made=True:
    valid_files(d) made the first five already."""
    if not made:
        from handstudio.engine.formats.clouds import save_points
        p = np.random.default_rng(0).normal(size=(200, 3)) * 0.05 + [0, 0, 0.6]
        for name in ("b.ply", "c.xyz"):
            save_points(d / name, p)
    (d / "list.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int i\n"
        b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        + b"\x01" + bytes(4) + np.array([0, 0, 0.5], "<f4").tobytes())
    names = ["b.ply", "m.ply", "binary_compressed.pcd", "c.xyz", "a.ply"] if made else \
        ["b.ply", "c.xyz"]
    return [d / n for n in names] + [d / "list.ply"]


def _valid_speed(d: Path) -> dict:
    """Own reader vs trimesh.load on the same valid PLY/OBJ files: best of 3 seconds and
    traced peak memory (MB), in this process."""
    import tracemalloc

    import trimesh

    from handstudio.engine.formats.clouds import load_points

    out = {}
    for name in ("tm.ply", "tb.ply", "tm.obj"):
        f = d / name
        row = {"file_mb": round(f.stat().st_size / MiB, 2)}
        for who, fn in (("own", lambda: load_points(f)),
                        ("trimesh", lambda: trimesh.load(f, process=False))):
            fn()
            best = min(_timed(fn) for _ in range(3))
            tracemalloc.start()
            fn()
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            row[who + "_s"] = round(best, 4)
            row[who + "_peak_mb"] = round(peak / MiB, 2)
        row["trimesh_over_own_time"] = round(row["trimesh_s"] / max(row["own_s"], 1e-9), 1)
        out[name] = row
    return out


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# ---------------------------------------------------------------------------------------
# issue 20: the second hostile pass, as the commands a user runs
# ---------------------------------------------------------------------------------------
PRELOAD = ("numpy", "scipy.io", "scipy.sparse", "scipy.spatial", "PIL.Image", "distributed",
           "rosbags.typesys", "handstudio.app.cli", "handstudio.engine.formats.recording",
           "handstudio.engine.formats.datasets", "handstudio.engine.formats.realsense_file",
           "handstudio.engine.fit.subject", "handstudio.engine.jobs.dataset_fit",
           "handstudio.engine.fit.plausibility", "handstudio.engine.learn.trainer",
           "handstudio.engine.evaluate.protocol", "handstudio.engine.evaluate.joints",
           "handstudio.engine.jobs.units", "handstudio.engine.files.project",
           "handstudio.engine.files.export", "handstudio.engine.model.store")

_CLI_CHILD = r"""
import importlib, json, sys, time, traceback
out, preload, argv = sys.argv[1], sys.argv[2].split(","), sys.argv[3:]
for m in preload:
    importlib.import_module(m)
def status(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
base = status("VmRSS:")
try:
    with open("/proc/self/clear_refs", "w") as fh:      # VmHWM from here on
        fh.write("5")
except OSError:
    pass
from handstudio.app.cli import main
t = time.perf_counter()
try:
    rc = main(argv)
except BaseException:
    traceback.print_exc()
    rc = "escape"
with open(out, "w") as fh:
    json.dump({"rc": rc, "seconds": time.perf_counter() - t, "base": base,
               "peak": status("VmHWM:")}, fh)
"""


_READ_CHILD = r"""
import importlib, json, sys, time, traceback
out, target, args = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
mod, _, fn = target.partition(":")
func = getattr(importlib.import_module(mod), fn)
def status(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
base = status("VmRSS:")
try:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
except OSError:
    pass
from handstudio.engine.core.errors import HandStudioError
t = time.perf_counter()
try:
    r = func(*args)
    kind, msg = "ok", f"{sum(len(s) for s in r)} frames"
except HandStudioError as e:
    kind, msg = "error", str(e)
except BaseException as e:
    kind, msg = "escape", "".join(traceback.format_exception(e))[-500:]
with open(out, "w") as fh:
    json.dump({"kind": kind, "message": msg[:300], "seconds": time.perf_counter() - t,
               "memory": status("VmHWM:") - base}, fh)
"""


def read_in_child(target: str, *args, timeout: float = 600.0) -> dict:
    """module:function(*args) in a fresh interpreter: outcome, seconds, and the resident
    memory it added at its peak (VmHWM after the imports reset; no tracemalloc, whose
    bookkeeping of every string a text reader makes slows it tenfold)."""
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "r.json"
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        try:
            subprocess.run([sys.executable, "-c", _READ_CHILD, str(rec), target,
                            json.dumps([str(a) for a in args])], timeout=timeout, env=env,
                           capture_output=True)
        except subprocess.TimeoutExpired:
            return {"kind": "hang", "seconds": timeout, "memory": 0, "message": ""}
        try:
            return json.loads(rec.read_text())
        except (OSError, ValueError):
            return {"kind": "escape", "seconds": 0.0, "memory": 0, "message": "died"}


class Case:
    """One command on prepared inputs (see the module docstring). argv: the command's
    arguments (paths already in the case's folder); file: what the message must name (None:
    a flag); cause: what it must say; fits: a run that does work (no 10 s goal); check:
    check(stderr) -> a problem or None; size_of: the input whose size bounds the memory."""

    def __init__(self, item, name, folder, argv, file=None, cause="", rc=2, fits=False,
                 check=None, size_of=None):
        self.item, self.name, self.folder, self.argv = item, name, Path(folder), argv
        self.file, self.cause, self.rc, self.fits, self.check = file, cause, rc, fits, check
        self.size_of = size_of if size_of is not None else file
        self.memory_goal = not fits or size_of is not None     # a fit's memory is its own


def _snapshot(folder: Path) -> dict:
    import hashlib
    out = {}
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            out[str(f.relative_to(folder))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def run_case(case: Case) -> dict:
    """Run a case's command in a fresh interpreter; its outcome and every goal checked."""
    from handstudio.engine.core.folder_lock import LOCK_NAME

    before = _snapshot(case.folder)
    rec = case.folder.parent / f".{case.name}.json"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    t = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", _CLI_CHILD, str(rec), ",".join(PRELOAD),
                               *map(str, case.argv)], capture_output=True, text=True,
                              timeout=600, env=env)
        err = proc.stderr
    except subprocess.TimeoutExpired:
        return {"item": case.item, "case": case.name, "ok": False, "problems": ["hang (600 s)"]}
    wall = time.perf_counter() - t
    try:
        r = json.loads(rec.read_text())
    except (OSError, ValueError):
        r = {"rc": f"died ({proc.returncode})", "seconds": wall, "base": 0, "peak": 0}
    after = _snapshot(case.folder)
    problems = []
    mine = [ln for ln in err.splitlines() if ln.startswith("handstudio: error: ")]
    if r["rc"] != case.rc:
        problems.append(f"exit status {r['rc']}, expected {case.rc}")
    if "Traceback" in err:
        problems.append("a traceback: " + err.strip().splitlines()[-1][:160])
    if case.rc == 2:
        if len(mine) != 1:
            problems.append(f"{len(mine)} error lines")
        elif case.file is not None and str(case.file) not in mine[0]:
            problems.append(f"the message names no {Path(case.file).name}: {mine[0][:200]}")
        elif case.cause not in mine[0]:
            problems.append(f"the message does not say {case.cause!r}: {mine[0][:200]}")
    changed = [k for k in before if after.get(k) != before[k]]
    if changed:
        problems.append(f"changed the user's {changed[:3]}")
    if any(Path(k).name == LOCK_NAME and k not in before for k in after):
        problems.append("left a lock behind")
    size = Path(case.size_of).stat().st_size if case.size_of and Path(case.size_of).is_file() \
        else 0
    ratio = max(r["peak"] - r["base"], 0) / max(size, MiB)
    if not case.fits and r["seconds"] > LIMIT_S:
        problems.append(f"{r['seconds']:.1f} s (goal {LIMIT_S:g} s)")
    if ratio > 20 and case.memory_goal:
        problems.append(f"memory {ratio:.1f}x the file (goal 20x)")
    if case.check is not None:
        extra = case.check(err)
        if extra:
            problems.append(extra)
    return {"item": case.item, "case": case.name, "ok": not problems, "problems": problems,
            "fits": case.fits, "memory_goal": case.memory_goal,
            "seconds": round(r["seconds"], 2), "wall_seconds": round(wall, 2),
            "memory_mb": round(max(r["peak"] - r["base"], 0) / MiB, 1),
            "file_mb": round(size / MiB, 2), "ratio": round(ratio, 2),
            "message": mine[0][len("handstudio: error: "):][:300] if mine else None}


def _synth_dataset(folder: Path, subjects: int, points: int = 60) -> Path:
    from handstudio.engine.data.synth import generate_dataset
    generate_dataset(folder, subjects, 1, kind="3d", n_points=points, seed=5)
    return folder


def _annotated(model, camera, n, seed=1):
    from handstudio.engine.data.synth import render_depth, sample_pose
    from handstudio.engine.model.hand_joints import hand_joints
    depths, joints = [], []
    for f in range(n):
        th = sample_pose(model, np.random.default_rng([seed, f]), gesture="open")
        depths.append(render_depth(model, th, camera).depth)
        joints.append(hand_joints(model, th))
    return depths, np.stack(joints)


def _set_number(path: Path, line: int, value: str, field: int = 3) -> None:
    rows = path.read_text().splitlines()
    tok = rows[line - 1].split()
    tok[field] = value
    rows[line - 1] = " ".join(tok)
    path.write_text("\n".join(rows) + "\n")


def issue20_cases(d: Path) -> list:
    """The cases of issue 20 (items 1-14) with their inputs made under `d`."""
    import shutil

    from handstudio.engine.core.folder_lock import LOCK_NAME
    from handstudio.engine.data.synth import make_subject, sample_3d, sample_pose
    from handstudio.engine.formats.clouds import save_points
    from handstudio.engine.formats.datasets import bighand, icvl, msra, nyu
    from handstudio.engine.model.store import default_model
    from handstudio.engine.model.template import load_template

    cases = []
    base = _synth_dataset(d / "ds", 3)
    real = Path(__file__).resolve().parents[1] / "examples" / "sr305-right-open-hand" / "30.png"

    def folder(name):
        f = d / "cases" / name
        f.mkdir(parents=True)
        return f

    def dataset(f, n=3):
        return shutil.copytree(base, f / "ds") if n == 3 else _synth_dataset(f / "ds", n)

    # 1. a summary.csv of the user's in the results folder
    f = folder("summary-csv")
    (f / "U").mkdir()
    (f / "U" / "summary.csv").write_text("a,b\n")
    cases.append(Case(1, "summary-csv", f, ["fit", dataset(f), "--out", f / "U", "--workers",
                                            "2", "--quiet"], f / "U" / "summary.csv",
                      "exists and is not from a dataset fit"))
    # 2. one subject's camera.json corrupt: the others fitted, the subject a failed row
    f = folder("unreadable-subject")
    ds = dataset(f)
    cam = ds / "subject-001" / "recording" / "camera.json"
    cam.write_text('{"format": "handstudio-recording", "frames": [')

    def two_fitted(err, out=f / "out"):
        from handstudio.engine.jobs.dataset_fit import read_summary
        s = read_summary(out) or {}
        done = (s.get("done"), s.get("failed"))
        return None if done == (2, 1) else f"summary: {done} done, failed"
    cases.append(Case(2, "unreadable-subject", f, ["fit", ds, "--out", f / "out", "--schedule",
                                                   "quick", "--points", "60", "--workers", "2",
                                                   "--quiet"],
                      cam, "1 of 3 subjects failed", fits=True, check=two_fitted))
    # 4. a results folder locked by another run (a live process: pid 1 of this host)
    import socket
    for cmd in ("fit", "eval"):
        f = folder(f"locked-{cmd}")
        (f / "R").mkdir()
        (f / "R" / LOCK_NAME).write_text(json.dumps(
            {"pid": 1, "host": socket.gethostname(), "started": "2026-01-01 09:00:00 +0000",
             "what": "handstudio fit DATASET", "token": "other"}))
        extra = ["--components", "1"] if cmd == "eval" else []
        cases.append(Case(4, f"locked-{cmd}", f, [cmd, dataset(f), "--out", f / "R", *extra,
                                                  "--quiet"], f / "R",
                          "in use by another run (process 1 on"))
    # 5. --workers 1000: capped by the cores, said in one line, the fit runs
    f = folder("workers-1000")
    cases.append(Case(5, "workers-1000", f, ["fit", dataset(f, 1), "--out", f / "out",
                                             "--workers", "1000", "--schedule", "quick",
                                             "--points", "60", "--quiet"], rc=0, fits=True,
                      check=lambda err: None if "capped to" in err else "no capped note"))
    # 6. non-finite float flags
    for name, argv, flag in (("l-skin-nan", ["train", "DS", "--out", "M.npz", "--l-skin", "nan"],
                              "--l-skin"),
                             ("l-offset-inf", ["eval", "DS", "--out", "R", "--l-offset", "inf"],
                              "--l-offset")):
        f = folder(name)
        ds = dataset(f)
        argv = [ds if a == "DS" else f / a if a[0].isupper() else a for a in argv]
        cases.append(Case(6, name, f, argv, None, f"{flag} must be a finite number"))
    # 7. .db3 files whose topics.id is NULL or text
    try:
        from handstudio.engine.data.realsense import realsense_available
        sdk = realsense_available() is None
    except Exception:  # noqa: BLE001
        sdk = False
    if sdk:
        import sqlite3
        from tests.engine.test_realsense import depth_frames, record_with_sdk
        good = record_with_sdk(d / "good.db3", depth_frames(2))
        for name, v in (("db3-id-null", None), ("db3-id-text", "abc")):
            f = folder(name)
            bad = f / "bad.db3"
            c = sqlite3.connect(bad)
            c.execute("CREATE TABLE topics(id, name, type, serialization_format, "
                      "offered_qos_profiles)")
            c.execute("CREATE TABLE messages(id, topic_id, timestamp, data)")
            c.execute(f"ATTACH '{good}' AS s")
            c.execute("INSERT INTO topics SELECT * FROM s.topics")
            c.execute("INSERT INTO messages SELECT * FROM s.messages")
            c.execute("UPDATE topics SET id = ? WHERE rowid = 1", (v,))
            c.commit()
            c.close()
            cases.append(Case(7, name, f, ["fit", bad, "--out", f / "r.npz", "--quiet"], bad,
                              "a topics row's id is"))
    # 8 and 14. damaged training checkpoints (the run's own fingerprint: a finished run's)
    from handstudio.app.cli import main as cli_main
    tr = d / "train"
    tr.mkdir()
    ck0 = tr / "m.npz.checkpoint.npz"
    import contextlib
    import io as _io
    with contextlib.redirect_stderr(_io.StringIO()), contextlib.redirect_stdout(_io.StringIO()):
        assert cli_main(["train", str(base), "--out", str(tr / "m.npz"), "--components", "2",
                         "--iterations", "1", "--repeats", "1", "--points", "60",
                         "--quiet"]) == 0
    with np.load(ck0, allow_pickle=False) as z:
        arrays0 = {k: z[k] for k in z.files}
    from handstudio.engine.core.npz import write_npz_atomic
    V = arrays0["V"].copy()
    V[0, 0, 0] = np.nan
    for name, change, cause in (
            ("ck-history-truncated", {"history_json": np.array(str(arrays0["history_json"])[:17])},
             "training history is not valid JSON"),
            ("ck-betas-removed", {"betas": None}, "no betas"),
            ("ck-n-subjects-1e9", {"n_subjects": np.array(1e9)}, "n_subjects has dtype float64"),
            ("ck-stage-minus-5", {"stage": np.array(-5)}, "stage is -5"),
            ("ck-stage-1e12", {"stage": np.array(10 ** 12)}, "the schedule has"),
            ("ck-V-nan", {"V": V}, "V holds NaN")):
        f = folder(name)
        arrays = dict(arrays0)
        for k, v in change.items():
            if v is None:
                del arrays[k]
            else:
                arrays[k] = v
        ck = f / "ck.npz"
        write_npz_atomic(ck, arrays)
        cases.append(Case(8, name, f, ["train", dataset(f), "--out", f / "m.npz",
                                       "--components", "2", "--iterations", "1", "--repeats",
                                       "1", "--points", "60", "--checkpoint", ck, "--quiet"],
                          ck, cause, check=lambda err, f=f: "a model was written"
                          if (f / "m.npz").exists() else None))
    # 9. pose files of 1e300, 1e308, 1e6 rad
    for name, k, v in (("pose-1e300", 3, 1e300), ("pose-1e308", 10, 1e308),
                       ("pose-1e6-rad", 12, 1e6)):
        f = folder(name)
        th = [0.0] * 29
        th[k] = v
        (f / "pose.json").write_text(json.dumps({"theta": th}))
        cases.append(Case(9, name, f, ["fit", real, "--camera", "sr305", "--init",
                                       f / "pose.json", "--out", f / "r.npz", "--quiet"],
                          f / "pose.json",
                          "is no " + ("translation" if k in (3, 4, 5) else "angle")))
    # 10, 11. annotations: 1e308, all-NaN NYU, a missing PNG, PNGs beyond the annotations,
    # a duplicated BigHand line
    _, subj = make_subject(load_template(), 3, 0, "man")

    def joints_case(item, name, fmt, writer_path, damage, target, cause):
        f = folder(name)
        depth, joints = _annotated(subj, getattr({"msra": msra, "icvl": icvl, "bighand": bighand,
                                                  "nyu": nyu}[fmt], "CAMERA"), 3)
        root = f / writer_path
        {"msra": msra.write_msra, "icvl": icvl.write_icvl, "bighand": bighand.write_bighand,
         "nyu": nyu.write_nyu}[fmt](root, depth, joints)
        bad = damage(f)
        cases.append(Case(item, name, f, ["eval-joints", target(f), "--format", fmt, "--out",
                                          f / "R", "--quiet"], bad, cause))

    def msra_1e308(f):
        _set_number(f / "P1" / "TIP" / "joint.txt", 3, "1e308", 4)
        return f / "P1" / "TIP" / "joint.txt"
    joints_case(10, "msra-1e308", "msra", "P1/TIP", msra_1e308, lambda f: f / "P1",
                "line 3: the value 1e+308 is no annotation")

    def icvl_1e308(f):
        _set_number(f / "i" / "labels.txt", 2, "1e308")
        return f / "i" / "labels.txt"
    joints_case(10, "icvl-1e308", "icvl", "i", icvl_1e308, lambda f: f / "i" / "labels.txt",
                "line 2: the value 1e+308 is no annotation")

    def bighand_1e308(f):
        _set_number(f / "b" / "Training_Annotation.txt", 1, "1e308")
        return f / "b" / "Training_Annotation.txt"
    joints_case(10, "bighand-1e308", "bighand", "b", bighand_1e308,
                lambda f: f / "b" / "Training_Annotation.txt",
                "line 1: the value 1e+308 is no annotation")

    def nyu_mat(f, fill):
        import scipy.io as sio
        mat = f / "n" / nyu.MAT_NAME
        doc = sio.loadmat(str(mat))
        xyz = doc["joint_xyz"]
        xyz[:] = fill
        sio.savemat(str(mat), {"joint_xyz": xyz, "joint_uvd": doc["joint_uvd"]})
        return mat
    joints_case(10, "nyu-all-nan", "nyu", "n", lambda f: nyu_mat(f, np.nan), lambda f: f / "n",
                "frame 1 has no annotated joint")

    def nyu_missing_png(f):
        (f / "n" / "depth_1_0000002.png").unlink()
        return f / "n" / "depth_1_0000002.png"
    joints_case(11, "nyu-missing-png", "nyu", "n", nyu_missing_png, lambda f: f / "n",
                "missing: 1 of the 3 annotated frames")

    def nyu_extra_png(f):
        shutil.copy(f / "n" / "depth_1_0000001.png", f / "n" / "depth_1_0000004.png")
        return f / "n" / "depth_1_0000004.png"
    joints_case(11, "nyu-fewer-annotations", "nyu", "n", nyu_extra_png, lambda f: f / "n",
                "has no annotation")

    def bighand_dup(f):
        af = f / "b" / "Training_Annotation.txt"
        rows = af.read_text().splitlines()
        af.write_text("\n".join(rows + [rows[1]]) + "\n")
        return af
    joints_case(11, "bighand-duplicate-line", "bighand", "b", bighand_dup,
                lambda f: f / "b" / "Training_Annotation.txt", "annotated again (first on line 2)")
    # 12. a 300,001-line ICVL labels.txt, two frames asked for: fitted, fast, small
    f = folder("icvl-300k-frames-0-2")
    lf = icvl_big(f, subj)
    cases.append(Case(12, "icvl-300k-frames-0-2", f, ["fit", lf, "--format", "icvl", "--frames",
                                                     "0:2", "--out", f / "r.npz",
                                                     "--schedule", "quick", "--quiet"],
                      rc=0, fits=True, size_of=lf))
    # 13. a cloud of random noise: no hand-like shape, named first; no side suggested
    f = folder("noise-cloud")
    rng = np.random.default_rng(0)
    save_points(f / "noise.ply", rng.uniform(-0.08, 0.08, (1500, 3)) + [0, 0, 0.5])

    def shapeless(err):
        if "likely cause: the points form no surface" not in err:
            return "the cause does not say the points form no surface"
        return "a side is suggested" if "left" in err else None
    cases.append(Case(13, "noise-cloud", f, ["fit", f / "noise.ply", "--out", f / "r.npz",
                                             "--schedule", "quick", "--cloud-points", "400",
                                             "--quiet"], rc=0, fits=True, check=shapeless))
    # 14. a string schema_version; a millimetre cloud
    from handstudio.engine.files.project import Project, save_project
    f = folder("schema-version-string")
    save_project(f / "p0.hsproj", Project())
    _rewrite_manifest(f / "p0.hsproj", f / "p.hsproj", schema_version="1")
    (f / "p0.hsproj").unlink()
    cases.append(Case(14, "schema-version-string", f, ["export", f / "p.hsproj", "--out",
                                                       f / "x.glb"], f / "p.hsproj",
                      "schema_version must be an integer, got '1' (str)"))
    f = folder("millimetre-cloud")
    m = default_model()
    smp = sample_3d(m, sample_pose(m, rng), 300, rng)
    save_points(f / "mm.ply", smp["points"] * 1000.0, smp["normals"])
    cases.append(Case(14, "millimetre-cloud", f, ["fit", f / "mm.ply", "--out", f / "r.npz",
                                                  "--quiet"], f / "mm.ply", "--cloud-units mm"))
    return cases


def _rewrite_manifest(src: Path, dst: Path, **change) -> None:
    with zipfile.ZipFile(src) as zi:
        members = {i.filename: zi.read(i) for i in zi.infolist()}
    doc = json.loads(members["project.json"])
    doc.update(change)
    members["project.json"] = json.dumps(doc).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zo:
        for n, c in members.items():
            zo.writestr(n, c)
    dst.write_bytes(buf.getvalue())


def icvl_big(f: Path, subj, lines: int = 300_001) -> Path:
    """An ICVL labels.txt of `lines` lines (about 35 MB) of which only the first two frames'
    depth images exist (rendered hands: the fit of frames 0:2 is a real one)."""
    from handstudio.engine.formats.datasets import icvl
    depth, joints = _annotated(subj, icvl.CAMERA, 2)
    icvl.write_icvl(f, depth, joints)
    lf = f / "labels.txt"
    first = lf.read_text().splitlines()
    row = " ".join(f"{float(x):.0f}" for x in first[0].split()[1:])
    with open(lf, "w") as fh:
        fh.write("\n".join(first) + "\n")
        for i in range(2, lines):
            fh.write(f"seq01/image_{i:06d}.png {row}\n")
    return lf


def lost_worker_cases(d: Path) -> dict:
    """fit DATASET, eval, eval-joints on a LocalCluster of one worker process killed with
    SIGKILL at the first result, against an uninterrupted run; eval cancelled and resumed.
    {case: {"equal", "seconds", "killed_at"}}."""
    import signal

    from handstudio.engine.core.cancel import Cancelled
    from handstudio.engine.core.cluster import Cluster
    from handstudio.engine.data.synth import make_subject
    from handstudio.engine.evaluate.joints import JointEvalOptions
    from handstudio.engine.evaluate.protocol import EvalOptions
    from handstudio.engine.jobs.evaluation import UNITS, evaluate
    from handstudio.engine.jobs.joint_evaluation import evaluate_joints
    from handstudio.engine.jobs.dataset_fit import fit_dataset
    from handstudio.engine.fit.result import load_result
    from handstudio.engine.formats.datasets import msra, open_dataset
    from handstudio.engine.model.template import load_template

    ds = _synth_dataset(d / "lost-ds", 3)
    out = {}
    with Cluster(None, 1, processes=True) as client:
        def killer():
            hit = []

            def progress(step, total, info):
                if not hit and info.get("status", "") != "resumed" \
                        and info.get("stage") != "resumed":
                    (_, pid), = client.run(os.getpid).items()
                    os.kill(pid, signal.SIGKILL)
                    hit.append(f"{step}/{total}")
            return progress, hit

        def timed(fn):
            t = time.perf_counter()
            r = fn()
            return r, round(time.perf_counter() - t, 1)

        plain, _ = timed(lambda: fit_dataset(ds, d / "fit-plain", schedule="quick", points=60,
                                             scheduler=client))
        prog, hit = killer()
        _, sec = timed(lambda: fit_dataset(ds, d / "fit-hit", schedule="quick", points=60,
                                           scheduler=client, progress=prog))
        client.wait_for_workers(1, timeout=120)
        same = all(np.array_equal(load_result(d / "fit-plain" / f"{n}.npz").thetas,
                                  load_result(d / "fit-hit" / f"{n}.npz").thetas)
                   for n in ("subject-000", "subject-001", "subject-002"))
        out["fit-dataset"] = {"equal": bool(same), "seconds": sec, "killed_at": hit}
        opts = EvalOptions(points=60, iterations=1, repeats=1, init="rigid", pcg_iterations=4)
        ev0 = evaluate(ds, components=(1,), seed=1, options=opts, scheduler=client)
        prog, hit = killer()
        ev1, sec = timed(lambda: evaluate(ds, components=(1,), seed=1, options=opts,
                                          scheduler=client, progress=prog))
        client.wait_for_workers(1, timeout=120)

        def same_eval(a, b):
            return all(np.array_equal(a.errors_mm[k], b.errors_mm[k]) for k in a.errors_mm) \
                and sorted(a.errors_mm) == sorted(b.errors_mm)
        out["eval"] = {"equal": same_eval(ev0, ev1), "seconds": sec, "killed_at": hit}
        rep = d / "eval-report"
        try:
            evaluate(ds, components=(1,), seed=1, options=opts, scheduler=client, out=rep,
                     cancel=lambda: len(list((rep / UNITS).glob("*.npz"))) >= 3
                     if (rep / UNITS).is_dir() else False)
        except Cancelled:
            pass
        kept = len(list((rep / UNITS).glob("*.npz")))
        ev2, sec = timed(lambda: evaluate(ds, components=(1,), seed=1, options=opts,
                                          scheduler=client, out=rep))
        out["eval-resumed"] = {"equal": same_eval(ev0, ev2), "seconds": sec,
                               "units_kept": kept,
                               "units": len(list((rep / UNITS).glob("*.npz")))}
        t = load_template()
        _, subj = make_subject(t, 3, 0, "man")
        depth, joints = _annotated(subj, msra.CAMERA, 3, seed=4)
        msra.write_msra(d / "lost-msra" / "P1" / "TIP", depth, joints)
        seqs = open_dataset(d / "lost-msra" / "P1")
        jo = JointEvalOptions(points=60, schedule="quick", chunk=1)
        j0 = evaluate_joints(seqs, t, jo, scheduler=client)
        prog, hit = killer()
        j1, sec = timed(lambda: evaluate_joints(seqs, t, jo, scheduler=client, progress=prog))
        client.wait_for_workers(1, timeout=120)
        out["eval-joints"] = {"equal": bool(np.array_equal(j0.predicted, j1.predicted)),
                              "seconds": sec, "killed_at": hit}
    return out


def nyu_center_shift(d: Path) -> dict:
    """The points of one NYU frame under both principal-point conventions: mean shift in
    pixels (1 in x and in y) and millimetres."""
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.synth import make_subject
    from handstudio.engine.formats.datasets import nyu, open_dataset
    from handstudio.engine.model.template import load_template

    _, subj = make_subject(load_template(), 3, 0, "man")
    depth, joints = _annotated(subj, nyu.CAMERA, 1)
    nyu.write_nyu(d / "nyu-center", depth, joints)
    every = DepthOptions(max_points=None)
    a = open_dataset(d / "nyu-center")[0].frame(0, every)
    b = open_dataset(d / "nyu-center", nyu_center="python")[0].frame(0, every)
    dx = (a.points[:, 0] - b.points[:, 0]) / a.points[:, 2] * nyu.CAMERA.fx
    shift = np.linalg.norm(a.points - b.points, axis=1)
    return {"shift_px": round(float(np.mean(dx)), 4),
            "shift_mm_at_hand": round(float(np.mean(shift)) * 1e3, 3),
            "median_depth_m": round(float(np.median(a.points[:, 2])), 3)}


def issue20(d: Path, w) -> dict:
    """Every case of issue 20 (module docstring), printed one per line; the JSON summary."""
    cases = issue20_cases(d)
    rows = []
    for c in cases:
        r = run_case(c)
        rows.append(r)
        print(f"  item {r['item']:>2} {r['case']:28s} {'ok  ' if r['ok'] else 'FAIL'} "
              f"{r.get('seconds', 0):6.2f} s  {r.get('memory_mb', 0):7.1f} MB "
              f"(x{r.get('ratio', 0):.2f} of {r.get('file_mb', 0):.2f} MB)  "
              + ("; ".join(r["problems"]) if r["problems"] else (r.get("message") or "")[:110]),
              flush=True)
    lf = d / "cases" / "icvl-300k-frames-0-2" / "labels.txt"
    big = {"file_mb": round(lf.stat().st_size / MiB, 1)}
    for reader in ("icvl-first2", "icvl-all"):
        r = read_in_child(READERS[reader], lf)
        big[reader] = {"outcome": r["kind"], "seconds": round(r["seconds"], 2),
                       "memory_mb": round(r["memory"] / MiB, 1),
                       "ratio": round(r["memory"] / lf.stat().st_size, 2),
                       "message": r["message"][:160]}
    print(f"  ICVL labels.txt of 300,001 lines, read alone (only frames 0, 1 have their depth "
          f"image): {big}")
    lost = lost_worker_cases(d)
    print(f"  a killed worker: {lost}")
    nyu = nyu_center_shift(d)
    print(f"  NYU principal point (320, 240) against (319, 239): {nyu}")
    refusals = [r for r in rows if not r.get("fits") and "seconds" in r]
    return {"cases": len(rows), "ok": sum(r["ok"] for r in rows),
            "failures": [{"case": r["case"], "problems": r["problems"]}
                         for r in rows if not r["ok"]],
            "items": sorted({r["item"] for r in rows} | {3, 12, 15}),
            "max_refusal_seconds": max((r["seconds"] for r in refusals), default=None),
            "max_refusal_ratio": max((r["ratio"] for r in rows if r.get("memory_goal")
                                      and "ratio" in r), default=None),
            "rows": rows, "icvl_300k_read": big, "lost_worker": lost,
            "lost_worker_equal": all(v["equal"] for v in lost.values()),
            "nyu_center": nyu}


def main() -> None:
    global WARM
    ap = argparse.ArgumentParser()
    ap.add_argument("--mutants", type=int, default=60, help="mutants per valid file (default 60)")
    ap.add_argument("--cases", action="store_true",
                    help="only issue 20's cases (no mutants of the readers' files)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker()
        return
    pin = pin_one_core()
    header("robustness", pin)
    if args.cases:
        t_all = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            WARM = _warm_files(d)
            w = Worker()
            res = issue20(d, w)
            w.close()
        emit({"benchmark": "robustness", "issue20": res,
              "seconds": round(time.perf_counter() - t_all, 1), "load": load_report(), **pin})
        return
    rng = np.random.default_rng(0)
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        valid = valid_files(d)
        WARM = _warm_files(d, made=True)
        valid_speed = _valid_speed(d)
        hostile = hostile_files()
        w = Worker()
        stats = {}
        for fmt, (reader, files) in valid.items():
            s = stats.setdefault(fmt, {"tried": 0, "escapes": 0, "hangs": 0, "over_10s": 0,
                                       "max_seconds": 0.0, "max_cpu_seconds": 0.0, "peak_mb": 0.0, "max_ratio": 0.0,
                                       "loaded": 0, "refused": 0, "examples": []})
            inputs = []
            for name, data in files:
                inputs.append((name, data))
                is_zip = data[:2] == b"PK"
                inputs += [(name, m) for m in mutants(data, args.mutants, rng, is_zip)]
            inputs += hostile.get(fmt, [])
            for name, data in inputs:
                f = d / "in" / name
                f.parent.mkdir(parents=True, exist_ok=True)
                if name.endswith("camera.json"):
                    (f.parent / "0.xyz").write_text("0 0 0.5\n")
                f.write_bytes(data)
                r = w.ask(reader, f)
                s["tried"] += 1
                if r["kind"] == "hang":
                    s["hangs"] += 1
                elif r["kind"].startswith("escape"):
                    s["escapes"] += 1
                    if len(s["examples"]) < 3:
                        s["examples"].append(f"{name}: {r['kind'][:160]}")
                elif r["kind"] == "ok":
                    s["loaded"] += 1
                else:
                    s["refused"] += 1
                if r["seconds"] > LIMIT_S:
                    s["over_10s"] += 1
                if r["seconds"] > 2.0 and os.environ.get("ROBUSTNESS_KEEP"):
                    keep = Path(os.environ["ROBUSTNESS_KEEP"])
                    keep.mkdir(parents=True, exist_ok=True)
                    (keep / f"{fmt}-{s['tried']}-{Path(name).name}").write_bytes(data)
                s["max_seconds"] = max(s["max_seconds"], round(r["seconds"], 3))
                s["max_cpu_seconds"] = max(s["max_cpu_seconds"], round(r["cpu"], 3))
                s["peak_mb"] = max(s["peak_mb"], round(r["peak"] / MiB, 2))
                s["max_ratio"] = max(s["max_ratio"], round(r["peak"] / max(len(data), MiB), 2))
        print("issue 20's cases:")
        res20 = issue20(d, w)
        w.close()
    for fmt, s in stats.items():
        if not s["examples"]:
            del s["examples"]
        print(f"{fmt:24s} tried {s['tried']:4d}  loaded {s['loaded']:4d}  refused {s['refused']:4d}  "
              f"escapes {s['escapes']}  hangs {s['hangs']}  max {s['max_seconds']:6.2f} s "
              f"({s['max_cpu_seconds']:5.2f} s CPU)  "
              f"peak {s['peak_mb']:8.1f} MB  max ratio {s['max_ratio']:6.2f}")
    own = {k: v for k, v in stats.items() if not k.startswith("trimesh")}
    base = slow_loop_baselines()
    print(f"compiled loops vs their Python references: {base}")
    print(f"own readers vs trimesh.load on valid files: {valid_speed}")
    tm = {k[len("trimesh-"):]: {"max_ratio": v["max_ratio"], "max_seconds": v["max_seconds"],
                                "escapes": v["escapes"], "hangs": v["hangs"]}
          for k, v in stats.items() if k.startswith("trimesh")}
    mine = {k: {"max_ratio": stats[k]["max_ratio"], "max_seconds": stats[k]["max_seconds"]}
            for k in ("ply-mesh", "ply-binary", "obj")}
    emit({"benchmark": "robustness", "mutants_per_file": args.mutants,
          "formats": stats, "inputs": sum(s["tried"] for s in own.values()),
          "escapes": sum(s["escapes"] for s in own.values()),
          "hangs": sum(s["hangs"] for s in own.values()),
          "over_10s": sum(s["over_10s"] for s in own.values()),
          "max_seconds": max(s["max_seconds"] for s in own.values()),
          "max_cpu_seconds": max(s["max_cpu_seconds"] for s in own.values()),
          "peak_mb": max(s["peak_mb"] for s in own.values()),
          "max_ratio": max(s["max_ratio"] for s in own.values()),
          "goal_ratio_under_20": all(s["max_ratio"] < 20 for s in own.values()),
          "slow_loops": base, "trimesh": tm, "own_ply_obj": mine, "valid_speed": valid_speed,
          "issue20": res20,
          "seconds": round(time.perf_counter() - t_all, 1), "load": load_report(), **pin})


if __name__ == "__main__":
    main()
