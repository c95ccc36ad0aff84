"""The csm table file: its layout, writing, reading, checksum and validation, apart from evaluation.

A table file uses the safetensors layout, so any safetensors reader can open it:

- bytes ``0..8``: ``N``, the header length, unsigned 64-bit little-endian;
- bytes ``8..8+N``: a UTF-8 JSON header, padded with spaces to a multiple of 8 bytes;
- then the data buffer: every tensor, raw little-endian, back to back, at the offsets the header gives
  (relative to the start of the buffer).

The JSON header maps each tensor name to ``{"dtype", "shape", "data_offsets": [begin, end]}``, and
``__metadata__["csm"]`` holds the csm metadata as a JSON string (safetensors metadata values are strings).
The metadata's ``checksum`` is ``"sha256:" + hex(sha256(C))``, where ``C`` is the canonical JSON of the
metadata without ``checksum``, then the canonical JSON of the tensor index, then the data buffer. Canonical
JSON is ``json.dumps(obj, sort_keys=True, separators=(",", ":"))``.

:func:`read_table` checks a file against everything the evaluators rely on and gives its metadata, term
groups and stored plan; ``table.py`` evaluates them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ._rigid import kinematic_width
from ._validate import PLAN_TENSOR, check_robot_name, loads_strict, validate_header
from .errors import TableChecksumError, TableFormatError, TableVersionError
from .interpolation import Axis

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "JOINT_TYPES",
    "KINEMATICS",
    "MAX_SAMPLE",
    "PLAN_TENSOR",
    "QUANTITIES",
    "READABLE_VERSIONS",
    "Joint",
    "TableFile",
    "TermGroup",
    "check_robot_name",
    "packed_size",
    "read_table",
    "term_groups",
    "write_table",
]

FORMAT = "csm-table"
FORMAT_VERSION = 5
#: Versions this reader opens: 1 (no gravity basis, no payload terms), 2 (no compiled plan), 3 (payload terms
#: per unit inertial parameter, which this reader no longer combines), 4 (kinematic terms for payloads) and 5
#: (the header's ``representation``: ``stored``, or ``lagrangian``, with no C terms, the velocity terms then
#: coming from J's coefficients).
READABLE_VERSIONS = (1, 2, 3, 4, 5)
QUANTITIES = ("G", "J", "C")
#: The kinematic terms of a table with a payload link: the Jacobian and orientation of the payload joint's
#: frame (see ``client/_rigid.py``).
KINEMATICS = "K"
JOINT_TYPES = ("revolute", "continuous", "prismatic")
_DTYPES = {"F64": np.dtype("<f8"), "F32": np.dtype("<f4"), "U8": np.dtype("u1")}
_MAX_HEADER = 100 * 1024 * 1024
# Combinations of payload and gravity kept per table.
#: Largest sample magnitude a table may hold: far above any torque [N m] or inertia [kg m^2] of a robot, and
#: far enough below float64's limit that evaluating the table never overflows.
MAX_SAMPLE = 1e100


def packed_size(quantity: str, n: int) -> int:
    """Number of stored values of one quantity for ``n`` joints.

    ``G`` has ``n``; ``J`` is the upper triangle of the mass matrix, row-major (``numpy.triu_indices``);
    ``C`` is, for each joint ``i`` in turn, the upper triangle of the symmetric matrix ``C_i``; ``K`` is the
    Jacobian (6, n) of the payload joint's frame, row-major, then its orientation in the base (3, 3).
    """
    tri = n * (n + 1) // 2
    return {"G": n, "J": tri, "C": n * tri, "K": kinematic_width(n)}[quantity]


@dataclass(frozen=True)
class Joint:
    """A joint of the table's model, in table order.

    Attributes:
        name: joint name from the URDF.
        type: ``revolute``, ``continuous`` or ``prismatic``.
        lower: lower position limit [rad or m].
        upper: upper position limit [rad or m].
        effort: effort limit [N m or N].
        velocity: velocity limit [rad/s or m/s].
    """

    name: str
    type: str
    lower: float
    upper: float
    effort: float
    velocity: float

    def __post_init__(self) -> None:
        if self.type not in JOINT_TYPES:
            raise ValueError(f"joint {self.name!r} type {self.type!r} not one of {JOINT_TYPES}")


@dataclass(frozen=True)
class TermGroup:
    """Entries of one quantity sampled on the same axes.

    Attributes:
        quantity: ``G``, ``J``, ``C`` or ``K`` (kinematic terms).
        entries: indices into the quantity's packed vector (see :func:`packed_size`).
        axes: grid axes, in the order of the leading dimensions of ``values``.
        tensor: name of the tensor in the file.
        values: samples, shape ``(*points, len(entries))``; read-only.
        factor: ``(payload parameter, gravity axis)``, each ``None`` or an index: a unit term, which counts
            with the weight of that parameter of the payload and that component of the gravity vector;
            ``(None, None)`` for the robot's own terms.
        coefficients: the group's coefficient form as the table file's plan stores it, or ``None`` (computed
            from ``values`` when the table opens).
    """

    quantity: str
    entries: np.ndarray
    axes: tuple[Axis, ...]
    tensor: str
    values: np.ndarray
    factor: tuple[int | None, int | None] = (None, None)
    coefficients: Any = field(default=None, compare=False, repr=False)

    def to_json(self) -> dict:
        """The group as stored in a table header."""
        doc = {
            "quantity": self.quantity,
            "entries": [int(i) for i in self.entries],
            "axes": [a.to_json() for a in self.axes],
            "tensor": self.tensor,
        }
        p, k = self.factor
        if p is not None or k is not None:
            doc["factor"] = {
                **({"payload": p} if p is not None else {}),
                **({"gravity": k} if k is not None else {}),
            }
        return doc


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def _digest(meta: dict, index: dict, chunks) -> str:
    h = hashlib.sha256()
    h.update(_canonical({k: v for k, v in meta.items() if k != "checksum"}))
    h.update(_canonical(index))
    for c in chunks:
        h.update(c)
    return "sha256:" + h.hexdigest()


def write_table(path: str | os.PathLike, meta: dict, tensors: dict[str, np.ndarray]) -> str:
    """Write a table file atomically: to a temporary file beside ``path``, then renamed into place.

    Args:
        path: destination file.
        meta: csm metadata; ``checksum`` is filled in here.
        tensors: name -> array; float64 or float32, written little-endian in name order.

    Returns:
        The table checksum, ``sha256:<hex>``.
    """
    path = Path(path)
    index: dict[str, dict] = {}
    arrays = []
    offset = 0
    for name in sorted(tensors, key=lambda k: (k != PLAN_TENSOR, k)):  # the plan starts the data buffer
        a = np.ascontiguousarray(tensors[name])
        code = {np.dtype("float64"): "F64", np.dtype("float32"): "F32", np.dtype("uint8"): "U8"}.get(a.dtype)
        if code is None or (code == "U8") != (name == PLAN_TENSOR):
            raise TableFormatError(
                f"tensor {name!r} dtype {a.dtype} not one of float64, float32 (uint8 for {PLAN_TENSOR!r})"
            )
        a = a.astype(_DTYPES[code], copy=False)
        index[name] = {"dtype": code, "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
        arrays.append(a)
    meta = dict(meta)
    meta["checksum"] = _digest(meta, index, (memoryview(a).cast("B") for a in arrays))
    header = dict(index)
    header["__metadata__"] = {"csm": json.dumps(meta, sort_keys=True)}
    raw = json.dumps(header, sort_keys=True).encode()
    raw += b" " * (-(len(raw) + 8) % 8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(struct.pack("<Q", len(raw)))
            f.write(raw)
            for a in arrays:
                f.write(memoryview(a).cast("B"))
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; tables are shared read-only files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return meta["checksum"]


def _read_header(path: Path, raw: bytes | None = None) -> tuple[int, dict]:
    try:
        if raw is None:
            size = path.stat().st_size
            with path.open("rb") as f:
                head = f.read(8)
                if len(head) < 8:
                    raise TableFormatError(f"{path}: {size} bytes, too short for a table header")
                (n,) = struct.unpack("<Q", head)
                if n > min(size - 8, _MAX_HEADER):
                    raise TableFormatError(f"{path}: header length {n} exceeds the file ({size} bytes)")
                text = f.read(n)
        else:
            size = len(raw)
            if size < 8:
                raise TableFormatError(f"{path}: {size} bytes, too short for a table header")
            (n,) = struct.unpack("<Q", raw[:8])
            if n > min(size - 8, _MAX_HEADER):
                raise TableFormatError(f"{path}: header length {n} exceeds the file ({size} bytes)")
            text = raw[8 : 8 + n]
    except OSError as e:
        raise TableFormatError(f"{path}: cannot read table: {e.strerror or e}") from e
    try:
        header = loads_strict(text)
        if not isinstance(header, dict) or not isinstance(header.get("__metadata__"), dict):
            raise ValueError("no __metadata__ object")
        meta = loads_strict(header.pop("__metadata__")["csm"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise TableFormatError(f"{path}: not a csm table (no valid csm header: {e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else meta
        raise TableFormatError(f"{path}: not a csm table (format {fmt!r}, expected {FORMAT!r})")
    version = meta.get("version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise TableVersionError(
            f"{path}: table format version {version!r} unsupported; this reader reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    if not isinstance(meta.get("checksum"), str):
        raise TableFormatError(f"{path}: checksum = {meta.get('checksum')!r}, expected 'sha256:<hex>'")
    return 8 + n, {"index": header, "meta": meta, "size": size}


class TableFile(NamedTuple):
    """A table file, checked: what :func:`read_table` gives.

    Attributes:
        path: the file.
        meta: the csm metadata (the header's ``__metadata__["csm"]``), checksum included.
        groups: the sampled term groups, in header order; their ``values`` are read-only.
        plan: the stored plan tensor's bytes (``kernel/csm_plan.h``), or ``None`` (format versions 1 and 2).
        nbytes: the file's size [bytes].
    """

    path: Path
    meta: dict
    groups: tuple[TermGroup, ...]
    plan: np.ndarray | None
    nbytes: int


def read_table(path: str | os.PathLike, *, verify_checksum: bool = True, mmap: bool = False) -> TableFile:
    """Read a table file and check it: header, layout, checksum and samples.

    The header is checked field by field against everything the evaluators rely on (types, ranges,
    entries, axes, shapes, offsets, drives, joints, the robot name), and every sample must be finite. With
    ``verify_checksum`` the checksum is recomputed over the whole file. The stored plan is returned as bytes;
    ``open_table`` validates it against the samples.

    Args:
        path: the table file.
        verify_checksum: recompute and compare the checksum.
        mmap: memory-map the samples rather than reading the file into private memory.

    Returns:
        The checked :class:`TableFile`.

    Raises:
        TableFormatError: not a csm table, or a header field is invalid or disagrees with the file; the
            message names the field.
        TableVersionError: unsupported format version.
        TableChecksumError: contents do not match the checksum.
    """
    path = Path(path)
    raw = None
    if not mmap:
        try:
            raw = path.read_bytes()
        except OSError as e:
            raise TableFormatError(f"{path}: cannot read table: {e.strerror or e}") from e
    start, h = _read_header(path, raw)
    index, meta, size = h["index"], h["meta"], h["size"]
    validate_header(str(path), meta, index, size - start)
    spans = sorted((tuple(v["data_offsets"]), k) for k, v in index.items())
    end = 0
    for (b, e), name in spans:
        if b != end or e < b:
            raise TableFormatError(
                f"{path}: tensor {name!r} offsets [{b}, {e}] leave a gap or overlap at {end}"
            )
        end = e
    if start + end != size:
        raise TableFormatError(
            f"{path}: file is {size} bytes but the header describes {start + end} (truncated or padded)"
        )
    if raw is not None:
        buf = np.frombuffer(raw, dtype=np.uint8)
    else:
        try:
            buf = np.memmap(path, dtype=np.uint8, mode="r") if size > start else np.zeros(0, np.uint8)
        except OSError as e:
            raise TableFormatError(f"{path}: cannot map table: {e.strerror or e}") from e
        if len(buf) != size:
            raise TableFormatError(f"{path}: file changed size while opening ({size} -> {len(buf)} bytes)")
    arrays = {}
    for name, v in index.items():
        dt = _DTYPES[v["dtype"]]
        b, e = v["data_offsets"]
        shape = tuple(v["shape"])
        if math.prod(shape) * dt.itemsize != e - b:
            raise TableFormatError(f"{path}: tensor {name!r} shape {list(shape)} does not fill [{b}, {e}]")
        a = buf[start + b : start + e].view(dt).reshape(shape)
        if (start + b) % dt.itemsize:
            a = a.copy()  # never read a float misaligned
            a.flags.writeable = False
        arrays[name] = a
    if verify_checksum:
        step = 1 << 24
        got = _digest(meta, index, (buf[i : i + step] for i in range(start, size, step)))
        if got != meta.get("checksum"):
            raise TableChecksumError(f"{path}: checksum {got} does not match header {meta.get('checksum')}")
    plan = arrays.pop(PLAN_TENSOR, None)
    for name, a in arrays.items():
        bad = ~(np.abs(a) <= np.float64(MAX_SAMPLE))  # NaN too; float64, so that float32 tables compare
        if bad.any():
            at = np.unravel_index(int(np.flatnonzero(bad)[0]), a.shape)
            raise TableFormatError(
                f"{path}: tensor {name!r} sample {list(map(int, at))} is {a[at]}, expected a finite number "
                f"of magnitude at most {MAX_SAMPLE:g}"
            )
    return TableFile(path, meta, term_groups(path, meta, arrays), plan, size)


def term_groups(path: Path, meta: dict, arrays: dict[str, np.ndarray]) -> tuple[TermGroup, ...]:
    """The term groups a header describes, over their sample arrays, each checked against its tensor."""
    n = len(meta["joints"])
    groups = []
    for g in meta["terms"]:
        axes = tuple(Axis.from_json(a) for a in g["axes"])
        entries = np.asarray(g["entries"], dtype=np.int64)
        values = arrays[g["tensor"]]
        expect = (*(a.points for a in axes), len(entries))
        if values.shape != expect:
            raise TableFormatError(f"{path}: tensor {g['tensor']!r} shape {values.shape}, expected {expect}")
        if g["quantity"] not in (*QUANTITIES, KINEMATICS) or np.any(entries >= packed_size(g["quantity"], n)):
            raise TableFormatError(f"{path}: term group {g['tensor']!r} has bad quantity or entries")
        if any(not 0 <= a.joint < n for a in axes):
            raise TableFormatError(
                f"{path}: term group {g['tensor']!r} has an axis outside joints 0..{n - 1}"
            )
        factor = g.get("factor") or {}
        groups.append(
            TermGroup(
                g["quantity"],
                entries,
                axes,
                g["tensor"],
                values,
                (factor.get("payload"), factor.get("gravity")),
            )
        )
    return tuple(groups)
