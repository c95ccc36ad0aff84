"""What the server records: one MCAP channel per robot and query kind, JSON messages with a JSON schema."""

from __future__ import annotations

import json

SCHEMA_NAME = "csm.QueryRecord"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
KINDS = ("torque", "terms", "info")

_matrix = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}

SCHEMA = {
    "title": SCHEMA_NAME,
    "description": "One query to a csm server and the reply it got. Arrays have a leading batch axis.",
    "type": "object",
    "properties": {
        "robot": {"type": "string"},
        "kind": {"type": "string", "enum": list(KINDS)},
        "key": {"type": "string", "description": "key expression queried"},
        "encoding": {"type": "string", "enum": ["binary", "json"]},
        "request": {
            "type": ["object", "null"],
            "properties": {"q": _matrix, "qd": _matrix, "qdd": _matrix},
            "description": "q [rad or m], qd [rad/s or m/s], qdd [rad/s^2 or m/s^2]; null when undecodable",
        },
        "request_raw": {"type": "string", "description": "base64 payload, when it could not be decoded"},
        "reply": {
            "type": ["object", "null"],
            "description": "tau [N m]; or G [N m], J, C [kg m^2]; null on error",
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
