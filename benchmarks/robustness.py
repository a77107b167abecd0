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
(engine.data.cloud_kernels: PLY list skipping, LZF) on the issue's slow files, and trimesh
(trimesh.load) on the same PLY and OBJ files as the own readers.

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
    "points": "handstudio.engine.data.pointclouds:load_points",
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
    from handstudio.engine.data.depth import load_depth_image
    return load_depth_image(path, Camera(640, 480, 500.0, 500.0, 320.0, 240.0, None, 1e-3))


def _load_pose(path):
    from handstudio.engine.fit.pose_file import load_pose_file
    return load_pose_file(path, 29)


def _load_camera(path):
    from handstudio.engine.data.recording import read_recording
    return read_recording(Path(path).parent)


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
    from handstudio.engine.data.pointclouds import save_points
    from handstudio.engine.files.export import obj_text, ply_bytes
    from handstudio.engine.files.project import FrameEntry, Project, SubjectEntry, save_project
    from handstudio.engine.fit.result import FitResult, save_result
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template
    from handstudio.engine.data.frame import Frame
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
    from handstudio.engine.data import cloud_kernels as ck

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
    pos_ref = ck.skip_list_element_reference(data, *args)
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
    status, raw = ck.lzf_reference(refs, usize)
    lref = time.perf_counter() - t
    assert status == ck.LZF_OK and raw == out.tobytes()
    return {"ply_list_skip_1M_faces_s": round(fast, 4), "ply_list_skip_python_s": round(ref, 3),
            "ply_list_skip_speedup": round(ref / fast, 1),
            "lzf_53MB_s": round(lfast, 4), "lzf_python_s": round(lref, 3),
            "lzf_speedup": round(lref / lfast, 1)}


WARM = None


def _valid_speed(d: Path) -> dict:
    """Own reader vs trimesh.load on the same valid PLY/OBJ files: best of 3 seconds and
    traced peak memory (MB), in this process."""
    import tracemalloc

    import trimesh

    from handstudio.engine.data.pointclouds import load_points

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


def main() -> None:
    global WARM
    ap = argparse.ArgumentParser()
    ap.add_argument("--mutants", type=int, default=60, help="mutants per valid file (default 60)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker()
        return
    pin = pin_one_core()
    header("robustness", pin)
    rng = np.random.default_rng(0)
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        valid = valid_files(d)
        WARM = [d / "b.ply", d / "m.ply", d / "binary_compressed.pcd", d / "c.xyz", d / "a.ply"]
        (d / "list.ply").write_bytes(
            b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int i\n"
            b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
            + b"\x01" + bytes(4) + np.array([0, 0, 0.5], "<f4").tobytes())
        WARM.append(d / "list.ply")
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
          "seconds": round(time.perf_counter() - t_all, 1), "load": load_report(), **pin})


if __name__ == "__main__":
    main()
