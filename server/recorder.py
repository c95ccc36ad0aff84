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
from mcap.writer import CompressionType, Writer

from client.recording import (
    MESSAGE_ENCODING,
    SCHEMA_BYTES,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    json_array,
    topic,
)

from .errors import RecorderError

__all__ = ["EncodedRecord", "Recorder", "RecorderConfig"]

log = logging.getLogger("csm.server.recorder")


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
    in :attr:`dropped`.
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
        self.recorded = 0
        self.dropped = 0
        #: Records submitted after :meth:`close` began (counted in :attr:`dropped` too).
        self.dropped_after_close = 0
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
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="csm-recorder", daemon=True)
        self._thread.start()

    def submit(self, record) -> None:
        """Queue one record; never blocks. Dropped (and counted) if the queue is full or recording failed.

        Args:
            record: the record as a dict or an :class:`EncodedRecord`, or ``(build, args)``: ``build(*args)``
                makes one of those on the recorder thread, so that the query thread does no more than queue a
                tuple.
        """
        weight = _weight(record)
        with self._lock:  # one lock with close(): nothing is queued after the final drain
            if self.error is not None or self._closed:
                self.dropped += 1
                if self._closed and self.dropped_after_close == 0:
                    log.error("a record arrived after the recorder closed; it is counted as dropped")
                self.dropped_after_close += self._closed
                return
            if self._queued_bytes + weight > self.config.queue_bytes and self._queued_bytes:
                self.dropped += 1
                return
            try:
                self._queue.put_nowait((record, weight))
            except queue.Full:
                self.dropped += 1
                return
            self._queued_bytes += weight

    @property
    def status(self) -> dict:
        """Health of the recorder, as served in ``info``."""
        return {
            "recording": self.error is None,
            "directory": str(self.config.directory),
            "file": str(self.files[-1]) if self.files else None,
            "files": len(self.files),
            "recorded": self.recorded,
            "dropped": self.dropped,
            "queued": self._queue.qsize(),
            "queued_bytes": self._queued_bytes,
            "error": self.error,
        }

    def close(self, progress_seconds: float = 5.0) -> int:
        """Write everything queued, finish the file (summary and footer) and stop the thread.

        Waits for as long as writing takes, logging progress every ``progress_seconds`` [s]: every record
        accepted before this call is written, unless writing fails.

        Returns:
            Records lost over the recorder's life (:attr:`dropped`): queue overflow, a failed write, or
            records still queued when writing failed. Each loss is logged.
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
                self.dropped += left
            log.error("recorder: %d queued records were not written: %s", left, self.error)
        if self.dropped:
            log.error("recorder: %d records were lost (%d written)", self.dropped, self.recorded)
        return self.dropped

    # -- writer thread ---------------------------------------------------------------------------------

    def _open(self) -> None:
        self._seq += 1
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = self.config.directory / f"csm_{stamp}_{os.getpid()}_{self._seq:04d}.mcap"
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self._file = open(path, "wb")
        self._writer = Writer(
            self._file, chunk_size=self.config.chunk_size, compression=comp[self.config.compression]
        )
        self._writer.start(profile="", library="csm")
        self._schema = self._writer.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, SCHEMA_BYTES)
        self._channels = {}
        self._bytes = 0
        self._opened_at = time.monotonic()
        self.files.append(path)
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
            sequence=self.recorded & 0xFFFFFFFF,
        )
        self.recorded += 1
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

    def _fail(self, e: BaseException) -> None:
        self.error = f"recording stopped: {e}"
        log.error("%s; serving continues without recording", self.error)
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
                    log.error("record not representable: %s", e)
                    with self._lock:
                        self.dropped += 1
                    continue
            self._write(item)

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
                if stopping:
                    self._finish()
                else:
                    self._flush()
            except Exception as e:
                with self._lock:
                    self.dropped += 1  # the record being written
                self._fail(e)
