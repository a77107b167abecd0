"""Compile the fitting's numba kernels once per process, in one thread (engine.core.warmup
says why), and tell whether numba's on-disk cache already holds them.
engine.learn.trainer.compile_training_kernels does the same for the training.

The kernels are compiled by their argument types (FIT_SIGNATURES: the types of every call
a fit makes, the table `exercise` produces; tests/engine/test_warmup.py checks the two
agree), not by running a small fit: so any kernel can be compiled in any process and in
any order, and a fresh install's compilation is spread over two processes
(`compile_kernels_in_parallel`), each taking the next kernel whose callees are done,
without one waiting for the other's posing and limit-surface kernels. With the disk cache
warm, `compile_kernels` loads them (under a second); cold, it compiles them (about 11 s of
CPU on this project's machine; `python -m benchmarks.first_run` prints each kernel's
share). `kernels_cached()` lets a caller say so before it happens (the CLI prints a line,
the window a status message).
"""
from __future__ import annotations

import importlib
import time

import numpy as np

from handstudio.engine.core.warmup import once

# The compiled kernels a fit of depth frames calls (depth pipeline, automatic
# initialisation, LM), each with the argument types of its calls, in the order
# compile_kernels compiles them: a kernel after the kernels it calls (`calls`), the costly
# and the much-called ones first (what two processes share best), the depth pipeline's
# last (a command reading depth images compiles them itself meanwhile: Compilation). A
# type is "f8", "f4", "i8", "i4", "b" (float64, float32, int64, int32, bool), an array
# "f8:2C" (dtype, ndim, layout), "ro f8:2C" a read-only one, "T*n" n of them in a row.
# (module, kernel, calls, signatures)
FIT_SIGNATURES = (
    ("handstudio.engine.surface.kernels", "_point_weights", (), (
        "i8, f8, f8, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, i8, i8:1C, f8:1C, "
        "f8:2C*2, f8:1C*12",)),
    ("handstudio.engine.model.kinematics", "_fk_kernel", (), (
        "f8:3C, f8:2C, i8:1C, f8:1C, i8:1C*4, f8:2C, f8:1C, f8:3C*4, f8:2C*2",)),
    ("handstudio.engine.model.kinematics", "_dtheta_kernel", (), (
        "f8:2C, f8:2C, f8:3C, i8:1C*3, f8:2C*2, f8:3C, f8:1C, f8:2C, f8:1C, f8:3C",)),
    ("handstudio.engine.surface.kernels", "walk_kernel", (), (
        "ro i8:2C, i8:2C, i8:1C, f8:2C*2, i8",)),
    ("handstudio.engine.fit.init_kernels", "_score_one", (), (
        "f8:2C, f8:1C, f8:2C*4, b, b, f8*7, f8:2C, i8, i8, f8, b, f8, b, f8:2C*2, b:1C, "
        "f8:1C",)),
    ("handstudio.engine.fit.init_kernels", "_rotvec_matrix", (), ("f8:1C, f8:2C",)),
    ("handstudio.engine.fit.init_kernels", "_solve_spd", (), ("f8:2C, f8:1C, f8:1C",)),
    ("handstudio.engine.fit.kernels", "terms_kernel", ("_point_weights",), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C, f8:3C, "
        "ro f8:2C*2, f8:3C, i8, f8*3, b, b, f8:1C*2, f8:2C, f8:3C*2, b, f8:4C",)),
    ("handstudio.engine.fit.kernels", "_u_terms", ("_point_weights",), (
        "i8, f8, f8, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C, i8, "
        "ro f8:2C*2, f8:3C, i8, f8*3, b, b, f8:1C, f8:2C, i8:1C, f8:1C, f8:2C*2, f8:1C*12",)),
    ("handstudio.engine.fit.kernels", "refine_u_kernel", ("_u_terms", "walk_kernel"), (
        "ro i8:2C, i8:2C, b, i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, "
        "i8, f8:2C, ro f8:2C*2, f8:3C, i8, f8*3, b, i8, f8, f8:1C",)),
    ("handstudio.engine.fit.init_kernels", "icp_kernel", ("_rotvec_matrix", "_solve_spd"), (
        "f8:2C, f8:1C, f8:2C*4, b, i8, f8, f8:2C, f8:1C",)),
    ("handstudio.engine.fit.init_kernels", "icp_batch_kernel", ("icp_kernel",), (
        "f8:3C, f8:2C*5, b, i8, f8, f8:3C, f8:2C",)),
    ("handstudio.engine.fit.kernels", "linearize_kernel", (), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C, f8:3C, "
        "ro f8:2C*2, f8:3C, i8, f8*3, b, f8:1C*2, f8:2C, f8:3C*2, f8:2C, f8:3C, f8:2C",)),
    ("handstudio.engine.fit.init_kernels", "icp_system_kernel", (), (
        "f8:2C*2, b, f8:2C*2, f8:3C, i8:1C, b:1C, f8, f8, b, f8:2C, f8:1C",)),
    ("handstudio.engine.fit.init_kernels", "posed_samples_kernel", (), (
        "i8:1C*2, f8:2C*3, f8:3C, i8:1C*3, f8:2C*2, f8:3C, f8:1C, b, f8:2C*2, f8:3C",)),
    ("handstudio.engine.surface.kernels", "evaluate_kernel", ("_point_weights",), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C*2, f8:3C, "
        "f8:2C",)),
    ("handstudio.engine.surface.kernels", "stencil_kernel", ("_point_weights",), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, i8, i8:2C, f8:2C, "
        "f8:3C*2",)),
    ("handstudio.engine.fit.kernels", "schur_point_kernel", (), (
        "f8:2C, f8:3C, f8:2C, f8*3, f8:2C*2, f8:1C",)),
    ("handstudio.engine.fit.init_kernels", "scores_kernel", ("_score_one",), (
        "f8:3C, f8:2C, i8:1C, f8:3C*2, f8:2C*2, b, b, f8*7, f8:2C, i8, i8, f8, b, f8, b, "
        "f8:1C",)),
    ("handstudio.engine.data.depth_kernels", "surface_mask_nb", (), ("f4:2C, f4*4",)),
    ("handstudio.engine.data.depth_kernels", "_root", (), ("i4:1C, i8",)),
    ("handstudio.engine.data.depth_kernels", "label_stats_nb", ("_root",), ("b:2C, f4:2C",)),
    ("handstudio.engine.data.depth_kernels", "grid_dijkstra_nb", (), (
        "i8:2C, i8:1A, i8:1A, f8:2C, f8:1C, i8:1C, f8*4",)),
)
# module -> its kernels of FIT_SIGNATURES
FIT_KERNELS = {}
for _m, _k, _c, _s in FIT_SIGNATURES:
    FIT_KERNELS.setdefault(_m, ())
    FIT_KERNELS[_m] += (_k,)
del _m, _k, _c, _s

_DTYPES = {"f8": "float64", "f4": "float32", "i8": "int64", "i4": "int32", "b": "bool"}


def numba_type(text: str):
    """The numba type of one argument spelled as in FIT_SIGNATURES ("f8", "ro i8:2C")."""
    from numba import from_dtype, types

    readonly = text.startswith("ro ")
    body = text[3:] if readonly else text
    name, _, shape = body.partition(":")
    dtype = from_dtype(np.dtype(_DTYPES[name]))
    if not shape:
        return dtype
    return types.Array(dtype, int(shape[:-1]), shape[-1], readonly=readonly)


def parse_signature(text: str) -> tuple:
    """A FIT_SIGNATURES signature ("f8:2C*2, b") as a tuple of numba types."""
    out = []
    for part in text.split(","):
        part = part.strip()
        spec, _, n = part.partition("*")
        out += [numba_type(spec)] * (int(n) if n else 1)
    return tuple(out)


def signature_text(types_: tuple) -> str:
    """The inverse of parse_signature, with repeats written out (for the test's message)."""
    from numba import types

    names = {v: k for k, v in _DTYPES.items()}
    out = []
    for t in types_:
        if isinstance(t, types.Array):
            out.append(("ro " if not t.mutable else "") + f"{names[str(t.dtype)]}:{t.ndim}{t.layout}")
        else:
            out.append(names[str(t)])
    return ", ".join(out)


def dispatcher(module: str, kernel: str):
    """The numba dispatcher `kernel` of `module`."""
    return getattr(importlib.import_module(module), kernel)


def _dispatchers():
    """The numba dispatchers of FIT_SIGNATURES."""
    return [dispatcher(m, k) for m, k, _, _ in FIT_SIGNATURES]


def kernels_cached() -> bool | None:
    """True when numba's on-disk cache holds a compiled version of every kernel of
    FIT_SIGNATURES for their current source (the first fit then loads them in about a
    second), False when one is missing (a fresh install: the first fit compiles them), None
    when it cannot tell (numba's cache layout is its own; this reads its index files)."""
    try:
        found = _dispatchers()
        if not found:
            return None
        return all(bool(d._cache._cache_file._load_index()) for d in found)
    except Exception:   # noqa: BLE001 - numba internals changed: unknown, not an error
        return None


def compile_one(i: int) -> float:
    """Compile (or load from numba's disk cache) FIT_SIGNATURES[i] in this process, every
    signature of it; returns the seconds it took."""
    module, kernel, _, sigs = FIT_SIGNATURES[i]
    d = dispatcher(module, kernel)
    t = time.perf_counter()
    for text in sigs:
        d.compile(parse_signature(text))
    return time.perf_counter() - t


def compile_kernels() -> None:
    """Compile (or load) every kernel of FIT_SIGNATURES in this process, in their order,
    once (idempotent, thread-safe; engine.core.warmup.once)."""
    once("fit", lambda: [compile_one(i) for i in range(len(FIT_SIGNATURES))])


# ---- a fresh install: the compilation on two processes ----------------------------------
TODO, TAKEN, DONE = 0, 1, 2
STALL_S = 60.0     # a kernel waited for this long on another process's is taken anyway


def _next_task(board, force: bool) -> int | None:
    """Take the first kernel still to do whose callees are done (force: the first to do, or
    one another process took and never finished) -> its index, or None when none is ready;
    -1 when every kernel is done."""
    index = {k: i for i, (_, k, _, _) in enumerate(FIT_SIGNATURES)}
    with board.get_lock():
        if all(s == DONE for s in board[:len(FIT_SIGNATURES)]):
            return -1
        for i, (_, _, calls, _) in enumerate(FIT_SIGNATURES):
            if board[i] == TODO and all(board[index[c]] == DONE for c in calls):
                board[i] = TAKEN
                return i
        if force:
            for i in range(len(FIT_SIGNATURES)):
                if board[i] != DONE:
                    board[i] = TAKEN
                    return i
    return None


def compile_share(board, other_alive=None) -> list:
    """Compile kernels of FIT_SIGNATURES taken from `board` (a shared array of their states,
    TODO / TAKEN / DONE, with a lock) until every one is done; a kernel is taken once its
    callees are done (so they are loaded from the cache rather than compiled twice).
    other_alive(): whether the other process still works (when it is gone, what it took
    and did not finish is taken here). Returns [(index, seconds)] of the kernels compiled
    here."""
    mine, waited = [], 0.0
    while True:
        gone = other_alive is not None and not other_alive()
        i = _next_task(board, force=gone or waited > STALL_S)
        if i == -1:
            return mine
        if i is None:
            time.sleep(0.01)
            waited += 0.01
            continue
        waited = 0.0
        mine.append((i, compile_one(i)))
        with board.get_lock():
            board[i] = DONE


def _compile_child(board) -> None:
    """The other process of Compilation."""
    compile_share(board)


class Compilation:
    """A fresh install's compilation on two processes: `Compilation()` spawns a child that
    starts taking kernels of FIT_SIGNATURES (compile_share) at once, so it can start
    before the caller has read its input (which compiles the depth pipeline's kernels in
    this process: they come last in the table, and the child then finds them in the disk
    cache); `finish()` takes kernels here too until every one is compiled, waits for the
    child and (load=True) loads the child's kernels into this process (compile_kernels,
    well under a second). `cancel()` stops the child (a bad input). A child that fails
    leaves its kernels to this process; in a daemonic process (which may not start
    children) finish() compiles them all here."""

    def __init__(self):
        import multiprocessing as mp

        self.child = None
        if mp.current_process().daemon:     # a daemonic process may not have children
            return
        ctx = mp.get_context("spawn")
        self.board = ctx.Array("b", len(FIT_SIGNATURES))
        self.child = ctx.Process(target=_compile_child, args=(self.board,),
                                 name="handstudio-compile", daemon=True)
        self.child.start()

    def finish(self, load: bool = True) -> None:
        if self.child is None:
            if load:
                compile_kernels()
            else:
                [compile_one(i) for i in range(len(FIT_SIGNATURES))]
            return
        try:
            compile_share(self.board, self.child.is_alive)
            self.child.join()
        finally:
            self.cancel()
        if load:
            compile_kernels()

    def cancel(self) -> None:
        if self.child is not None and self.child.is_alive():
            self.child.terminate()
            self.child.join()


def compile_kernels_in_parallel(load: bool = True) -> None:
    """compile_kernels with the compilation shared by this process and one spawned child
    (Compilation): each takes the next kernel of FIT_SIGNATURES whose callees are done
    and compiles it into numba's on-disk cache, so two cores compile side by side; then,
    with load=True, this process loads the child's kernels from the cache. For a fresh
    install's first run, where compiling is most of the wait."""
    Compilation().finish(load)


# ---- the reference: what a fit compiles ------------------------------------------------------
def tiny_frame(model, theta):
    """A 60-point frame of the model's front side in pose theta (D,), for warm-ups."""
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.surface.loop import surface_for

    surf = surface_for(model.faces, model.n_vertices)
    P = pose_vertices(model, theta, model.default_beta())
    faces, barys = surf.sample(P, 200, 0)
    ev = surf.evaluate(faces, barys, P)
    front = np.flatnonzero(np.einsum("ni,ni->n", ev.normals, ev.points) < 0)[:60]
    return Frame(ev.points[front], ev.normals[front])


def warm_pose(model):
    """A pose (D,) facing a depth camera 0.5 m away."""
    theta = model.zero_pose()
    theta[0:3] = [np.pi, 0.0, 0.0]
    theta[3:6] = [0.0, 0.0, 0.5]
    return theta


def exercise() -> None:
    """A tiny fit's calls: a small depth image through the depth pipeline, an automatic
    initialisation, a fit and the correspondence update. The kernels and argument types
    they compile are FIT_SIGNATURES (tests/engine/test_warmup.py runs this in a fresh
    process and compares; compile_kernels compiles the table, not this)."""
    from handstudio.engine.fit.energy import TermWeights, refine_correspondences
    from handstudio.engine.fit.fast_init import fast_initial_pose
    from handstudio.engine.fit.subject import fit_subject
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.model.template import load_template
    from handstudio.engine.surface.loop import surface_for

    model = load_template()
    theta = warm_pose(model)
    _exercise_depth()
    frame = tiny_frame(model, theta)
    surf = surface_for(model.faces, model.n_vertices)
    P = pose_vertices(model, theta, model.default_beta())
    face, bary = surf.sample(P, len(frame.points), 1)
    Mn = np.tile(np.eye(3), (len(frame.points), 1, 1))     # (N, 3, 3) ray metrics
    refine_correspondences(surf, surf.refine(P), face, bary, frame.points, frame.normals, Mn,
                           TermWeights())
    fit_subject(model, [frame], init=theta[None, :], score_truth=False)
    fast_initial_pose(model, frame)


def _exercise_depth() -> None:
    """The depth pipeline's kernels (segmentation, normals) on a small synthetic image: an
    arm-sized slab 0.5 m away in front of a wall, cut by the image border (so the automatic
    segmentation searches its end geodesically, as for a hand with its forearm)."""
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.camera import Camera
    from handstudio.engine.data.depth import DepthOptions, depth_to_frame

    cam = Camera(width=96, height=96, fx=120.0, fy=120.0, cx=48.0, cy=48.0, name="warm-up")
    z = np.full((96, 96), 1.2, np.float32)
    z[36:60, 0:84] = 0.5
    try:
        depth_to_frame(z, cam, DepthOptions(max_points=200), source="warm-up")
    except HandStudioError:
        pass        # the slab need not pass as a hand: the kernels ran
