"""Segmented tables through the C interpreter (``client/kernel/csm_segments.c``), called by ctypes.

``pack(table)`` turns a ``client._segments.Segmented`` into the flat arrays ``csm_segments.h`` describes
(one axis per joint, per segment the mass, tip and coupling blocks as ``source``/``sign`` and coefficient
groups in ``client._compiled``'s form). ``Interpreter(packed)`` compiles ``csm_segments.c`` with a small
timing loop into a shared library on the fly (``gcc -O2 -std=c99``, cached by source and flags), builds the
C structs, validates them with ``csm_seg_validate`` and evaluates rigid torques with
``csm_seg_rigid_torque`` / ``csm_seg_rigid_torque_batch``; ``time_ns`` and ``batch_ns`` time the
interpreter in C in thread CPU time. This is not the extension: the table format does not hold segmented
tables yet.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from csm.client.errors import InputError, TableFormatError

KERNEL = Path(__file__).resolve().parents[1] / "client" / "kernel"
FLAGS = ("-O2", "-std=c99", "-Wall", "-Wextra", "-Werror")

_TIMING = r"""
#define _POSIX_C_SOURCE 199309L
#include <time.h>
#include "csm_segments.h"

static double now_ns(void) {
  struct timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return t.tv_sec * 1e9 + t.tv_nsec;
}

/* thread CPU ns of one csm_seg_rigid_torque call, over reps calls (q[0] nudged so no call is hoisted) */
double csm_seg_bench_one(const csm_seg_table *t, long reps, const double *q, const double *qd,
                         const double *qdd, const double *g, double *tau) {
  double qq[CSM_SEG_MAX_JOINTS];
  volatile double sink = 0;
  for (int j = 0; j < t->n; j++) qq[j] = q[j];
  const double t0 = now_ns();
  for (long i = 0; i < reps; i++) {
    qq[0] = q[0] + 1e-13 * (double)(i & 1);
    csm_seg_rigid_torque(t, qq, qd, qdd, g, tau, 0);
    sink += tau[0];
  }
  (void)sink;
  return (now_ns() - t0) / (double)reps;
}

/* thread CPU ns per state of csm_seg_rigid_torque_batch over count states, reps times */
double csm_seg_bench_batch(const csm_seg_table *t, long count, long reps, const double *q, const double *qd,
                           const double *qdd, const double *g, double *tau) {
  const double t0 = now_ns();
  for (long r = 0; r < reps; r++) csm_seg_rigid_torque_batch(t, count, q, qd, qdd, g, tau, 0, 0);
  return (now_ns() - t0) / (double)(reps * count);
}
"""

ERRORS = {
    0: "OK",
    1: "ENULL",
    2: "ECOUNT",
    3: "ECOVER",
    4: "EAXIS",
    5: "EWIDTH",
    6: "ESOURCE",
    7: "EGROUP",
    8: "EJOINT",
    9: "EENTRY",
    10: "EDIGIT",
    11: "ECOLPTR",
    12: "EROWIDX",
    13: "ENONFINITE",
    14: "ESTATE",
}
_BLOCKS = ("mass", "tip", "coupling")


class SegmentTableError(TableFormatError):
    """``csm_seg_validate`` refused the packed arrays; ``code`` is its name (``"EROWIDX"``, ...)."""

    def __init__(self, message: str, code: str, where: tuple[int, int, int, int]):
        super().__init__(message)
        self.code = code
        self.where = where


# ---- packed arrays ----


@dataclass
class Group:
    joints: np.ndarray
    entries: np.ndarray
    digits: np.ndarray  # (n_rows, d)
    colptr: np.ndarray
    rowidx: np.ndarray
    vals: np.ndarray
    n_rows: int


@dataclass
class Block:
    width: int
    stored: int
    source: np.ndarray
    sign: np.ndarray
    groups: list = field(default_factory=list)


@dataclass
class Seg:
    first: int
    m: int
    mass: Block
    tip: Block
    coupling: Block


@dataclass
class Packed:
    """A segmented table as ``csm_segments.h``'s flat arrays (numpy, int32 and float64); edit freely, then
    give it to :class:`Interpreter`, which validates it."""

    n: int
    axis_kind: np.ndarray
    axis_points: np.ndarray
    axis_lower: np.ndarray
    axis_scale: np.ndarray
    segments: list
    base_rotation: np.ndarray
    gravity: np.ndarray


def _i32(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int32)


def _empty() -> Block:
    return Block(0, 0, _i32([]), _i32([]))


def _block(blk) -> Block:
    if blk is None:
        return _empty()
    groups = []
    for entries, axes, coef in blk.groups:
        digits = np.asarray(coef.digits, dtype=np.int32).reshape(len(coef.digits), len(axes))
        groups.append(
            Group(
                _i32([a.joint for a in axes]),
                _i32(entries),
                _i32(digits),
                _i32(coef.colptr),
                _i32(coef.rowidx),
                np.ascontiguousarray(coef.vals, dtype=np.float64),
                len(digits),
            )
        )
    return Block(int(blk.width), int(blk.stored), _i32(blk.source), _i32(blk.sign), groups)


def pack(table) -> Packed:
    """The flat arrays of the segmented tables ``table`` (``client._segments.Segmented``).

    Raises:
        InputError: stored velocity terms (the interpreter derives them from the mass matrix), or two groups
            that disagree on a joint's axis.
    """
    if table.velocity_terms != "derived":
        raise InputError(
            f"velocity terms {table.velocity_terms!r}: the C interpreter derives them from the mass matrix "
            "(build with 'derived')"
        )
    n = table.n
    kind = np.zeros(n, dtype=np.int32)
    points = np.ones(n, dtype=np.int32)
    lower = np.zeros(n)
    scale = np.ones(n)
    seen: dict[int, tuple] = {}
    for seg in table.segments:
        for blk in seg.blocks:
            for _, axes, _ in blk.groups:
                for a in axes:
                    key = (a.rule, a.points, a.lower, a.upper, a.extrapolate)
                    if seen.setdefault(a.joint, key) != key:
                        raise InputError(f"joint {a.joint}: axes {seen[a.joint]} and {key} differ")
    for j, (rule, p, lo, up, ext) in seen.items():
        points[j] = p
        if rule == "harmonic":
            kind[j] = 0
        elif rule == "polynomial":
            kind[j] = 2 if ext == "extend" else 1
            lower[j] = lo
            scale[j] = (p - 1) / (up - lo)
        else:
            raise InputError(f"joint {j}: axis rule {rule!r}; the interpreter knows harmonic and polynomial")
    segs = [
        Seg(seg.joints[0], len(seg.joints), _block(seg.mass), _block(seg.tip), _block(seg.coupling))
        for seg in table.segments
    ]
    return Packed(
        n,
        kind,
        points,
        lower,
        scale,
        segs,
        np.ascontiguousarray(table.base_rotation, dtype=np.float64).reshape(9).copy(),
        np.ascontiguousarray(table.gravity, dtype=np.float64).reshape(3).copy(),
    )


# ---- the C structs ----

_I32P = ctypes.POINTER(ctypes.c_int32)
_F64P = ctypes.POINTER(ctypes.c_double)


class _CGroup(ctypes.Structure):
    _fields_ = [
        ("d", ctypes.c_int32),
        ("n_entries", ctypes.c_int32),
        ("n_rows", ctypes.c_int32),
        ("nnz", ctypes.c_int32),
        ("joints", _I32P),
        ("entries", _I32P),
        ("digits", _I32P),
        ("colptr", _I32P),
        ("rowidx", _I32P),
        ("vals", _F64P),
    ]


class _CBlock(ctypes.Structure):
    _fields_ = [
        ("width", ctypes.c_int32),
        ("stored", ctypes.c_int32),
        ("n_groups", ctypes.c_int32),
        ("source", _I32P),
        ("sign", _I32P),
        ("groups", ctypes.POINTER(_CGroup)),
    ]


class _CSegment(ctypes.Structure):
    _fields_ = [
        ("first", ctypes.c_int32),
        ("m", ctypes.c_int32),
        ("mass", _CBlock),
        ("tip", _CBlock),
        ("coupling", _CBlock),
    ]


class _CTable(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_int32),
        ("n_segments", ctypes.c_int32),
        ("axis_kind", _I32P),
        ("axis_points", _I32P),
        ("axis_lower", _F64P),
        ("axis_scale", _F64P),
        ("segments", ctypes.POINTER(_CSegment)),
        ("base_rotation", ctypes.c_double * 9),
        ("gravity", ctypes.c_double * 3),
    ]


class _CWhere(ctypes.Structure):
    _fields_ = [(k, ctypes.c_int32) for k in ("segment", "block", "group", "index")]


def _ptr(a: np.ndarray, kind):
    return a.ctypes.data_as(kind)


_PRIVATE: list[Path] = []


def _private_dir() -> Path:
    """A directory of this process's own (0700, made by ``mkdtemp``), the same for every call."""
    if not _PRIVATE:
        _PRIVATE.append(Path(tempfile.mkdtemp(prefix="csm-segments-interp-")))
    return _PRIVATE[0]


def library(work: Path | None = None, flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """``csm_segments.c`` and the timing loop compiled into a shared library (cached by source and flags in
    ``work``, a temporary directory by default) and loaded; ``CSM_SEGMENTS_CFLAGS`` in the environment adds
    flags (e.g. ``-fsanitize=address,undefined``, the process started with the sanitizer runtime
    preloaded)."""
    flags = (*flags, *os.environ.get("CSM_SEGMENTS_CFLAGS", "").split())
    src = (KERNEL / "csm_segments.c").read_text() + (KERNEL / "csm_segments.h").read_text() + _TIMING
    all_flags = (*FLAGS, *flags)
    key = hashlib.sha256((src + " ".join(all_flags)).encode()).hexdigest()[:16]
    # No shared default directory: a library another user left at a predictable name in /tmp would be loaded.
    work = Path(work) if work is not None else _private_dir()
    work.mkdir(parents=True, exist_ok=True)
    so = work / f"csm_segments_{key}.so"
    if not so.exists():
        timing = work / f"csm_segments_timing_{key}.c"
        timing.write_text(_TIMING)
        tmp = so.with_suffix(f".{id(so)}.tmp.so")
        cmd = ["gcc", *all_flags, "-fPIC", "-shared", f"-I{KERNEL}", "-o", str(tmp)]
        cmd += [str(KERNEL / "csm_segments.c"), str(timing), "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr}")
        tmp.replace(so)
    lib = ctypes.CDLL(str(so))
    tp = ctypes.POINTER(_CTable)
    lib.csm_seg_validate.argtypes = [tp, ctypes.POINTER(_CWhere)]
    lib.csm_seg_validate.restype = ctypes.c_int
    lib.csm_seg_strerror.argtypes = [ctypes.c_int]
    lib.csm_seg_strerror.restype = ctypes.c_char_p
    vec = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
    lib.csm_seg_rigid_torque.argtypes = [tp, vec, vec, vec, vec, vec, ctypes.POINTER(ctypes.c_int32)]
    lib.csm_seg_rigid_torque.restype = ctypes.c_int
    lib.csm_seg_rigid_torque_batch.argtypes = [tp, ctypes.c_int64, vec, vec, vec, vec, vec]
    lib.csm_seg_rigid_torque_batch.argtypes += [ctypes.POINTER(ctypes.c_int64), _I32P]
    lib.csm_seg_rigid_torque_batch.restype = ctypes.c_int
    lib.csm_seg_bench_one.argtypes = [tp, ctypes.c_long, vec, vec, vec, vec, vec]
    lib.csm_seg_bench_one.restype = ctypes.c_double
    lib.csm_seg_bench_batch.argtypes = [tp, ctypes.c_long, ctypes.c_long, vec, vec, vec, vec, vec]
    lib.csm_seg_bench_batch.restype = ctypes.c_double
    return lib


def available() -> bool:
    """Whether ``gcc`` is on the path."""
    return shutil.which("gcc") is not None


class Interpreter:
    """A packed segmented table handed to the C interpreter, validated.

    Raises:
        SegmentTableError: ``csm_seg_validate`` refused the arrays (its code and where, in the message).
    """

    def __init__(self, packed: Packed, lib: ctypes.CDLL | None = None):
        self.lib = lib if lib is not None else library()
        self.n = packed.n
        self._keep = [packed]  # the arrays the structs point into

        def block(b: Block) -> _CBlock:
            groups = (_CGroup * max(1, len(b.groups)))()
            for i, g in enumerate(b.groups):
                for a in (g.joints, g.entries, g.digits, g.colptr, g.rowidx, g.vals):
                    self._keep.append(a)
                groups[i] = _CGroup(
                    len(g.joints),
                    len(g.entries),
                    g.n_rows,
                    len(g.vals),
                    _ptr(g.joints, _I32P),
                    _ptr(g.entries, _I32P),
                    _ptr(g.digits, _I32P),
                    _ptr(g.colptr, _I32P),
                    _ptr(g.rowidx, _I32P),
                    _ptr(g.vals, _F64P),
                )
            self._keep.append(groups)
            return _CBlock(
                b.width,
                b.stored,
                len(b.groups),
                _ptr(b.source, _I32P),
                _ptr(b.sign, _I32P),
                ctypes.cast(groups, ctypes.POINTER(_CGroup)),
            )

        segs = (_CSegment * len(packed.segments))()
        for i, s in enumerate(packed.segments):
            segs[i] = _CSegment(s.first, s.m, block(s.mass), block(s.tip), block(s.coupling))
        self._keep.append(segs)
        t = _CTable()
        t.n, t.n_segments = packed.n, len(packed.segments)
        t.axis_kind = _ptr(packed.axis_kind, _I32P)
        t.axis_points = _ptr(packed.axis_points, _I32P)
        t.axis_lower = _ptr(packed.axis_lower, _F64P)
        t.axis_scale = _ptr(packed.axis_scale, _F64P)
        t.segments = ctypes.cast(segs, ctypes.POINTER(_CSegment))
        t.base_rotation[:] = [float(x) for x in packed.base_rotation]
        t.gravity[:] = [float(x) for x in packed.gravity]
        self._table = t
        where = _CWhere()
        code = self.lib.csm_seg_validate(ctypes.byref(t), ctypes.byref(where))
        if code:
            at = (where.segment, where.block, where.group, where.index)
            blk = _BLOCKS[where.block] if 0 <= where.block < 3 else "-"
            raise SegmentTableError(
                f"segmented table refused ({ERRORS.get(code, code)}: "
                f"{self.lib.csm_seg_strerror(code).decode()}) at segment {where.segment}, block {blk}, "
                f"group {where.group}, index {where.index}",
                ERRORS.get(code, str(code)),
                at,
            )

    def _args(self, q, qd, qdd, gravity, batch: bool):
        out = []
        for name, a in (("q", q), ("qd", qd), ("qdd", qdd)):
            a = np.ascontiguousarray(a, dtype=np.float64)
            if a.shape[-1:] != (self.n,) or a.ndim != (2 if batch else 1):
                raise InputError(f"{name} has shape {a.shape}; expected ({'B, ' if batch else ''}{self.n})")
            out.append(a)
        g = np.ascontiguousarray(
            self._table.gravity[:] if gravity is None else gravity, dtype=np.float64
        ).reshape(-1)
        if g.shape != (3,):
            raise InputError(f"gravity {gravity!r} is not a 3-vector")
        return [*out, g]

    def torque(self, q, qd, qdd, gravity=None) -> np.ndarray:
        """Rigid joint torques ``(n,)`` of one state, or ``(B, n)`` of states ``(B, n)`` [N m or N]."""
        batch = np.ndim(q) == 2
        q, qd, qdd, g = self._args(q, qd, qdd, gravity, batch)
        tau = np.zeros(q.shape)
        bad = ctypes.c_int32(-1)
        if batch:
            state = ctypes.c_int64(-1)
            code = self.lib.csm_seg_rigid_torque_batch(
                ctypes.byref(self._table), len(q), q, qd, qdd, g, tau, ctypes.byref(state), ctypes.byref(bad)
            )
        else:
            state = None
            t = ctypes.byref(self._table)
            code = self.lib.csm_seg_rigid_torque(t, q, qd, qdd, g, tau, ctypes.byref(bad))
        if code:
            k = bad.value
            name = ("q", "qd", "qdd", "gravity")[min(k // self.n, 3)] if k >= 0 else "?"
            i = k - 3 * self.n if name == "gravity" else k % self.n
            where = f" of state {state.value}" if state is not None else ""
            raise InputError(f"{name}[{i}]{where} is not finite ({ERRORS.get(code, code)})")
        return tau

    def time_ns(self, q, qd, qdd, gravity=None, reps: int = 20000) -> float:
        """Thread CPU time of one ``csm_seg_rigid_torque`` call, over ``reps`` calls timed in C [ns]."""
        q, qd, qdd, g = self._args(q, qd, qdd, gravity, False)
        tau = np.zeros(self.n)
        return float(self.lib.csm_seg_bench_one(ctypes.byref(self._table), reps, q, qd, qdd, g, tau))

    def batch_ns(self, q, qd, qdd, gravity=None, reps: int = 20) -> float:
        """Thread CPU time per state of ``csm_seg_rigid_torque_batch`` over the states ``(B, n)``, timed in C
        [ns]."""
        q, qd, qdd, g = self._args(q, qd, qdd, gravity, True)
        tau = np.zeros(q.shape)
        t = ctypes.byref(self._table)
        return float(self.lib.csm_seg_bench_batch(t, len(q), reps, q, qd, qdd, g, tau))
