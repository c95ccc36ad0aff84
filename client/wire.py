"""The wire format of csm queries and replies.

Binary payloads use zenoh's serialization (``zenoh.ext.z_serialize``), so zenoh-cpp and zenoh-c decode
them with their own ``ext`` deserializers:

- a float64 sequence is a LEB128 element count, then that many little-endian float64s;
- a string is a LEB128 byte count, then UTF-8 bytes;
- a tuple is its elements back to back.

Queries (``n`` joints, ``B >= 1`` states):

- ``csm/<robot>/torque``: one sequence of ``3 n B`` floats, state after state, each ``[q, qd, qdd]``.
- ``csm/<robot>/terms``: one sequence of ``n B`` floats, the ``q`` of each state.

Replies:

- torque: ``(checksum: str, tau: seq of n B)``.
- terms: ``(checksum: str, G: seq of n B, J: seq of n^2 B, C: seq of n^3 B, drives: seq of 4 n)``,
  row-major per state; ``drives`` is armature, viscous, coulomb_pos, coulomb_neg, each for joints 1..n.

A torque query with the selector parameter ``rigid=true`` (or a JSON field ``"rigid": true``) gets the
rigid-body torque only: no rotor inertia, no friction.

Binary queries carry the encoding ``zenoh/serialized``. JSON queries (encoding ``application/json``, or
any payload that starts with ``{`` and is not marked ``zenoh/serialized``) are
``{"q": [...], "qd": [...], "qdd": [...]}`` with lists of lists for a batch; replies mirror the shape:
``{"tau": ..., "checksum": ...}`` and ``{"G": ..., "J": ..., "C": ..., "checksum": ...}``.
Errors are ``reply_err`` with a UTF-8 message.
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np

from ._compiled import json_array
from ._validate import loads_strict
from .errors import InputError
from .payload import Payload

__all__ = [
    "DEFAULT_MAX_BATCH",
    "DEFAULT_MAX_PAYLOAD",
    "DEFAULT_MAX_REPLY",
    "PARAMETERS",
    "Request",
    "decode_floats",
    "decode_request",
    "decode_string",
    "encode_floats",
    "encode_string",
    "encode_terms_request",
    "encode_torque_request",
    "is_json_encoding",
    "reply_values",
]

DEFAULT_MAX_BATCH = 100_000
DEFAULT_MAX_PAYLOAD = 64 * 1024 * 1024
DEFAULT_MAX_REPLY = 4 * 1024 * 1024
# Bytes a JSON reply takes per value, at most: a 17-digit float with sign, exponent and separator.
JSON_BYTES_PER_VALUE = 26
#: What each kind of query carries per state, in order.
FIELDS = {
    "torque": ("q", "qd", "qdd"),
    "terms": ("q",),
    "inertia": ("q",),
    "gravity": ("q",),
    "coriolis": ("q", "qd"),
    "friction": ("qd",),
    "accel": ("q", "qd", "tau"),
}
#: Selector parameters each query kind accepts.
PARAMETERS = {
    "torque": ("rigid",),
    "accel": ("rigid",),
    "info": (),
    **{k: () for k in FIELDS if k not in ("torque", "accel")},
}
_F8 = np.dtype("<f8")


def _leb128(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _read_leb128(buf: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf):
            raise InputError(f"payload ends inside a length prefix at byte {pos}")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise InputError("length prefix longer than 64 bits")


def read_length(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    """Read a LEB128 length at ``pos``; returns ``(length, next position)``."""
    return _read_leb128(memoryview(buf), pos)


def encode_floats(a: np.ndarray) -> bytes:
    """A float64 sequence in zenoh serialization."""
    a = np.ascontiguousarray(a, dtype=_F8).ravel()
    return _leb128(a.size) + a.tobytes()


def encode_string(s: str) -> bytes:
    """A string in zenoh serialization."""
    b = s.encode()
    return _leb128(len(b)) + b


def decode_floats(buf: memoryview, pos: int = 0) -> tuple[np.ndarray, int]:
    """Read a float64 sequence at ``pos``; returns ``(array, next position)``."""
    count, pos = _read_leb128(buf, pos)
    end = pos + 8 * count
    if end > len(buf):
        raise InputError(
            f"sequence says {count} float64 values ({8 * count} bytes) but only {len(buf) - pos} bytes follow"
        )
    return np.frombuffer(buf[pos:end], dtype=_F8), end


def decode_string(buf: memoryview, pos: int = 0) -> tuple[str, int]:
    """Read a string at ``pos``; returns ``(text, next position)``."""
    count, pos = _read_leb128(buf, pos)
    end = pos + count
    if end > len(buf):
        raise InputError(f"string says {count} bytes but only {len(buf) - pos} follow")
    try:
        return bytes(buf[pos:end]).decode(), end
    except UnicodeDecodeError as e:
        raise InputError(f"string is not UTF-8: {e}") from e


def encode_torque_request(
    q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, payload: Payload | None = None, gravity=None
) -> bytes:
    """Binary torque query for states of shape ``(B, n)``, with an optional payload and gravity vector."""
    return encode_floats(np.stack([q, qd, qdd], axis=1)) + encode_options(payload, gravity)


def encode_terms_request(q: np.ndarray, payload: Payload | None = None, gravity=None) -> bytes:
    """Binary terms query for configurations of shape ``(B, n)``, with an optional payload and gravity."""
    return encode_floats(q) + encode_options(payload, gravity)


def encode_options(payload: Payload | None, gravity) -> bytes:
    """What follows the states: the payload's 10 values (zeros for none, if gravity follows), gravity's 3."""
    if payload is None and gravity is None:
        return b""
    out = encode_floats(payload.to_vector() if payload is not None else np.zeros(10))
    return out + (encode_floats(np.asarray(gravity, dtype=np.float64)) if gravity is not None else b"")


class Request(NamedTuple):
    """A decoded query.

    Attributes:
        q: joint positions [rad or m], shape ``(B, n)``.
        qd: joint velocities [rad/s or m/s], ``(B, n)``; ``None`` for terms queries.
        qdd: joint accelerations [rad/s^2 or m/s^2], ``(B, n)``; ``None`` for terms queries.
        single: whether a JSON query gave one state rather than a batch (binary queries are batches).
        json: whether the query was JSON, so the reply must be JSON too.
        rigid: rigid-body torque only (no rotor inertia, no friction).
        states: for binary torque queries, the states as they arrived, shape ``(B, 3, n)``.
        payload: a payload fixed to the table's payload link, for every state; ``None`` for none.
        gravity: the gravity vector [m/s^2] in the base frame, for every state; ``None`` for the table's.
    """

    q: np.ndarray
    qd: np.ndarray | None
    qdd: np.ndarray | None
    single: bool
    json: bool
    rigid: bool = False
    states: np.ndarray | None = None
    payload: Payload | None = None
    gravity: np.ndarray | None = None
    tau: np.ndarray | None = None

    @property
    def batch(self) -> int:
        """Number of states."""
        first = next(a for a in (self.q, self.qd, self.tau) if a is not None)
        return first.shape[0]


#: The encoding of binary (zenoh-serialized) queries and replies.
SERIALIZED = "zenoh/serialized"


def is_json_encoding(encoding: str) -> bool:
    """Whether a zenoh encoding string names JSON."""
    if not encoding or encoding.startswith("zenoh/"):
        return False
    base = encoding.split(";", 1)[0].strip().lower()
    return base in ("application/json", "text/json", "text/json5")


def _check_values(name: str, a: np.ndarray, n: int) -> None:
    if not np.all(np.isfinite(a)):
        b, j = np.argwhere(~np.isfinite(a))[0]
        raise InputError(f"{name}[{b}][{j}] is {a[b, j]}, expected a finite number")
    if a.shape[1] != n:
        raise InputError(f"{name} has {a.shape[1]} values per state, expected {n}")


def _numbers(name: str, value, n: int) -> tuple[list, bool]:
    """``value`` as rows of numbers (not strings or booleans), and whether it was a single state."""
    expected = f"a list of {n} numbers or a list of such lists"
    if not isinstance(value, list):
        raise InputError(f"{name!r} is {type(value).__name__} {_short(value)}, expected {expected}")
    single = not value or not isinstance(value[0], list)
    rows = [value] if single else value
    for b, row in enumerate(rows):
        if not isinstance(row, list):
            raise InputError(
                f"{name!r}[{b}] is {type(row).__name__} {_short(row)}, expected a list of {n} numbers"
            )
        for j, x in enumerate(row):
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                at = f"{name!r}[{j}]" if single else f"{name!r}[{b}][{j}]"
                raise InputError(f"{at} is {type(x).__name__} {_short(x)}, expected a number")
            if isinstance(x, int) and not -(2**53) <= x <= 2**53:
                at = f"{name!r}[{j}]" if single else f"{name!r}[{b}][{j}]"
                raise InputError(
                    f"{at} is an integer of {len(str(abs(x)))} digits, expected a number in float64 range"
                )
    return rows, single


def _short(x) -> str:
    s = json.dumps(x) if not isinstance(x, (bytes, memoryview)) else repr(x)
    return s if len(s) <= 40 else s[:37] + "..."


def _json_states(name: str, value, n: int, max_batch: int) -> tuple[np.ndarray, bool]:
    if value is None:
        raise InputError(
            f"JSON query has no {name!r}; expected a list of {n} numbers or a list of such lists"
        )
    rows, single = _numbers(name, value, n)
    if not rows:
        raise InputError(f"{name!r} is an empty batch; expected 1 to {max_batch} states")
    if len(rows) > max_batch:
        raise InputError(f"{name!r} has {len(rows)} states, more than the limit of {max_batch}")
    bad = [len(r) for r in rows if len(r) != n]
    if bad:
        b = [len(r) for r in rows].index(bad[0])
        at = f"{name!r}" if single else f"{name!r}[{b}]"
        raise InputError(f"{at} has {bad[0]} values, expected {n} (one per joint)")
    a = np.array(rows, dtype=np.float64)
    _check_values(name, a, n)  # a literal like 1e400 reads as infinity
    return a, single


def decode_request(
    kind: str,
    payload: bytes | memoryview,
    encoding: str,
    n: int,
    max_batch: int = DEFAULT_MAX_BATCH,
    max_payload: int = DEFAULT_MAX_PAYLOAD,
    rigid: bool = False,
    max_reply: int | None = None,
) -> Request:
    """Decode and validate a ``torque`` or ``terms`` query for a robot with ``n`` joints.

    ``rigid`` comes from the selector parameters; a JSON query may set it too. With ``max_reply`` [bytes],
    a query whose reply would be larger is refused before it is evaluated.

    Raises:
        InputError: the payload is malformed, the wrong size, non-finite, or over a limit; the message
            names what was wrong and what was expected.
    """
    req = _decode(kind, payload, encoding, n, max_batch, max_payload, rigid)
    if max_reply is not None:
        per_value = JSON_BYTES_PER_VALUE if req.json else 8
        b = req.batch
        size = b * reply_values(kind, n) * per_value
        if size > max_reply:
            fit = max(1, max_reply // (reply_values(kind, n) * per_value))
            raise InputError(
                f"{kind} reply for {b} states would be {size / 1e6:.3g} MB, more than the limit of "
                f"{max_reply / 1e6:.3g} MB; send at most {fit} states per {'JSON ' if req.json else ''}query"
            )
    return req


def _decode(kind, payload, encoding, n, max_batch, max_payload, rigid) -> Request:
    if kind not in FIELDS:
        raise InputError(f"no query kind {kind!r}; expected one of {list(FIELDS)}")
    per_state = len(FIELDS[kind]) * n
    size = len(payload)
    as_json = is_json_encoding(encoding) or (
        not encoding.startswith(SERIALIZED) and bytes(payload[:64]).lstrip()[:1] == b"{"
    )
    if 1 < size <= max_payload and payload[0] < 0x80 and not as_json and kind in ("torque", "terms"):
        # Fast path: a small binary query (one-byte count), finite, the right size.
        count = payload[0]
        if count and size == 1 + 8 * count and count % per_state == 0 and count // per_state <= max_batch:
            values = np.frombuffer(payload, dtype=_F8, count=count, offset=1)
            if np.isfinite(values).all():
                if kind == "terms":
                    return Request(values.reshape(-1, n), None, None, False, False)
                st = values.reshape(-1, 3, n)
                return Request(st[:, 0], st[:, 1], st[:, 2], False, False, rigid, st)
    buf = memoryview(payload)
    if len(buf) > max_payload:
        raise InputError(f"payload is {len(buf)} bytes, more than the limit of {max_payload}")
    if len(buf) == 0:
        raise InputError(f"empty payload; expected a {kind} query (see the wire format)")
    if as_json:
        req = _decode_json(kind, buf, n, max_batch)
        return req._replace(rigid=req.rigid or rigid)
    values, end = decode_floats(buf)
    payload = gravity = None
    if end != len(buf):
        extra, end = decode_floats(buf, end)
        if extra.size != 10:
            raise InputError(
                f"{extra.size} float64 values after the states; expected 10 for a payload (m, cx, cy, cz, "
                "Ixx, Ixy, Ixz, Iyy, Iyz, Izz), then optionally 3 for gravity"
            )
        payload = None if not extra.any() else Payload.from_vector(extra)  # zeros: no payload
        if end != len(buf):
            gravity, end = decode_floats(buf, end)
            if gravity.size != 3 or not np.isfinite(gravity).all():
                raise InputError(f"gravity is {gravity.tolist()}, expected 3 finite values [m/s^2]")
            if end != len(buf):
                raise InputError(f"{len(buf) - end} bytes after the gravity sequence; expected nothing")
    if values.size == 0 or values.size % per_state:
        raise InputError(
            f"{kind} query has {values.size} float64 values, expected a positive multiple of {per_state} "
            f"({', '.join(FIELDS[kind])} for {n} joints per state)"
        )
    b = values.size // per_state
    if b > max_batch:
        raise InputError(f"{kind} query has {b} states, more than the limit of {max_batch}")
    finite = bool(np.isfinite(values).all())  # one pass; the slow checks below only name the culprit
    names = FIELDS[kind]
    s = values.reshape(b, len(names), n)
    if not finite:
        for i, name in enumerate(names):
            _check_values(name, s[:, i], n)
    a = {name: s[:, i] for i, name in enumerate(names)}
    return Request(
        a.get("q"),
        a.get("qd"),
        a.get("qdd"),
        False,
        False,
        rigid,
        s if kind == "torque" else None,
        payload,
        gravity,
        a.get("tau"),
    )


def _decode_json(kind: str, buf: memoryview, n: int, max_batch: int) -> Request:
    try:
        text = bytes(buf).decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(
            f"JSON query is not UTF-8 text (byte {e.start} is 0x{bytes(buf)[e.start]:02x}); a binary query "
            f"needs encoding {SERIALIZED}"
        ) from None
    try:
        doc = loads_strict(text)
    except ValueError as e:
        raise InputError(f"invalid JSON query: {e}") from None
    if not isinstance(doc, dict):
        raise InputError(f'JSON query must be an object like {{"q": [...]}}, got {type(doc).__name__}')
    names = FIELDS[kind]
    rigid = doc.pop("rigid", False) if "rigid" in PARAMETERS[kind] else False
    if not isinstance(rigid, bool):
        raise InputError(f"'rigid' is {rigid!r}, expected true or false")
    payload = Payload.from_json(doc.pop("payload")) if doc.get("payload") is not None else None
    gravity = doc.pop("gravity", None)
    if gravity is not None:
        rows, single_g = _numbers("gravity", gravity, 3)
        if not single_g or len(rows[0]) != 3:
            raise InputError(f"'gravity' is {_short(gravity)}, expected 3 numbers [m/s^2]")
        gravity = np.array(rows[0], dtype=np.float64)
        _check_values("gravity", gravity[None, :], 3)
    doc.pop("payload", None)
    unknown = sorted(set(doc) - set(names))
    if unknown:
        known = [*names, *(["rigid"] if "rigid" in PARAMETERS[kind] else []), "payload", "gravity"]
        raise InputError(f"JSON {kind} query has unknown fields {unknown}; expected {known}")
    arrays = [_json_states(name, doc.get(name), n, max_batch) for name in names]
    shapes = {a.shape for a, _ in arrays}
    singles = {s for _, s in arrays}
    if len(shapes) > 1 or len(singles) > 1:
        got = ", ".join(f"{name} {_shape_text(a, s)}" for name, (a, s) in zip(names, arrays, strict=True))
        raise InputError(f"{', '.join(names)} must have the same shape, got {got}")
    single = arrays[0][1]
    a = {name: arr for name, (arr, _) in zip(names, arrays, strict=True)}
    return Request(
        a.get("q"), a.get("qd"), a.get("qdd"), single, True, rigid, None, payload, gravity, a.get("tau")
    )


def _shape_text(a: np.ndarray, single: bool) -> str:
    return f"a state of {a.shape[1]}" if single else f"a batch of {a.shape[0]} states of {a.shape[1]}"


def reply_values(kind: str, n: int) -> int:
    """Float values a reply carries per state: n + n^2 + n^3 for terms, n^2 for inertia, else n."""
    return {"terms": n + n * n + n**3, "inertia": n * n}.get(kind, n)


def encode_torque_reply(checksum: str | bytes, tau: np.ndarray) -> bytes:
    """Binary torque reply; ``checksum`` may be given already encoded (see :func:`encode_string`)."""
    head = checksum if isinstance(checksum, bytes) else encode_string(checksum)
    return head + encode_floats(tau)


def encode_terms_reply(
    checksum: str, g: np.ndarray, j: np.ndarray, c: np.ndarray, drives: np.ndarray
) -> bytes:
    """Binary terms reply; ``drives`` has shape ``(4, n)``."""
    return b"".join([encode_string(checksum), *(encode_floats(a) for a in (g, j, c, drives))])


def decode_reply(kind: str, payload: bytes | memoryview) -> tuple[str, list[np.ndarray]]:
    """Decode a binary reply into its checksum and float arrays (flat).

    Raises:
        InputError: malformed reply.
    """
    buf = memoryview(payload)
    checksum, pos = decode_string(buf)
    arrays = []
    for _ in range(1 if kind == "torque" else 4):
        a, pos = decode_floats(buf, pos)
        arrays.append(a)
    if pos != len(buf):
        raise InputError(f"{len(buf) - pos} unexpected bytes at the end of a {kind} reply")
    return checksum, arrays


def json_reply(
    kind: str, checksum: str, single: bool, extra: dict | None = None, **arrays: np.ndarray
) -> bytes:
    """JSON reply; arrays have a leading batch axis, dropped when the query was a single state."""
    parts = []
    for k, v in arrays.items():
        a = np.ascontiguousarray(v[0] if single else v, dtype=np.float64)
        # large arrays are formatted in C with the GIL released, so that other queries go on meanwhile
        text = json_array(a) if json_array is not None and a.size > 64 else json.dumps(a.tolist()).encode()
        parts.append(json.dumps(k).encode() + b": " + text)
    rest = {**(extra or {}), "checksum": checksum}
    parts += [json.dumps(k).encode() + b": " + json.dumps(v).encode() for k, v in rest.items()]
    return b"{" + b", ".join(parts) + b"}"
