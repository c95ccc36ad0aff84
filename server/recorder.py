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

from mcap.writer import CompressionType, Writer

from client._recording import MESSAGE_ENCODING, SCHEMA_BYTES, SCHEMA_ENCODING, SCHEMA_NAME, topic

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


def _plain(obj):
    # numpy arrays in records become lists here, on the recorder thread, not on the query path.
    return obj.tolist()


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
        chunk_size: MCAP chunk size [bytes].
        compression: chunk compression, `zstd`, `lz4` or `none`.
    """

    directory: Path
    rotate_bytes: int = 256 * 1024 * 1024
    rotate_seconds: float = 3600.0
    flush_seconds: float = 0.05
    queue_size: int = 100_000
    chunk_size: int = 1024 * 1024
    compression: str = "zstd"


class Recorder:
    """Writes query records to rotating MCAP files from a background thread.

    :meth:`submit` never blocks: the query path hands over a dict and returns. If the disk fills or a
    write fails, recording stops with a logged error, :attr:`status` says so, and serving goes on.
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
        if self.error is not None:
            with self._lock:
                self.dropped += 1
            return
        try:
            self._queue.put_nowait(record)
        except queue.Full:
            with self._lock:
                self.dropped += 1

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
            "error": self.error,
        }

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued, finish the file (summary and footer) and stop the thread."""
        self._stop.set()
        self._thread.join(timeout)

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
            data = json.dumps(record, separators=(",", ":"), default=_plain).encode()
            robot, kind, log_time = record["robot"], record["kind"], record["received_ns"]
            publish_time = record.get("replied_ns", log_time)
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

    def _drain(self) -> None:
        while self.error is None:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            self._write(item if isinstance(item, (dict, EncodedRecord)) else item[0](*item[1]))

    def _run(self) -> None:
        # Wake once per flush interval and write everything queued in one go: the query threads then
        # meet this thread on the GIL twenty times a second, not once per query.
        stopping = False
        while not stopping:
            stopping = self._stop.wait(self.config.flush_seconds)
            if self.error is not None:
                continue
            try:
                self._drain()
                if stopping:
                    self._finish()
                else:
                    self._flush()
            except Exception as e:
                self._fail(e)
