"""Reading recordings back, and re-evaluating every recorded query against a table or a live server."""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from ._validate import loads_strict
from .errors import CsmError, RecordingError
from .payload import Payload
from .recording import SCHEMA_NAME, unflatten

__all__ = ["RecordingFile", "ReplayReport", "iter_records", "recording_files", "replay"]

# Record kinds that replay re-evaluates.
_KINDS = ("torque", "terms", "inertia", "gravity", "coriolis", "friction", "accel")


@dataclass
class RecordingFile:
    """What was read from one MCAP file.

    Attributes:
        path: the file.
        records: query records read.
        truncated: the file ends early (its writer was killed, or it is empty or short); ``records`` is
            what was complete.
        detail: why reading stopped, for truncated files, with the byte offset.
        damaged: chunks that could not be read (each with its byte offset and why); reading went on past
            them.
        bad_records: records that are not valid JSON (each with its log time and why); skipped.
    """

    path: Path
    records: int = 0
    truncated: bool = False
    detail: str = ""
    damaged: list[str] = field(default_factory=list)
    bad_records: list[str] = field(default_factory=list)


class _Counting:
    """A binary file that counts what was read from it, for byte offsets in messages."""

    def __init__(self, f):
        self._f = f
        self.count = 0

    def read(self, n: int = -1) -> bytes:
        b = self._f.read(n)
        self.count += len(b)
        return b


def recording_files(paths: Iterable[str | Path]) -> list[Path]:
    """Expand directories into their ``*.mcap`` files, sorted by name (which sorts by time)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.glob("*.mcap")))
        elif p.exists():
            out.append(p)
        else:
            raise RecordingError(f"recording {str(p)!r} does not exist")
    return out


_MAGIC = b"\x89MCAP0\r\n"


def iter_records(path: Path, status: RecordingFile | None = None) -> Iterator[dict]:
    """Yield each query record of one file, in file order.

    Reading is linear, so a file whose writer died is read up to its last complete chunk
    (``status.truncated``). A chunk that cannot be read (bad compression or CRC) is listed in
    ``status.damaged`` and skipped; a record that is not valid JSON is listed in ``status.bad_records``
    and skipped; reading goes on after both.

    Raises:
        RecordingError: the file is not an MCAP file at all.
    """
    status = status or RecordingFile(path)
    with open(path, "rb") as raw:
        head = raw.read(len(_MAGIC))
        if head != _MAGIC:
            if _MAGIC.startswith(head):  # empty, or cut inside the magic: a recording that never got going
                status.truncated = True
                status.detail = f"file ends after {len(head)} bytes, inside the MCAP magic"
                return
            raise RecordingError(f"{path}: not an MCAP recording (starts with {head!r})")
        raw.seek(0)
        f = _Counting(raw)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=1 << 30)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        at = 0
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, struct.error, ValueError) as e:
                status.truncated = True
                why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                status.detail = f"at byte {at}: {why}"
                return
            inner = [record]
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as e:  # zstd, lz4, CRC or a record cut short: only this chunk is lost
                    status.damaged.append(f"chunk at byte {at}: {type(e).__name__}: {e}")
                    inner = []
            at = f.count
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    channel = channels.get(r.channel_id)
                    schema = schemas.get(channel.schema_id) if channel else None
                    if schema is None or schema.name != SCHEMA_NAME:
                        continue
                    try:
                        rec = loads_strict(r.data)
                        if not isinstance(rec, dict):
                            raise ValueError(f"a JSON {type(rec).__name__}, not an object")
                    except (ValueError, UnicodeDecodeError) as e:
                        status.bad_records.append(f"record at log time {r.log_time}: not valid JSON: {e}")
                        continue
                    status.records += 1
                    yield rec


@dataclass
class ReplayReport:
    """Outcome of a replay.

    Attributes:
        files: per-file read status.
        compared: records whose reply was re-evaluated and compared.
        errors_reproduced: recorded errors that the evaluator refused too.
        errors_differ: recorded errors the evaluator answered, or answers it refused.
        skipped: records with nothing to compare (``info`` queries, undecodable requests).
        other_table: records answered by a table other than the evaluator's.
        max_deviation: largest absolute difference over all compared values [N m, or kg m^2 for J, C].
        worst: where the largest deviation was, ``file:index``.
        nonfinite: compared records where a value was NaN or infinite on either side (always a failure).
    """

    files: list[RecordingFile] = field(default_factory=list)
    compared: int = 0
    errors_reproduced: int = 0
    errors_differ: int = 0
    skipped: int = 0
    other_table: int = 0
    max_deviation: float = 0.0
    worst: str = ""
    nonfinite: int = 0

    @property
    def truncated(self) -> list[RecordingFile]:
        """Files that ended early."""
        return [f for f in self.files if f.truncated]

    @property
    def records(self) -> int:
        """Records read."""
        return sum(f.records for f in self.files)

    @property
    def damaged(self) -> list[str]:
        """Unreadable chunks and records, ``file: what``."""
        return [f"{f.path.name}: {d}" for f in self.files for d in (*f.damaged, *f.bad_records)]

    def ok(self, tolerance: float) -> bool:
        """Whether the replay passed.

        That is: anything was compared, every comparison was finite and within ``tolerance``, every recorded
        error was reproduced, and nothing was unreadable (a truncated end is not a failure).
        """
        return (
            self.compared + self.errors_reproduced > 0
            and self.max_deviation <= tolerance
            and self.nonfinite == 0
            and self.errors_differ == 0
            and not self.damaged
        )

    def to_json(self) -> dict:
        """JSON-ready summary."""
        return {
            "files": [
                {
                    "path": str(f.path),
                    "records": f.records,
                    "truncated": f.truncated,
                    "detail": f.detail,
                    "damaged": f.damaged,
                    "bad_records": f.bad_records,
                }
                for f in self.files
            ],
            "records": self.records,
            "compared": self.compared,
            "errors_reproduced": self.errors_reproduced,
            "errors_differ": self.errors_differ,
            "skipped": self.skipped,
            "other_table": self.other_table,
            "max_deviation": self.max_deviation,
            "worst": self.worst,
            "nonfinite": self.nonfinite,
        }


def _evaluate(evaluator, req: dict, kind: str) -> dict:
    options = {}
    if req.get("payload") is not None:
        options["payload"] = Payload.from_json(req["payload"])
    if req.get("gravity") is not None:
        options["gravity"] = req["gravity"]
    rigid = bool(req.get("rigid", False))
    if kind == "torque":
        return {"tau": evaluator.torque(req["q"], req["qd"], req["qdd"], rigid=rigid, **options)}
    if kind == "inertia":
        return {"J": evaluator.inertia(req["q"], **options)}
    if kind == "gravity":
        return {"G": evaluator.gravity(req["q"], **options)}
    if kind == "coriolis":
        return {"h": evaluator.coriolis(req["q"], req["qd"], **options)}
    if kind == "friction":
        return {"friction": evaluator.friction(req["qd"])}
    if kind == "accel":
        return {"qdd": evaluator.accel(req["q"], req["qd"], req["tau"], rigid=rigid, **options)}
    t = evaluator.terms(req["q"], **options)
    return {"G": t.G, "J": t.J, "C": t.C}


def replay(paths: Iterable[str | Path], evaluator, robot: str | None = None) -> ReplayReport:
    """Re-evaluate every recorded ``torque`` and ``terms`` query.

    Args:
        paths: MCAP files or directories of them.
        evaluator: a :class:`~client.table.Table` (offline) or a :class:`~client.client.Client` (live);
            anything with ``torque``, ``terms`` and ``checksum``.
        robot: only replay this robot's records (default: the evaluator's robot, if it has one).

    Returns:
        A :class:`ReplayReport`.
    """
    report = ReplayReport()
    robot = robot or getattr(evaluator, "robot", None)
    for path in recording_files(paths):
        status = RecordingFile(path)
        report.files.append(status)
        for i, rec in enumerate(iter_records(path, status)):
            if (
                (robot and rec.get("robot") != robot)
                or rec.get("kind") not in _KINDS
                or rec.get("request") is None
            ):
                report.skipped += 1
                continue
            if rec.get("checksum") != evaluator.checksum:
                report.other_table += 1
            try:
                request, reply = unflatten(rec["request"]), unflatten(rec.get("reply"))
            except (TypeError, ValueError, AttributeError) as e:
                status.bad_records.append(f"record {i}: an array does not fit its shape: {e}")
                continue
            try:
                got = _evaluate(evaluator, request, rec["kind"])
            except CsmError:
                if rec.get("error") is not None:
                    report.errors_reproduced += 1
                else:
                    report.errors_differ += 1
                continue
            except (KeyError, TypeError) as e:
                status.bad_records.append(f"record {i}: request lacks a field its kind needs: {e}")
                continue
            if rec.get("error") is not None or reply is None:
                report.errors_differ += 1
                continue
            report.compared += 1
            for k, v in got.items():
                try:
                    want = np.asarray(reply[k], dtype=np.float64)
                    have = np.asarray(v, dtype=np.float64).reshape(want.shape)
                except (KeyError, TypeError, ValueError):
                    report.errors_differ += 1  # the recorded reply does not have this quantity's shape
                    break
                dev = float(np.max(np.abs(have - want))) if want.size else 0.0
                if not np.isfinite(dev):
                    report.nonfinite += 1
                    report.worst = report.worst or f"{path.name}:{i}"
                elif dev > report.max_deviation or not report.worst:
                    report.max_deviation, report.worst = dev, f"{path.name}:{i}"
    return report
