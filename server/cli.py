"""Command line: ``csm-server TABLE [TABLE ...] [--listen ...] [--record DIR]``."""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

import zenoh
from csm.client import wire
from csm.client._cli import add_version
from csm.client.config import use_compact_runtime, zenoh_config
from csm.client.errors import ConfigError as ClientConfigError
from csm.client.errors import TableError
from csm.client.table import open_table

from .errors import ConfigError, ServerError
from .recorder import Recorder, RecorderConfig
from .service import Inflight, Limits, RobotService

__all__ = ["main", "serve"]

log = logging.getLogger("csm.server")

# Zenoh's own bound on a message it reassembles from a link [bytes], unless a configuration sets another.
_ZENOH_MAX_MESSAGE = 1 << 30
_MAX_MESSAGE_KEY = "transport/link/rx/max_message_size"
# What a query message holds beside its payload (key, selector, encoding), at most, for that bound [bytes].
_MESSAGE_HEADROOM = 64 * 1024


def parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(prog="csm-server", description="Serve csm tables over Zenoh.")
    add_version(p)
    p.add_argument("tables", nargs="+", help="table files; each is served under its robot's name")
    p.add_argument("-l", "--listen", action="append", help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("-e", "--connect", action="append", help="endpoint to connect to (a router or peer)")
    p.add_argument("-m", "--mode", choices=("peer", "client", "router"), help="Zenoh session mode (peer)")
    p.add_argument("-c", "--config", help="Zenoh json5 configuration file")
    p.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast discovery")
    p.add_argument("--record", type=Path, help="directory to record every query and reply to (MCAP)")
    p.add_argument(
        "--rotate-mb", type=float, default=256.0, help="start a new recording past this size (256)"
    )
    p.add_argument(
        "--rotate-s", type=float, default=3600.0, help="start a new recording after this long (3600)"
    )
    p.add_argument(
        "--flush-ms", type=float, default=50.0, help="hand recorded data to the OS this often (50)"
    )
    p.add_argument(
        "--max-batch", type=int, default=Limits.max_batch, help=f"states per query ({Limits.max_batch})"
    )
    p.add_argument(
        "--max-payload",
        type=int,
        default=Limits.max_payload,
        help=f"query payload bytes ({Limits.max_payload})",
    )
    p.add_argument(
        "--max-reply",
        type=int,
        default=Limits.max_reply,
        help=f"reply bytes; larger queries are refused before evaluation ({Limits.max_reply})",
    )
    p.add_argument(
        "--max-inflight-mb",
        type=float,
        default=Limits.max_inflight / 2**20,
        help="what large queries in hand may hold together [MiB]: binary ones twice their payload, JSON ones "
        f"five times; past it they are refused as busy ({Limits.max_inflight / 2**20:.0f})",
    )
    p.add_argument(
        "--record-queue-mb",
        type=float,
        default=256.0,
        help="recorder queue bound; past it records are dropped and counted (256)",
    )
    p.add_argument(
        "--mmap",
        action="store_true",
        help="memory-map tables instead of reading them into memory (for very large tables; the files "
        "must then not change while served)",
    )
    p.add_argument(
        "--info-provenance",
        action="store_true",
        help="serve the build command line and recording paths on info (withheld by default)",
    )
    p.add_argument(
        "--zenoh-runtime",
        choices=("compact", "zenoh"),
        default="compact",
        help="Zenoh's threads: compact, one worker (default), or zenoh's own default; an environment "
        "variable ZENOH_RUNTIME takes precedence",
    )
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


class StopFlag:
    """Set from a signal handler, polled by the main thread.

    A signal handler must not take locks: ``threading.Event.set`` from a handler deadlocks when the signal
    lands while the main thread holds the event's own lock inside ``wait``. A plain attribute does not.
    """

    def __init__(self) -> None:
        self.set_ = False
        self.reload = False

    def set(self) -> None:
        """Ask the server to stop (safe in a signal handler)."""
        self.set_ = True

    def ask_reload(self) -> None:
        """Ask the server to reload its tables (safe in a signal handler)."""
        self.reload = True

    def is_set(self) -> bool:
        """Whether a stop was asked for."""
        return self.set_

    def wait(self, poll: float = 0.05, on_reload=None) -> None:
        """Return once :meth:`set` was called; call ``on_reload`` whenever a reload was asked for."""
        while not self.set_:
            time.sleep(poll)
            if self.reload:
                self.reload = False
                if on_reload is not None:
                    on_reload()


def reload_tables(paths: list[str], services: list[RobotService], mmap: bool = False) -> bool:
    """Validate every table file again and switch each service to its new table, or to none at all.

    Returns:
        Whether the switch happened; if any file fails, every service keeps its table and the log says why.
    """
    fresh = []
    for path, service in zip(paths, services, strict=True):
        try:
            t = open_table(path, mmap=mmap)
        except (TableError, ClientConfigError) as e:
            log.error("reload failed, still serving %s: %s", ", ".join(s.table.checksum for s in services), e)
            return False
        if t.robot != service.table.robot:
            log.error(
                "reload failed: %s is now a table for %r, not %r; restart the server to serve another robot",
                path,
                t.robot,
                service.table.robot,
            )
            return False
        fresh.append(t)
    for service, t in zip(services, fresh, strict=True):
        old = service.swap(t)
        if old.checksum == t.checksum:
            log.info("reloaded %s: unchanged (%s)", t.robot, t.checksum)
        else:
            log.info("reloaded %s: %s -> %s", t.robot, old.checksum, t.checksum)
    return True


def serve(args: argparse.Namespace, stop: StopFlag) -> int:
    """Open tables, declare queryables, serve until ``stop`` is set, then shut down cleanly."""
    tables = []
    for path in args.tables:
        try:
            tables.append(open_table(path, mmap=args.mmap))
        except (TableError, ClientConfigError) as e:  # a bad file, or a bad CSM_KERNEL / CSM_GEN_ISA
            raise ConfigError(f"refusing to serve: {e}") from e
    names = [t.robot for t in tables]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"several tables for robot(s) {dupes}; serve one table per robot name")
    if args.max_batch < 1 or args.max_payload < 16:
        raise ConfigError(
            f"--max-batch {args.max_batch} and --max-payload {args.max_payload} must be positive"
        )
    if not args.max_inflight_mb > 0 or args.max_inflight_mb == float("inf"):
        raise ConfigError(f"--max-inflight-mb {args.max_inflight_mb} must be a positive number of MiB")
    try:
        conf = zenoh_config(
            args.config, args.mode, args.listen, args.connect, False if args.no_multicast_scouting else None
        )
    except ClientConfigError as e:
        raise ConfigError(str(e)) from e
    # Zenoh holds every message it reassembles, from every link at once, before any callback can refuse it:
    # bound each by the largest payload served, not Zenoh's 1 GiB (a larger query is dropped by Zenoh, and
    # its sender times out), unless the configuration file chose a bound.
    if json.loads(conf.get_json(_MAX_MESSAGE_KEY)) == _ZENOH_MAX_MESSAGE:
        conf.insert_json5(_MAX_MESSAGE_KEY, str(args.max_payload + _MESSAGE_HEADROOM))
    recorder = None
    if args.record:
        recorder = Recorder(
            RecorderConfig(
                args.record,
                rotate_bytes=int(args.rotate_mb * 1e6),
                rotate_seconds=args.rotate_s,
                flush_seconds=args.flush_ms / 1e3,
                queue_bytes=int(args.record_queue_mb * 1e6),
            )
        )
    if args.zenoh_runtime == "compact":
        use_compact_runtime()  # before the first session: Zenoh reads it then
    log.debug("Zenoh runtime: %s", os.environ.get("ZENOH_RUNTIME", "zenoh's default"))
    started = time.time()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        if recorder:
            recorder.close()
        raise ConfigError(f"cannot open Zenoh session: {e}") from e
    services = []
    try:
        limits = Limits(args.max_batch, args.max_payload, args.max_reply, int(args.max_inflight_mb * 2**20))
        inflight = Inflight(limits.max_inflight)  # one bound for the whole process, whatever the robots
        for t in tables:
            services.append(
                RobotService(
                    session,
                    t,
                    recorder,
                    limits,
                    lambda: {"uptime_s": round(time.time() - started, 3)},
                    provenance=args.info_provenance,
                    inflight=inflight,
                )
            )
            log.info(
                "serving %s (%s) on csm/%s/{%s,info}", t.robot, t.checksum, t.robot, ",".join(wire.FIELDS)
            )
        print(
            f"ready: serving {', '.join(names)} on {', '.join(args.listen or ['default endpoints'])}",
            flush=True,
        )
        stop.wait(on_reload=lambda: reload_tables(args.tables, services, args.mmap))
        log.info("stopping")
    finally:
        for s in services:
            s.close()
        session.close()
        lost = 0
        if recorder:
            lost = recorder.close()
            for f in recorder.files:
                if f.exists():
                    log.info("recorded %s", f)
                else:  # finished whole, then moved or deleted by someone else: the recorder lost nothing
                    log.warning("recorded %s, which is no longer there (moved or deleted since)", f)
    if lost:
        print(f"error: {lost} records were not recorded (see the log)", file=sys.stderr)
        return 3
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the server until SIGINT or SIGTERM; returns the exit status."""
    args = parser().parse_args(argv)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 <pid> dumps every thread's stack
    # Query callbacks and the recorder share the GIL: hand it over within 1 ms, not the default 5 ms.
    sys.setswitchinterval(0.001)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = StopFlag()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    signal.signal(signal.SIGHUP, lambda *_: stop.ask_reload())
    try:
        return serve(args, stop)
    except ServerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
