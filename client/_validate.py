"""Structural validation of a table header: every invariant the evaluators rely on, checked at open.

A checksum proves that a file is intact, not that it is sound: anyone can recompute it. So a header is
treated as untrusted input, and each field is checked for type, range and consistency before any array or
pointer derived from it reaches the evaluators. Each failure names the field, for example
``terms[3].entries[2] = -1, expected 0 <= entry < 21 (packed size of J for 6 joints)``.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from typing import Any

from .errors import TableFormatError

__all__ = ["REPRESENTATIONS", "ROBOT_NAME", "check_robot_name", "loads_strict", "validate_header"]

#: A robot name is one Zenoh key-expression chunk of safe characters: no wildcards (``*``, ``$*``), no
#: ``/``, ``?`` or ``#``, not empty.
ROBOT_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
_QUANTITIES = ("G", "J", "C")
_JOINT_TYPES = ("revolute", "continuous", "prismatic")
_RULES = ("linear", "harmonic", "polynomial")
_EXTRAPOLATION = ("error", "clamp", "extend")
_DTYPES = ("F64", "F32")
_DRIVE_FIELDS = ("armature", "viscous", "coulomb_pos", "coulomb_neg")
#: How a table holds its velocity terms: "stored" (C_i sampled, every version), or "lagrangian" (format
#: version 5 and later: C from J's coefficients, c = Jdot qd - 1/2 grad(qd^T J qd); no C terms).
REPRESENTATIONS = ("stored", "lagrangian")
# Larger grids than these are not built by tablegen, and would not fit the memory a table may take.
MAX_POINTS = 1 << 16
MAX_JOINTS = 1024
#: The tensor that holds a table's compiled plan (format version 3).
PLAN_TENSOR = "plan"
# Axis ranges [rad or m]: no joint moves further, and none has a range narrower.
MAX_COORDINATE = 1e6
MIN_SPAN = 1e-6


def check_robot_name(name: object, what: str = "robot name") -> str:
    """Return ``name`` if it is a valid robot name, else raise ``ValueError`` saying why."""
    if not isinstance(name, str) or not ROBOT_NAME.fullmatch(name):
        raise ValueError(
            f"{what} {name!r} is not one key-expression chunk: expected 1 to 128 of A-Z a-z 0-9 _ . -, "
            "not starting with . or -"
        )
    return name


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def loads_strict(raw: bytes | str) -> Any:
    """``json.loads`` that refuses duplicate keys, NaN and Infinity, and deep nesting, with ``ValueError``."""
    try:
        return json.loads(raw, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except RecursionError as e:
        raise ValueError("JSON nested too deeply") from e


class _Fields:
    """Typed access to one header object, raising errors that name the field's path."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, path: str, value: Any, expected: str):
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        raise TableFormatError(f"{self.where}: {path} = {shown}, expected {expected}")

    def get(self, doc: dict, key: str, path: str, default: Any = ...) -> Any:
        if not isinstance(doc, dict):
            self.fail(path, doc, "an object")
        if key not in doc:
            if default is ...:
                raise TableFormatError(f"{self.where}: {f'{path}.{key}' if path else key} is missing")
            return default
        return doc[key]

    def int_(self, value: Any, path: str, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            self.fail(path, value, f"an integer in [{lo}, {hi}]")
        return value

    def real(self, value: Any, path: str, finite: bool = True, nonnegative: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(path, value, "a number")
        try:
            x = float(value)
        except OverflowError:
            self.fail(path, value, "a number within float64 range")
        if math.isnan(x) or (finite and math.isinf(x)) or (nonnegative and x < 0):
            self.fail(
                path,
                value,
                ("a finite" if finite else "a") + (" non-negative" if nonnegative else "") + " number",
            )
        return x

    def str_(self, value: Any, path: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str) or (choices is not None and value not in choices):
            self.fail(path, value, f"one of {list(choices)}" if choices else "a string")
        return value

    def list_(self, value: Any, path: str, length: int | None = None) -> list:
        if not isinstance(value, list) or (length is not None and len(value) != length):
            self.fail(path, value, "a list" + (f" of {length}" if length is not None else ""))
        return value


def _packed_size(quantity: str, n: int) -> int:
    tri = n * (n + 1) // 2
    return {"G": n, "J": tri, "C": n * tri, "K": 6 * n + 9}[quantity]


def validate_header(where: str, meta: Any, index: Any, data_size: int) -> None:
    """Check a table header against every invariant the evaluators rely on.

    Args:
        where: the file, for messages.
        meta: the csm metadata.
        index: tensor name -> ``{"dtype", "shape", "data_offsets"}``.
        data_size: bytes after the header [bytes].

    Raises:
        TableFormatError: a field is missing, of the wrong type, out of range, or inconsistent with the
            others or with the file; the message names it.
    """
    f = _Fields(where)
    if not isinstance(meta, dict):
        f.fail("metadata", meta, "an object")
    try:
        check_robot_name(f.get(meta, "robot", ""))
    except ValueError as e:
        raise TableFormatError(f"{where}: {e}") from None

    joints = f.list_(f.get(meta, "joints", ""), "joints")
    n = len(joints)
    if not 1 <= n <= MAX_JOINTS:
        f.fail("joints", f"{n} joints", f"1 to {MAX_JOINTS} joints")
    names = []
    for i, j in enumerate(joints):
        p = f"joints[{i}]"
        if not isinstance(j, dict):
            f.fail(p, j, "an object")
        extra = sorted(set(j) - {"name", "type", "lower", "upper", "effort", "velocity"})
        if extra:
            f.fail(p, extra, "only name, type, lower, upper, effort, velocity")
        name = f.str_(f.get(j, "name", p), f"{p}.name")
        if not name or name in names:
            f.fail(f"{p}.name", name, "a non-empty name, unique among the joints")
        names.append(name)
        f.str_(f.get(j, "type", p), f"{p}.type", _JOINT_TYPES)
        lo = f.real(f.get(j, "lower", p), f"{p}.lower")
        hi = f.real(f.get(j, "upper", p), f"{p}.upper")
        if not lo <= hi:
            f.fail(f"{p}.upper", hi, f"at least lower ({lo})")
        f.real(f.get(j, "effort", p), f"{p}.effort", finite=False, nonnegative=True)
        f.real(f.get(j, "velocity", p), f"{p}.velocity", finite=False, nonnegative=True)
    if "dof" in meta:
        f.int_(meta["dof"], "dof", n, n)

    drives = meta.get("drives")
    if drives:
        f.list_(drives, "drives", n)
        for i, d in enumerate(drives):
            p = f"drives[{i}]"
            if f.get(d, "joint", p, names[i]) != names[i]:
                f.fail(f"{p}.joint", d["joint"], f"{names[i]!r} (the joints' order)")
            for k in _DRIVE_FIELDS:
                f.real(f.get(d, k, p), f"{p}.{k}", nonnegative=k in ("armature", "viscous"))
    elif drives is not None and drives != []:
        f.fail("drives", drives, "a list of one object per joint, or null")

    representation = f.str_(meta.get("representation", "stored"), "representation", REPRESENTATIONS)
    lagrangian = representation == "lagrangian"
    if lagrangian:
        if not isinstance(meta.get("version"), int) or meta["version"] < 5:
            f.fail("representation", representation, "stored before format version 5")
        if n < 2:  # the kernel keeps Jdot and the gradient in the C slot (csm_plan.h)
            f.fail("representation", representation, f"stored for {n} joint (lagrangian needs 2 or more)")

    if "gravity" in meta:
        for i, g in enumerate(f.list_(meta["gravity"], "gravity", 3)):
            f.real(g, f"gravity[{i}]")
    if not isinstance(meta.get("gravity_basis", False), bool):
        f.fail("gravity_basis", meta["gravity_basis"], "true or false")
    payload = meta.get("payload")
    if payload is not None:
        if meta.get("version") == 1:
            f.fail("payload", "...", "no payload in a version 1 table")
        joint = f.int_(f.get(payload, "joint", "payload"), "payload.joint", 0, n - 1)
        f.str_(f.get(payload, "link", "payload"), "payload.link")
        if f.get(payload, "joint_name", "payload", names[joint]) != names[joint]:
            f.fail(
                "payload.joint_name", payload["joint_name"], f"{names[joint]!r}, the name of joint {joint}"
            )
        place = f.get(payload, "placement", "payload")
        rot = f.list_(f.get(place, "rotation", "payload.placement"), "payload.placement.rotation", 3)
        r = [
            [
                f.real(x, f"payload.placement.rotation[{i}][{j}]")
                for j, x in enumerate(f.list_(row, f"payload.placement.rotation[{i}]", 3))
            ]
            for i, row in enumerate(rot)
        ]
        if any(
            abs(sum(r[i][k] * r[j][k] for k in range(3)) - (i == j)) > 1e-9
            for i in range(3)
            for j in range(3)
        ):
            f.fail("payload.placement.rotation", rot, "a rotation matrix (orthonormal)")
        for i, x in enumerate(f.list_(f.get(place, "translation", "payload.placement"), "translation", 3)):
            f.real(x, f"payload.placement.translation[{i}]")
        version = meta.get("version")
        if isinstance(version, int) and version >= 4:  # the payload's joint, applied per state
            f.str_(f.get(payload, "motion", "payload"), "payload.motion", ("revolute", "prismatic"))
            u = [
                f.real(x, f"payload.axis[{i}]")
                for i, x in enumerate(f.list_(f.get(payload, "axis", "payload"), "payload.axis", 3))
            ]
            if abs(sum(x * x for x in u) - 1.0) > 1e-9:
                f.fail("payload.axis", payload["axis"], "a unit vector")

    if not isinstance(index, dict):
        f.fail("tensor index", index, "an object")
    for name, v in index.items():
        p = f"tensor {name!r}"
        if name == PLAN_TENSOR:  # the compiled plan: bytes, at the start of the data buffer
            if not isinstance(meta.get("version"), int) or meta["version"] < 3:
                f.fail(p, name, "no plan tensor before format version 3")
            f.str_(f.get(v, "dtype", p), f"{p}.dtype", ("U8",))
            f.list_(f.get(v, "shape", p), f"{p}.shape", 1)
            if f.list_(f.get(v, "data_offsets", p), f"{p}.data_offsets", 2)[0] != 0:
                f.fail(f"{p}.data_offsets[0]", v["data_offsets"][0], "0 (the plan starts the data buffer)")
        else:
            f.str_(f.get(v, "dtype", p), f"{p}.dtype", _DTYPES)
        for k, s in enumerate(f.list_(f.get(v, "shape", p), f"{p}.shape")):
            f.int_(s, f"{p}.shape[{k}]", 0, data_size)
        for k, o in enumerate(f.list_(f.get(v, "data_offsets", p), f"{p}.data_offsets", 2)):
            f.int_(o, f"{p}.data_offsets[{k}]", 0, data_size)

    terms = f.list_(f.get(meta, "terms", ""), "terms")
    used_tensors: dict[str, int] = {}
    used_entries: dict[tuple, dict[int, int]] = defaultdict(dict)
    axis_of: dict[tuple[str, int], dict] = {}
    for gi, g in enumerate(terms):
        p = f"terms[{gi}]"
        quantity = f.str_(f.get(g, "quantity", p), f"{p}.quantity", (*_QUANTITIES, "K"))
        if quantity == "K" and (
            payload is None or not isinstance(meta.get("version"), int) or meta["version"] < 4
        ):
            f.fail(f"{p}.quantity", quantity, "K only in a table of version 4 or later with a payload link")
        if lagrangian and quantity == "C":
            f.fail(f"{p}.quantity", quantity, "G, J or K in the lagrangian representation (C comes from J)")
        size = _packed_size(quantity, n)
        factor = f.get(g, "factor", p, {})
        if not isinstance(factor, dict) or set(factor) - {"payload", "gravity"}:
            f.fail(f"{p}.factor", factor, 'an object with "payload" and/or "gravity"')
        unit_p = factor.get("payload")
        unit_g = factor.get("gravity")
        if factor and meta.get("version") == 1:
            f.fail(f"{p}.factor", factor, "no unit terms in a version 1 table")
        if (unit_p is not None or unit_g is not None) and quantity == "K":
            f.fail(f"{p}.factor", factor, "no factor on a kinematic term")
        if unit_p is not None and isinstance(meta.get("version"), int) and meta["version"] >= 4:
            f.fail(f"{p}.factor.payload", unit_p, "no unit payload terms from format version 4 (K terms)")
        if unit_p is not None:
            f.int_(unit_p, f"{p}.factor.payload", 0, 9)
            if payload is None:
                f.fail(f"{p}.factor.payload", unit_p, "no payload term in a table without a payload link")
        if unit_g is not None:
            f.int_(unit_g, f"{p}.factor.gravity", 0, 2)
        if (unit_g is not None or unit_p is not None) and (quantity == "G") != (unit_g is not None):
            f.fail(
                f"{p}.quantity", quantity, "G for a gravity term, J or C for a payload term without gravity"
            )
        key = (quantity, unit_p, unit_g)
        entries = f.list_(f.get(g, "entries", p), f"{p}.entries")
        if not entries:
            f.fail(f"{p}.entries", entries, "at least one entry")
        for k, e in enumerate(entries):
            if isinstance(e, bool) or not isinstance(e, int) or not 0 <= e < size:
                f.fail(
                    f"{p}.entries[{k}]", e, f"0 <= entry < {size} (packed size of {quantity} for {n} joints)"
                )
            if e in used_entries[key]:
                other = used_entries[key][e]
                f.fail(
                    f"{p}.entries[{k}]", e, f"an entry of {quantity} that no other group has (terms[{other}])"
                )
            used_entries[key][e] = gi
        axes = f.list_(f.get(g, "axes", p), f"{p}.axes")
        seen_joints: set[int] = set()
        for k, a in enumerate(axes):
            pa = f"{p}.axes[{k}]"
            joint = f.int_(f.get(a, "joint", pa), f"{pa}.joint", 0, n - 1)
            if joint in seen_joints:
                f.fail(f"{pa}.joint", joint, "each joint at most once per group")
            seen_joints.add(joint)
            rule = f.str_(f.get(a, "rule", pa), f"{pa}.rule", _RULES)
            periodic = f.get(a, "periodic", pa)
            if not isinstance(periodic, bool):
                f.fail(f"{pa}.periodic", periodic, "true or false")
            points = f.int_(f.get(a, "points", pa), f"{pa}.points", 1 if periodic else 2, MAX_POINTS)
            lo = f.real(f.get(a, "lower", pa), f"{pa}.lower")
            hi = f.real(f.get(a, "upper", pa), f"{pa}.upper")
            if not -MAX_COORDINATE <= lo < hi <= MAX_COORDINATE:
                f.fail(f"{pa}.upper", hi, f"more than lower ({lo}), both within +-{MAX_COORDINATE:g}")
            if periodic and abs(hi - lo - 2 * math.pi) > 1e-9:
                f.fail(f"{pa}.upper", hi, f"lower + 2 pi ({lo + 2 * math.pi!r}) on a periodic axis")
            if not periodic and hi - lo < MIN_SPAN:
                f.fail(f"{pa}.upper", hi, f"at least lower + {MIN_SPAN:g} on an open axis")
            f.str_(f.get(a, "extrapolate", pa, "error"), f"{pa}.extrapolate", _EXTRAPOLATION)
            name = f.get(a, "name", pa, names[joint])
            if name != names[joint]:
                f.fail(f"{pa}.name", name, f"{names[joint]!r}, the name of joint {joint}")
            if rule == "harmonic" and (not periodic or points % 2 == 0):
                f.fail(f"{pa}.points", points, "an odd count on a periodic harmonic axis")
            if rule == "polynomial" and periodic:
                f.fail(f"{pa}.periodic", periodic, "false for a polynomial axis")
            if lagrangian and quantity == "J" and rule == "linear":
                f.fail(f"{pa}.rule", rule, "harmonic or polynomial for J in the lagrangian representation")
            # terms of one quantity combine on one grid per joint: every axis of it on a joint is the same
            same = {k: a.get(k) for k in ("rule", "points", "lower", "upper", "periodic")}
            same["extrapolate"] = a.get("extrapolate", "error")
            first = axis_of.setdefault((quantity, joint), same)
            if first != same:
                f.fail(pa, same, f"the same axis as the other {quantity} axes on joint {joint} ({first})")
        tensor = f.str_(f.get(g, "tensor", p), f"{p}.tensor")
        if tensor == PLAN_TENSOR:
            f.fail(f"{p}.tensor", tensor, f"a tensor of samples, not the plan {PLAN_TENSOR!r}")
        if tensor not in index:
            f.fail(f"{p}.tensor", tensor, f"one of the file's tensors {sorted(index)[:8]}")
        if tensor in used_tensors:
            f.fail(f"{p}.tensor", tensor, f"a tensor no other group uses (terms[{used_tensors[tensor]}])")
        used_tensors[tensor] = gi
        shape = index[tensor]["shape"]
        expect = [a["points"] for a in axes] + [len(entries)]
        if shape != expect:
            f.fail(
                f"tensor {tensor!r}.shape",
                shape,
                f"{expect} (the points of terms[{gi}]'s axes, then its entries)",
            )
    unused = sorted(set(index) - set(used_tensors) - {PLAN_TENSOR})
    if unused:
        f.fail("tensor index", unused, "only tensors that a term group uses")
