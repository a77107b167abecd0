"""What every public-dataset reader returns: an annotated depth sequence, a FrameSequence
(engine.formats.sequence) like a recording, plus its joint annotations.

Joints are metres in the camera frame (OpenCV axes: x right, y down, z forward), whatever
the dataset's own convention; `joints21(i)` gives them in the 21-point layout of
engine.model.joint_layout (NaN rows for points the dataset does not annotate).
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from PIL import Image

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import depth_counts_to_metres
from handstudio.engine.formats.depth_image import read_png16
from handstudio.engine.formats.sequence import FrameSequence, select_indices
from handstudio.engine.model.joint_layout import JOINT_NAMES, N_JOINTS

MAX_TEXT_BYTES = 4 << 30            # an annotation text file larger than this is refused
                                    # (BigHand's training annotation is about 0.7 GB)
MAX_MAT_BYTES = 2 << 30             # joint_data.mat


def layout_from_names(names, mapping: dict) -> tuple:
    """(21,) index into `names` for each layout joint ({layout name: dataset name}), -1 if
    unmapped."""
    idx = {n: i for i, n in enumerate(names)}
    return tuple(idx[mapping[j]] if j in mapping else -1 for j in JOINT_NAMES)


@dataclass(frozen=True, eq=False)
class AnnotatedSequence(FrameSequence):
    """A dataset's depth sequence.

    path        : the sequence's folder
    name        : its name (e.g. "P3/TIP", "depth_1", a sequence folder)
    subject     : the subject it belongs to ("" if the dataset does not say)
    format      : "nyu", "icvl", "msra", "bighand"
    camera      : the dataset's Camera
    files       : (F,) depth files, in order
    joint_names : the dataset's own joint names
    layout      : (21,) index into joint_names per layout joint, -1 = not annotated
    decode      : callable(path, camera) -> (H, W) depth counts (the format's encoding)
    """

    path: Path
    name: str
    subject: str
    format: str
    camera: Camera
    files: tuple
    joint_names: tuple
    layout: tuple
    decode: object = field(repr=False)
    joints_m: np.ndarray | None = field(default=None, repr=False)   # (F, J, 3) metres
    frame_rate: float = 30.0
    side: str = "right"
    group: str | None = None
    kind: str = "depth"
    meta: dict = field(default_factory=dict, repr=False)
    frame_times: np.ndarray | None = field(default=None, repr=False)   # None: i / frame_rate

    def __post_init__(self):
        if self.joints_m is not None:
            j = np.asarray(self.joints_m, dtype=np.float64)
            if j.shape != (len(self.files), len(self.joint_names), 3):
                raise HandStudioError(f"{self.path}: joints {j.shape} do not match "
                                      f"{len(self.files)} frames x {len(self.joint_names)} joints")
            j.setflags(write=False)
            object.__setattr__(self, "joints_m", j)
        if len(self.layout) != N_JOINTS:
            raise HandStudioError(f"{self.format}: a layout needs {N_JOINTS} entries")

    @property
    def timestamps(self) -> np.ndarray:
        """(F,) seconds: frame i at i / frame_rate as read (a subset keeps its frames')."""
        if self.frame_times is not None:
            return np.asarray(self.frame_times, float)
        return np.arange(len(self.files)) / float(self.frame_rate)

    def __len__(self) -> int:
        return len(self.files)

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of frame i."""
        f = self.files[i]
        return depth_counts_to_metres(self.decode(f, self.camera), self.camera.depth_unit_m, where=str(f))

    def frame_ref(self, i: int) -> str:
        return str(self.files[i])

    def joints(self, i: int) -> np.ndarray:
        """(J, 3) metres: frame i's annotation in the dataset's own joints."""
        if self.joints_m is None:
            raise HandStudioError(f"{self.path}: has no joint annotations")
        return self.joints_m[i]

    def joints21(self, i: int) -> np.ndarray:
        """(21, 3) metres in the common layout; NaN rows where the dataset has no such joint."""
        out = np.full((N_JOINTS, 3), np.nan)
        j = self.joints(i)
        for k, src in enumerate(self.layout):
            if src >= 0:
                out[k] = j[src]
        return out

    def _take(self, idx) -> "AnnotatedSequence":
        return replace(self, files=tuple(self.files[int(k)] for k in idx),
                       joints_m=None if self.joints_m is None else self.joints_m[idx],
                       frame_times=self.timestamps[idx])


def check_file(path: Path, limit: int, what: str) -> int:
    """The size of a regular file (engine.core.guard: HandStudioError naming it if it is
    missing, a folder, FIFO, device or socket, empty or over `limit` bytes)."""
    path = Path(path)
    size = guard.regular_file(path, what).st_size
    if size == 0:
        raise HandStudioError(f"{path}: file is empty")
    if size > limit:
        raise HandStudioError(f"{path}: {what} is {size} bytes, more than the {limit} this reader takes")
    return size


def read_text(path: Path, what: str) -> str:
    """A small text file (joint.txt) whole."""
    return "".join(text_lines(path, what))


def text_lines(path: Path, what: str):
    """The lines of an annotation text file, read as they come (a large file is never held
    whole); HandStudioError naming the file if it is not readable UTF-8 text."""

    check_file(path, MAX_TEXT_BYTES, what)
    raw, _ = guard.open_regular(path, what, MAX_TEXT_BYTES)
    try:
        with io.TextIOWrapper(raw, encoding="utf-8", errors="strict") as fh, guard.memory_guard(path):
            for line in fh:
                if len(line) > 1 << 20:
                    raise HandStudioError(f"{path}: a line of more than 1 MiB: not a {what}")
                yield line
    except (OSError, UnicodeDecodeError) as e:
        raise HandStudioError(f"{path}: cannot read the {what} ({e})") from None


MAX_ANNOTATION = 1e5        # |millimetres| or |pixels| of an annotated joint (100 m): a
                            # value beyond it (1e308 from a damaged file) is no annotation


def numbers(tokens, where: str, count: int, bound: float = MAX_ANNOTATION) -> np.ndarray:
    """`count` finite floats of magnitude at most `bound` from text tokens;
    HandStudioError naming `where` otherwise."""
    if len(tokens) != count:
        raise HandStudioError(f"{where}: expected {count} numbers, got {len(tokens)}")
    try:
        a = np.array(tokens, dtype=np.float64)
    except ValueError:
        raise HandStudioError(f"{where}: not a number among the values") from None
    check_values(a, where, bound)
    return a


def check_values(a: np.ndarray, where: str, bound: float = MAX_ANNOTATION) -> None:
    """Annotation values must be finite and within +-bound (HandStudioError naming where)."""
    ok = np.isfinite(a)
    if not ok.all():
        raise HandStudioError(f"{where}: values must be finite, got {a[~ok].flat[0]:g}")
    big = np.abs(a) > bound
    if big.any():
        raise HandStudioError(f"{where}: the value {a[big].flat[0]:.6g} is no annotation "
                              f"(beyond +-{bound:g} millimetres or pixels)")


def annotation_index(path: Path, what: str, n_numbers: int) -> tuple:
    """The first pass over an annotation text file of lines `NAME v1 ... vN`: ([line
    numbers], [names]) of its non-empty lines, the numbers not parsed (only the frames asked
    for are, by annotation_numbers). Each line must have a name and `n_numbers` fields; a
    name must stay inside the dataset (no absolute path, no ".."), and name one frame only
    (a duplicated line would score its frame twice). HandStudioError naming the file and
    line otherwise."""
    lines, names, first = [], [], {}
    for k, line in enumerate(text_lines(path, what), 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 1 + n_numbers:
            raise HandStudioError(f"{path}: line {k}: expected a frame name and {n_numbers} "
                                  f"numbers, got {len(tok)} fields")
        name = plain_frame_name(tok[0])
        if tok[0].startswith("/") or ".." in name.split("/") or not name:
            raise HandStudioError(f"{path}: line {k}: {tok[0]!r} points outside the dataset")
        if name in first:
            raise HandStudioError(f"{path}: line {k}: frame {name} is annotated again (first "
                                  f"on line {first[name]}); each frame once")
        first[name] = k
        lines.append(k)
        names.append(name)
    return lines, names


def first_line_fields(path, n_fields: int) -> bool:
    """Whether `path` is a regular .txt file whose first line (read up to 64 KiB) has
    n_fields whitespace-separated fields: how the ICVL and BigHand readers recognise their
    annotation files without parsing them."""
    p = Path(path)
    if not p.is_file() or p.suffix.lower() != ".txt":
        return False
    try:
        with open(p, encoding="utf-8", errors="replace") as fh:
            line = fh.readline(1 << 16)
    except OSError:
        return False
    return len(line.split()) == n_fields


def plain_frame_name(name: str) -> str:
    """A frame name of an annotation line without empty or "." parts ("./a//b" -> "a/b")."""
    return "/".join(q for q in name.split("/") if q not in ("", "."))


def annotation_numbers(path: Path, what: str, wanted, n_numbers: int,
                       bound: float = MAX_ANNOTATION, block: int = 4096) -> tuple:
    """([names], (len(wanted), n_numbers) float64) of the lines `wanted` (ascending line
    numbers of annotation_index) in that order, read in a second pass, the numbers parsed
    in blocks, each checked finite and within +-bound (check_values; the message names the
    line)."""
    wanted = np.asarray(wanted, dtype=np.int64)
    out = np.empty((len(wanted), n_numbers))
    names = []
    if not len(wanted):
        return names, out
    want = set(wanted.tolist())
    last = int(wanted[-1])
    rows, toks, pos = [], [], 0

    def flush():
        nonlocal pos
        if not rows:
            return
        try:
            a = np.array(toks, dtype=np.float64).reshape(len(rows), n_numbers)
        except ValueError:
            for k, t in zip(rows, (toks[i * n_numbers:(i + 1) * n_numbers]
                                   for i in range(len(rows)))):
                numbers(t, f"{path}: line {k}", n_numbers, bound)
            raise HandStudioError(f"{path}: not a number among the values") from None
        with np.errstate(invalid="ignore"):
            bad = ~(np.isfinite(a) & (np.abs(a) <= bound)).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            check_values(a[i], f"{path}: line {rows[i]}", bound)
        out[pos:pos + len(rows)] = a
        pos += len(rows)
        rows.clear()
        toks.clear()

    for k, line in enumerate(text_lines(path, what), 1):
        if k in want:
            tok = line.split()
            rows.append(k)
            names.append(plain_frame_name(tok[0]))
            toks.extend(tok[1:])
            if len(rows) >= block:
                flush()
        if k >= last:
            break
    flush()
    if pos != len(wanted):
        raise HandStudioError(f"{path}: changed while it was read (lines missing)")
    return names, out


def chosen(n: int, select, where: str) -> list:
    """The indices `select` (None, a slice or a list: engine.formats.sequence.
    parse_frame_selection) picks among n frames (HandStudioError naming `where`)."""
    return select_indices(n, select, where)


def read_png(path: Path, expect_shape: tuple, modes: tuple, what: str):
    """A PNG's pixels as an array (NYU's 8-bit RGB depth), after checking (before decoding) that it is a PNG of
    `expect_shape` (H, W) in one of `modes` (Pillow mode names)."""
    check_file(path, 256 << 20, what)
    try:
        with Image.open(path) as im:
            if im.format != "PNG":
                raise HandStudioError(f"{path}: not a PNG file (format {im.format})")
            if (im.height, im.width) != tuple(expect_shape):
                raise HandStudioError(f"{path}: image is {im.width} x {im.height}, a {what} is "
                                      f"{expect_shape[1]} x {expect_shape[0]}")
            if im.mode not in modes:
                raise HandStudioError(f"{path}: PNG mode {im.mode!r} is not a {what} "
                                      f"({' or '.join(modes)})")
            im.load()
            return np.array(im)
    except HandStudioError:
        raise
    except Exception as e:  # noqa: BLE001 - Pillow raises many types on corrupt files
        raise HandStudioError(f"{path}: not a readable PNG image ({type(e).__name__}: {e})") from None


def decode_png16(path, camera: Camera) -> np.ndarray:
    """A 16-bit single-channel PNG of depth counts (ICVL, BigHand): the one 16-bit PNG
    reader, engine.formats.depth_image.read_png16, at the camera's size."""
    return read_png16(Path(path), camera.shape)
