"""Recording every query and reply to MCAP, off the query path, with rotation and a flush policy."""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from csm.client.recording import (
    MESSAGE_ENCODING,
    SCHEMA_BYTES,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    json_array,
    topic,
)
from mcap.writer import CompressionType, Writer

from .errors import RecorderError

__all__ = ["EncodedRecord", "Recorder", "RecorderConfig"]

log = logging.getLogger("csm.server.recorder")

#: Why records are lost, each with what it means and, where one does, the setting that would have kept them.
LOSS_CAUSES = {
    "queue_bytes": "would have passed the queue's byte bound ({queue_mb:g} MB of JSON, --record-queue-mb); "
    "raise it, or record large batches on a server of their own",
    "queue_records": "arrived while the queue held its {queue_size:,} records: the disk is slower than the "
    "queries",
    "write_failed": "were not written: recording stopped when a write failed ({error})",
    "file_deleted": "were in recording files deleted while they were written",
    "file_truncated": "were in recording files truncated or overwritten while they were written",
    "directory_removed": "were in the files of the recording directory, which was removed",
    "not_representable": "could not be made into records",
    "after_close": "arrived after the recorder closed",
}
# How often a cause of loss that keeps happening is logged again [s].
_LOG_EVERY = 10.0
# What every MCAP file starts with.
_MAGIC = b"\x89MCAP0\r\n"
# Times the recording directory is made again, and a file opened in it, before recording stops.
_REMAKE_ATTEMPTS = 5


class EncodedRecord(NamedTuple):
    """A record already encoded as its JSON message.

    Attributes:
        robot: robot name.
        kind: ``torque``, ``terms`` or ``info``.
        received_ns: receipt of the query, ns since the Unix epoch (the message's log time).
        replied_ns: its reply, ns since the Unix epoch (the publish time).
        data: the JSON message.
    """

    robot: str
    kind: str
    received_ns: int
    replied_ns: int
    data: bytes


# Without the compiled extension, arrays are formatted this many values per call, so that no single call
# holds the GIL for long: the query threads get it back between calls (the server's switch interval is 1 ms).
_PIECE = 2048
# JSON bytes per float64 of a record, at most, for the queue's byte bound.
_JSON_PER_BYTE = 26 / 8


def _dumps(obj) -> bytes:
    """Compact JSON of a record, refusing NaN and infinity with ``ValueError``.

    Float arrays (numpy, from the query path) are formatted in C with the GIL released, or in pieces.
    """
    if isinstance(obj, dict):  # one join: each copy of a large record holds the GIL
        parts = [b"{"]
        for k, v in obj.items():
            parts += [b"," if len(parts) > 1 else b"", json.dumps(str(k)).encode(), b":", _dumps(v)]
        parts.append(b"}")
        return b"".join(parts)
    if isinstance(obj, np.ndarray):
        if json_array is not None and obj.dtype == np.float64 and obj.size:
            return json_array(np.ascontiguousarray(obj))
        if obj.size <= _PIECE or (obj.ndim == 1 and obj.size <= 4 * _PIECE):
            return json.dumps(obj.tolist(), allow_nan=False, separators=(",", ":")).encode()
        if obj.ndim == 1:
            pieces = (_dumps(obj[i : i + _PIECE])[1:-1] for i in range(0, obj.size, _PIECE))
            return b"[" + b",".join(pieces) + b"]"
        return b"[" + b",".join(_dumps(row) for row in obj) + b"]"
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _weight(record) -> int:
    """Bytes a queued record will take as JSON, about [bytes]."""
    if isinstance(record, EncodedRecord):
        return len(record.data) + 64
    if isinstance(record, dict):
        total = 512
        for part in (record.get("request"), record.get("reply")):
            if isinstance(part, dict):
                total += sum(
                    int(v.nbytes * _JSON_PER_BYTE) for v in part.values() if isinstance(v, np.ndarray)
                )
        return total
    return 1024  # a one-state record built on the recorder thread


@dataclass(frozen=True)
class RecorderConfig:
    """Recording options.

    Attributes:
        directory: where files go, named ``csm_<UTC time>_<pid>_<n>.mcap``.
        rotate_bytes: start a new file once this much (uncompressed) has been recorded into it [bytes].
        rotate_seconds: start a new file after this long [s].
        flush_seconds: how often queued records are written, the open chunk closed and handed to the OS
            [s]; bounds what a crash of the server can lose.
        queue_size: records waiting to be written; past that, records are dropped and counted.
        queue_bytes: JSON bytes waiting to be written, about; past that, records are dropped and counted
            [bytes]. Bounds the recorder's memory under large batches.
        chunk_size: MCAP chunk size [bytes].
        compression: chunk compression, `zstd`, `lz4` or `none`.
    """

    directory: Path
    rotate_bytes: int = 256 * 1024 * 1024
    rotate_seconds: float = 3600.0
    flush_seconds: float = 0.05
    queue_size: int = 100_000
    queue_bytes: int = 256 * 1024 * 1024
    chunk_size: int = 1024 * 1024
    compression: str = "zstd"


class Recorder:
    """Writes query records to rotating MCAP files from a background thread.

    :meth:`submit` never blocks: the query path hands over a dict and returns. If the disk fills or a
    write fails, recording stops with a logged error, :attr:`status` says so, and serving goes on. Every
    record that is not written (queue full, recording failed, or submitted after :meth:`close`) is counted
    in :attr:`dropped`, and by its cause in :attr:`lost` (:data:`LOSS_CAUSES`).

    The recorder checks its file and its directory once per flush interval: a file deleted while it is
    written (no name left: ``rm``, or another file moved onto its name), truncated or overwritten in place,
    or a directory removed with everything in it, loses the records written there. They are counted as lost
    (no longer in :attr:`recorded`), logged, and recording goes on in a new file (in the directory made
    again). Files finished earlier are the operator's to move or delete, unless the directory goes with them.
    """

    def __init__(self, config: RecorderConfig):
        self.config = config
        try:
            config.directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise RecorderError(f"cannot create recording directory {str(config.directory)!r}: {e}") from e
        if not os.access(config.directory, os.W_OK):
            raise RecorderError(f"recording directory {str(config.directory)!r} is not writable")
        self._queue: queue.Queue = queue.Queue(config.queue_size)
        self._lock = threading.Lock()
        #: Records written into files that still hold them.
        self.recorded = 0
        #: Records lost, all causes.
        self.dropped = 0
        #: Records lost, by cause (:data:`LOSS_CAUSES`).
        self.lost = dict.fromkeys(LOSS_CAUSES, 0)
        #: Records submitted after :meth:`close` began (counted in :attr:`dropped` too).
        self.dropped_after_close = 0
        self._logged: dict[str, tuple[float, int]] = {}  # cause -> (when it was last logged, its count then)
        #: Files whose records were lost (deleted, truncated, or in a removed directory).
        self.lost_files: list[Path] = []
        self._dir_fd = self._open_directory()
        self._dir_records = 0  # records written into files of this directory, as it is now
        self._dir_files: list[Path] = []
        self._file_records = 0  # records written into the open file
        self._file_id: tuple[int, int] | None = None  # its (device, inode)
        self._file_named = True  # whether its name is known (it may be moved while written)
        self._queued_bytes = 0
        self._closed = False
        self.error: str | None = None
        self.files: list[Path] = []
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schema = 0
        self._opened_at = 0.0
        self._seq = 0
        self._seq_number = 0  # the messages' sequence numbers
        self._writing = 0  # 1 while a record is being written
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="csm-recorder", daemon=True)
        self._thread.start()

    def _open_directory(self) -> int:
        """A descriptor of the recording directory: its link count says when it is removed."""
        return os.open(self.config.directory, os.O_RDONLY | os.O_DIRECTORY)

    def _lose(self, cause: str, count: int = 1, why: str = "") -> None:
        """Count ``count`` records lost to ``cause``; logged at once the first time, then every 10 s.

        Called with :attr:`_lock` held.
        """
        self.dropped += count
        self.lost[cause] += count
        now = time.monotonic()
        when, before = self._logged.get(cause, (None, 0))
        if why or when is None or now - when >= _LOG_EVERY:
            self._logged[cause] = (now, self.lost[cause])
            log.error(
                "recorder: %d record%s lost (%d so far for this cause): %s%s",
                self.lost[cause] - before,
                "" if self.lost[cause] - before == 1 else "s",
                self.lost[cause],
                self._cause_text(cause),
                f"; {why}" if why else "",
            )

    def _cause_text(self, cause: str) -> str:
        c = self.config
        return LOSS_CAUSES[cause].format(
            queue_mb=c.queue_bytes / 1e6, queue_size=c.queue_size, error=self.error or "no error"
        )

    def loss_report(self) -> str:
        """Every cause of loss so far, with its count and what would have kept the records, or ``""``."""
        return "; ".join(f"{n} {self._cause_text(cause)}" for cause, n in self.lost.items() if n)

    def submit(self, record) -> None:
        """Queue one record; never blocks. Dropped (and counted) if the queue is full or recording failed.

        Args:
            record: the record as a dict or an :class:`EncodedRecord`, or ``(build, args)``: ``build(*args)``
                makes one of those on the recorder thread, so that the query thread does no more than queue a
                tuple.
        """
        weight = _weight(record)
        with self._lock:  # one lock with close(): nothing is queued after the final drain
            if self._closed:
                self.dropped_after_close += 1
                self._lose("after_close")
                return
            if self.error is not None:
                self._lose("write_failed")
                return
            if self._queued_bytes + weight > self.config.queue_bytes and self._queued_bytes:
                self._lose(
                    "queue_bytes",
                    why=""
                    if self.lost["queue_bytes"]
                    else f"a record of about {weight / 1e6:.3g} MB arrived while "
                    f"{self._queued_bytes / 1e6:.3g} MB were queued",
                )
                return
            try:
                self._queue.put_nowait((record, weight))
            except queue.Full:
                self._lose("queue_records")
                return
            self._queued_bytes += weight

    @property
    def status(self) -> dict:
        """Health of the recorder, as served in ``info``."""
        files = list(self.files)  # the recorder thread may drop lost files meanwhile
        return {
            "recording": self.error is None,
            "directory": str(self.config.directory),
            "file": str(files[-1]) if files else None,
            "files": len(files),
            "recorded": self.recorded,
            "dropped": self.dropped,
            "lost": {k: v for k, v in self.lost.items() if v},
            "queued": self._queue.qsize(),
            "queued_bytes": self._queued_bytes,
            "error": self.error,
        }

    def close(self, progress_seconds: float = 5.0) -> int:
        """Write everything queued, finish the file (summary and footer) and stop the thread.

        Waits for as long as writing takes, logging progress every ``progress_seconds`` [s]: every record
        accepted before this call is written, unless writing fails.

        Returns:
            Records lost over the recorder's life (:attr:`dropped`), each cause logged with its count
            (:meth:`loss_report`).
        """
        with self._lock:
            self._closed = True
        self._stop.set()
        while self._thread.is_alive():
            self._thread.join(progress_seconds)
            if self._thread.is_alive():
                log.info("recorder: writing %d queued records before exit", self._queue.qsize())
        left = self._queue.qsize()  # only when writing failed
        if left:
            with self._lock:
                self._lose("write_failed", left, why=f"{left} were still queued")
        try:
            os.close(self._dir_fd)
        except OSError:
            pass
        if self.dropped:
            log.error(
                "recorder: %d records were lost (%d written): %s",
                self.dropped,
                self.recorded,
                self.loss_report(),
            )
        return self.dropped

    # -- writer thread ---------------------------------------------------------------------------------

    def _open(self) -> None:
        self._seq += 1
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = self.config.directory / f"csm_{stamp}_{os.getpid()}_{self._seq:04d}.mcap"
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        for attempt in range(_REMAKE_ATTEMPTS):
            try:
                self._file = open(path, "w+b")  # read too: its first bytes say if it was overwritten
                break
            except FileNotFoundError:  # the directory was removed or moved away, and not seen going yet
                if attempt == _REMAKE_ATTEMPTS - 1:
                    raise
                self._check()
                if not self.config.directory.is_dir():
                    self._remake_directory()
        st = os.fstat(self._file.fileno())
        self._file_id, self._file_records, self._file_named = (st.st_dev, st.st_ino), 0, True
        self._writer = Writer(
            self._file, chunk_size=self.config.chunk_size, compression=comp[self.config.compression]
        )
        self._writer.start(profile="", library="csm")
        self._schema = self._writer.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, SCHEMA_BYTES)
        self._channels = {}
        self._bytes = 0
        self._opened_at = time.monotonic()
        self.files.append(path)
        self._dir_files.append(path)
        log.info("recording to %s", path)

    def _finish(self) -> None:
        if self._writer is not None:
            try:
                self._writer.finish()
            finally:
                self._file.close()
                self._writer = self._file = None

    def _channel(self, robot: str, kind: str) -> int:
        key = (robot, kind)
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                topic(robot, kind), MESSAGE_ENCODING, self._schema
            )
        return self._channels[key]

    def _write(self, record: dict | EncodedRecord) -> None:
        if self._writer is None:
            self._open()
        if isinstance(record, EncodedRecord):
            robot, kind, log_time, publish_time, data = record
        else:
            robot, kind, log_time = record["robot"], record["kind"], record["received_ns"]
            publish_time = record.get("replied_ns", log_time)
            try:
                data = _dumps(record)
            except ValueError as e:  # NaN or infinity: a record is always valid JSON
                keep = {k: v for k, v in record.items() if k not in ("request", "reply")}
                keep["request"] = keep["reply"] = None
                was = f"; the query's error: {record['error']}" if record.get("error") else ""
                keep["error"] = f"record not representable as JSON: {e}{was}"
                data = _dumps(keep)
        self._writer.add_message(
            self._channel(robot, kind),
            log_time=log_time,
            data=data,
            publish_time=publish_time,
            sequence=self._seq_number & 0xFFFFFFFF,
        )
        self._seq_number += 1
        self.recorded += 1
        self._file_records += 1
        self._dir_records += 1
        # Uncompressed size: chunks sit in the writer until flushed, so the file's own size lags behind.
        self._bytes += len(data) + 64
        if (
            self._bytes >= self.config.rotate_bytes
            or time.monotonic() - self._opened_at >= self.config.rotate_seconds
        ):
            self._finish()

    def _flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()
            self._file.flush()

    def _check(self) -> None:
        """Count the records of a file deleted or truncated while it is written, or of a removed directory.

        Recording then goes on in a new file (the next record opens it), in the directory made again.
        """
        if os.fstat(self._dir_fd).st_nlink == 0:
            lost, files = self._dir_records, list(self._dir_files)
            self._abandon()
            why = (
                f"{str(self.config.directory)!r} was removed with the {len(files)} file(s) recorded into it; "
                "recording goes on in it, made again"
            )
            self._count_lost("directory_removed", lost, why)
            self._drop_files(files)
            self._remake_directory()
            return
        if self._file is None:
            return
        st = os.fstat(self._file.fileno())
        path = self.files[-1]
        # truncated: shorter than what was written, or, written again since, no longer starting as MCAP does
        if (
            st.st_nlink == 0
            or st.st_size < self._file.tell()
            or os.pread(self._file.fileno(), 8, 0) != _MAGIC
        ):
            deleted = st.st_nlink == 0
            lost = self._file_records
            self._abandon()
            self._dir_records -= lost
            what = "deleted" if deleted else "truncated or overwritten"
            why = f"{str(path)!r} was {what} while it was written; recording goes on in a new file"
            self._count_lost("file_deleted" if deleted else "file_truncated", lost, why)
            self._drop_files([path])
            return
        if self._file_named:
            try:
                at_path = os.stat(path)
                moved = (at_path.st_dev, at_path.st_ino) != self._file_id
            except FileNotFoundError:
                moved = True
            # moved: it still has a name, elsewhere; nothing is lost, and the file is named where it is now
            if moved:
                try:
                    now = Path(os.readlink(f"/proc/self/fd/{self._file.fileno()}"))
                except OSError:
                    now, self._file_named = None, False  # no way to follow it: no more looking
                log.warning(
                    "recording file %r was moved%s while it was written; nothing is lost",
                    str(path),
                    f" to {str(now)!r}" if now else "",
                )
                if now is not None:
                    self.files[-1] = self._dir_files[-1] = now

    def _count_lost(self, cause: str, count: int, why: str) -> None:
        """Records that were written, and are gone: no longer recorded, lost to ``cause``."""
        if count:
            with self._lock:
                self.recorded -= count
                self._lose(cause, count, why=why)
        else:
            log.warning("recorder: %s (no records were lost)", why)

    def _remake_directory(self) -> None:
        """Make the recording directory again (removed or moved away) and follow the new one."""
        directory = self.config.directory
        for attempt in range(_REMAKE_ATTEMPTS):
            try:
                directory.mkdir(parents=True, exist_ok=True)
                fd = self._open_directory()
                break
            except FileNotFoundError:  # removed again as soon as it was made: try again
                if attempt == _REMAKE_ATTEMPTS - 1:
                    raise OSError(
                        f"the recording directory {str(directory)!r} cannot be made again: it was removed "
                        f"each of {_REMAKE_ATTEMPTS} times it was made"
                    ) from None
            except OSError as e:
                raise OSError(f"the recording directory {str(directory)!r} cannot be made again: {e}") from e
        os.close(self._dir_fd)
        self._dir_fd = fd
        self._dir_records, self._dir_files = 0, []

    def _abandon(self) -> None:
        """Close the open file without finishing it: what it holds is lost anyway."""
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
        self._writer = self._file = None
        self._file_records, self._file_id = 0, None

    def _drop_files(self, paths: list[Path]) -> None:
        for p in paths:
            if p in self.files:
                self.files.remove(p)
            self.lost_files.append(p)

    def _fail(self, e: BaseException) -> None:
        self.error = f"recording stopped: {e}"
        log.error("%s; serving continues without recording, and every record from now on is lost", self.error)
        try:
            self._finish()
        except Exception:  # the disk is what failed; the file is as complete as it will get
            if self._file is not None:
                try:
                    self._file.close()
                except OSError:
                    pass
            self._writer = self._file = None

    def _drain(self, seconds: float | None = None) -> None:
        # Bounded in time while serving, so that a flush follows at least every flush interval even under
        # overload (what kill -9 can lose); unbounded at the end, which must write everything.
        deadline = None if seconds is None else time.monotonic() + seconds
        while self.error is None and (deadline is None or time.monotonic() < deadline):
            try:
                item, weight = self._queue.get_nowait()
            except queue.Empty:
                return
            with self._lock:
                self._queued_bytes -= weight
            if not isinstance(item, (dict, EncodedRecord)):
                try:
                    item = item[0](*item[1])
                except ValueError as e:  # one bad record is reported in its place, never stops recording
                    with self._lock:
                        self._lose("not_representable", why=str(e))
                    continue
            self._writing = 1  # lost if the write fails
            self._write(item)
            self._writing = 0

    def _run(self) -> None:
        # Wake once per flush interval and write everything queued in one go: the query threads then
        # meet this thread on the GIL twenty times a second, not once per query.
        stopping = False
        while not stopping:
            stopping = self._stop.wait(self.config.flush_seconds if self._queue.empty() else 0.0)
            if self.error is not None:
                continue
            try:
                self._drain(None if stopping else self.config.flush_seconds)
                self._flush()
                self._check()
                if stopping:
                    self._finish()
                    self._check()  # the directory, removed since
            except Exception as e:
                if self._writing:
                    with self._lock:
                        self._lose("write_failed", why=f"the record being written; {e}")
                self._writing = 0
                self._fail(e)
