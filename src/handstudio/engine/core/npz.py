"""NumPy .npz archives as HandStudio writes and reads them: pickle-free, atomic, named kinds.

Every HandStudio file that holds arrays (models, fit results, checkpoints, project
members) is an .npz with a `kind` tag and a `format_version`; these are the helpers the
writers and readers share.
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write
from handstudio.engine.core.errors import HandStudioError


def write_npz_atomic(path, arrays: dict) -> None:
    """A compressed .npz (what np.load reads) written atomically (engine.core.atomic_file;
    missing parent folders are created). Members are sorted and carry a fixed timestamp, so
    the same arrays give the same bytes; object arrays are refused (files stay pickle-free)."""
    path = Path(path)
    members = []
    for name in sorted(arrays):
        a = np.asarray(arrays[name])
        if a.dtype == object:
            raise HandStudioError(f"{path}: array {name!r} has dtype object")
        members.append((name, a))

    def write(fh):
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, a in members:
                buf = io.BytesIO()
                np.save(buf, a, allow_pickle=False)
                info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue())

    atomic_write(path, write, make_parents=True)


KIND_WORDS = {"handstudio-model": "a model file", "handstudio-fit": "a fit result",
              "handstudio-train-checkpoint": "a training checkpoint",
              "handstudio-poses": "a pose sequence"}


def npz_problem(path, exc: BaseException) -> str:
    """Why np.load(path, allow_pickle=False) could not read `path` as an .npz archive, in
    words (NumPy's own message for a file that is not NumPy data advises loading pickles)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(6)
    except OSError as e:
        return e.strerror or str(e)
    if not head:
        return "the file is empty"
    if head == b"\x93NUMPY":
        return "a single NumPy array (.npy), not an .npz archive"
    if head[:2] != b"PK":
        return "not a NumPy .npz archive"
    if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
        return "it holds object arrays (pickled Python objects), which HandStudio never loads"
    return str(exc) or type(exc).__name__


def kind_problem(data: dict, want: str) -> str | None:
    """None if data["kind"] is `want`, else what the file is instead, in words."""
    kind = str(data.get("kind", ""))
    if kind == want:
        return None
    if not kind:
        return f"not {KIND_WORDS[want]} (no kind tag)"
    if kind in KIND_WORDS:
        return f"is {KIND_WORDS[kind]}, not {KIND_WORDS[want]}"
    return f"not {KIND_WORDS[want]} (kind {kind!r})"


def open_npz(path, limits: "guard.Limits", what: str, missing: str = "no such file"):
    """guard.NpzArchive(path, limits) with the messages of npz_problem: what the file is
    when it is not an archive (empty, a lone .npy, text)."""
    try:
        return guard.NpzArchive(path, limits, what)
    except HandStudioError as exc:
        text = str(exc)
        if "no such file" in text:
            raise HandStudioError(f"{path}: {missing}") from None
        if f"not a readable {what}" in text:
            try:
                fh, _ = guard.open_regular(path)
                with fh:
                    head = fh.read(6)
            except HandStudioError:
                raise exc from None
            problem = guard.npz_bytes_problem(head) or text.split(": ", 1)[-1]
            raise HandStudioError(f"{path}: not a readable {what} ({problem})") from None
        raise


def check_kind(z, want: str, where) -> int:
    """Check an open archive's kind tag is `want` (raising HandStudioError with what the
    file is instead) and return its integer format_version (-1 if absent)."""
    kind = z.string("kind", 4096, "kind tag") if "kind" in z else ""
    problem = kind_problem({"kind": kind}, want)
    if problem is not None:
        if not kind and z.pickled_members():
            problem = "it holds object arrays (pickled Python objects), which HandStudio never loads"
        elif kind == "handstudio-fit" and want == "handstudio-model":
            problem += "; `handstudio export RESULT --format model --out MODEL.npz` writes its model"
        raise HandStudioError(f"{where}: {problem}")
    version = -1
    if "format_version" in z:
        v = z.scalar("format_version", "format_version")
        if not isinstance(v, int) or isinstance(v, bool):
            raise HandStudioError(f"{where}: format_version must be an integer, got {v!r}")
        version = v
    return version


def kind_tag(path) -> str | None:
    """The kind tag of a HandStudio .npz ("handstudio-model", "handstudio-fit", ...; "" for
    an archive without one, e.g. a point cloud), or None when `path` is no readable zip
    archive. Reads the tag alone, through guard (a FIFO or device is never opened for
    reading); never raises (the format table's detection)."""
    try:
        if not guard.is_zip(path):
            return None
        with guard.NpzArchive(path, guard.Limits(guard.PROJECT_LIMITS.max_file, 1 << 20,
                                                 1 << 40, 1 << 42), "HandStudio file",
                              strict_names=False) as z:
            return z.string("kind", 4096, "kind tag") if "kind" in z else ""
    except HandStudioError:
        return None
