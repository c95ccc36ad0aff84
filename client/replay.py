"""Reading recordings back, and re-evaluating every recorded query against a table or a live server."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from ._recording import SCHEMA_NAME
from .errors import CsmError, RecordingError

__all__ = ["RecordingFile", "ReplayReport", "iter_records", "recording_files", "replay"]


@dataclass
class RecordingFile:
    """What was read from one MCAP file.

    Attributes:
        path: the file.
        records: query records read.
        truncated: the file ends early (its writer was killed); ``records`` is what was complete.
        detail: why reading stopped, for truncated files.
    """

    path: Path
    records: int = 0
    truncated: bool = False
    detail: str = ""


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


def iter_records(path: Path, status: RecordingFile | None = None) -> Iterator[dict]:
    """Yield each query record of one file, in file order.

    A file whose writer died is read up to its last complete chunk; ``status.truncated`` is then set.

    Raises:
        RecordingError: the file is not an MCAP file at all.
    """
    status = status or RecordingFile(path)
    with open(path, "rb") as f:
        try:
            for schema, _channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if schema is None or schema.name != SCHEMA_NAME:
                    continue
                try:
                    rec = json.loads(message.data)
                except ValueError as e:
                    raise RecordingError(
                        f"{path}: record at log time {message.log_time} is not JSON: {e}"
                    ) from e
                status.records += 1
                yield rec
        except (McapError, EOFError, struct.error, ValueError) as e:
            if status.records == 0 and f.tell() <= 8 and not isinstance(e, EOFError):
                raise RecordingError(f"{path}: not an MCAP recording ({e})") from e
            status.truncated = True
            status.detail = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__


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
    """

    files: list[RecordingFile] = field(default_factory=list)
    compared: int = 0
    errors_reproduced: int = 0
    errors_differ: int = 0
    skipped: int = 0
    other_table: int = 0
    max_deviation: float = 0.0
    worst: str = ""

    @property
    def truncated(self) -> list[RecordingFile]:
        """Files that ended early."""
        return [f for f in self.files if f.truncated]

    @property
    def records(self) -> int:
        """Records read."""
        return sum(f.records for f in self.files)

    def ok(self, tolerance: float) -> bool:
        """Whether every comparison was within ``tolerance`` and every recorded error was reproduced."""
        return self.max_deviation <= tolerance and self.errors_differ == 0

    def to_json(self) -> dict:
        """JSON-ready summary."""
        return {
            "files": [
                {"path": str(f.path), "records": f.records, "truncated": f.truncated, "detail": f.detail}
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
        }


def _evaluate(evaluator, rec: dict) -> dict:
    req = rec["request"]
    if rec["kind"] == "torque":
        return {"tau": evaluator.torque(req["q"], req["qd"], req["qdd"], rigid=bool(req.get("rigid", False)))}
    t = evaluator.terms(req["q"])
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
                or rec.get("kind") not in ("torque", "terms")
                or rec.get("request") is None
            ):
                report.skipped += 1
                continue
            if rec.get("checksum") != evaluator.checksum:
                report.other_table += 1
            try:
                got = _evaluate(evaluator, rec)
            except CsmError:
                if rec.get("error") is not None:
                    report.errors_reproduced += 1
                else:
                    report.errors_differ += 1
                continue
            if rec.get("error") is not None or rec.get("reply") is None:
                report.errors_differ += 1
                continue
            report.compared += 1
            for k, v in got.items():
                want = np.asarray(rec["reply"][k], dtype=np.float64)
                have = np.asarray(v, dtype=np.float64).reshape(want.shape)
                dev = float(np.max(np.abs(have - want))) if want.size else 0.0
                if dev > report.max_deviation or not report.worst:
                    report.max_deviation, report.worst = dev, f"{path.name}:{i}"
    return report
