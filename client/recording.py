"""What the server records: one MCAP channel per robot and query kind, JSON messages with a JSON schema.

Record layout, version 2 (``"version": 2``): every array of ``request`` and ``reply`` is flat and row-major,
with its shape beside it as ``<name>_shape``, so that a plot tool's message paths reach each value
(``/csm/puma560/torque.reply.tau[1]``). A record of one state drops the batch axis (``q`` has n values,
``J`` has n·n with ``J_shape = [n, n]``); a batch keeps it (``q_shape = [batch, n]``), and ``batch`` says
how many states the query had. Version 1 records (no ``version``) nest arrays with a leading batch axis;
:func:`unflatten` reads both.
"""

from __future__ import annotations

import json

import numpy as np

from ._compiled import json_array, torque_record

__all__ = [
    "KINDS",
    "MESSAGE_ENCODING",
    "RECORD_VERSION",
    "SCHEMA",
    "SCHEMA_BYTES",
    "SCHEMA_ENCODING",
    "SCHEMA_NAME",
    "flatten",
    "json_array",
    "topic",
    "torque_record",
    "unflatten",
]

# The record formatters the server's recorder uses, in C (None without the compiled extension):
# json_array(buffer) formats a float64 buffer of any shape as nested JSON lists with the GIL released, and
# torque_record(prefix, payload, reply, head, n, received_ns, replied_ns) a one-state torque record.

SCHEMA_NAME = "csm.QueryRecord"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
RECORD_VERSION = 2
KINDS = ("torque", "terms", "inertia", "gravity", "coriolis", "friction", "accel", "info")

_flat = {"type": "array", "items": {"type": "number"}}
_shape = {"type": "array", "items": {"type": "integer"}}

SCHEMA = {
    "title": SCHEMA_NAME,
    "description": (
        "One query to a csm server and the reply it got. Arrays are flat and row-major, with their shape "
        "beside them as <name>_shape; a one-state record has no batch axis."
    ),
    "type": "object",
    "properties": {
        "version": {"type": "integer", "description": "record layout; 2 is flat arrays"},
        "robot": {"type": "string"},
        "kind": {"type": "string", "enum": list(KINDS)},
        "key": {"type": "string", "description": "key expression queried"},
        "encoding": {"type": "string", "enum": ["binary", "json"]},
        "batch": {"type": ["integer", "null"], "description": "states in the query; null when undecodable"},
        "request": {
            "type": ["object", "null"],
            "properties": {
                "q": _flat,
                "q_shape": _shape,
                "qd": _flat,
                "qd_shape": _shape,
                "qdd": _flat,
                "qdd_shape": _shape,
                "tau": _flat,
                "tau_shape": _shape,
                "rigid": {"type": "boolean"},
                "payload": {"type": "object", "description": "mass [kg], com [m], inertia [kg m^2]"},
                "gravity": _flat,
            },
            "description": (
                "q [rad or m], qd [rad/s or m/s], qdd [rad/s^2 or m/s^2], tau [N m] (accel); payload in the "
                "payload link's frame, gravity [m/s^2] in the base frame; null when undecodable"
            ),
        },
        "request_raw": {"type": "string", "description": "base64 payload, when it could not be decoded"},
        "reply": {
            "type": ["object", "null"],
            "description": (
                "tau, G, h, friction [N m]; J [kg m^2], C [kg m^2] (terms); qdd [rad/s^2 or m/s^2]; "
                "each with its <name>_shape; null on error"
            ),
        },
        "error": {"type": ["string", "null"]},
        "checksum": {"type": "string", "description": "checksum of the table that answered"},
        "received_ns": {"type": "integer", "description": "ns since the Unix epoch"},
        "replied_ns": {"type": "integer", "description": "ns since the Unix epoch"},
        "latency_us": {"type": "number", "description": "receipt to reply [us]"},
    },
    "required": ["robot", "kind", "key", "request", "reply", "error", "checksum", "received_ns"],
}

SCHEMA_BYTES = json.dumps(SCHEMA).encode()


def topic(robot: str, kind: str) -> str:
    """MCAP topic of a robot's queries of one kind."""
    return f"/csm/{robot}/{kind}"


def flatten(part: dict | None, batch: int) -> dict | None:
    """A request or reply document with flat arrays and their shapes, as version 2 records hold it.

    Args:
        part: names to values; arrays have a leading batch axis.
        batch: states in the query; with 1, the batch axis is dropped from the shapes.

    Returns:
        The same names, each array raveled row-major and followed by ``<name>_shape``; other values as
        they were. ``None`` for ``None``.
    """
    if part is None:
        return None
    out: dict = {}
    for name, value in part.items():
        if isinstance(value, np.ndarray):
            shape = value.shape[1:] if batch == 1 and value.ndim > 1 and value.shape[0] == 1 else value.shape
            out[name] = value.reshape(-1)
            out[f"{name}_shape"] = list(shape)
        else:
            out[name] = value
    return out


def unflatten(part: dict | None) -> dict | None:
    """Arrays of a recorded request or reply in their shapes, from either record layout.

    Returns:
        Names to values: each array named with a ``<name>_shape`` beside it reshaped to it (version 2),
        nested lists as they were (version 1). ``None`` for ``None``.

    Raises:
        ValueError: a shape does not fit its array's values.
    """
    if part is None:
        return None
    out: dict = {}
    for name, value in part.items():
        if name.endswith("_shape") and name[: -len("_shape")] in part:
            continue
        shape = part.get(f"{name}_shape")
        if shape is not None:
            value = np.asarray(value, dtype=np.float64).reshape([int(s) for s in shape])
        out[name] = value
    return out
