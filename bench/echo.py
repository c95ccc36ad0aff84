"""A bare Zenoh queryable that answers every query with a fixed payload: the transport baseline.

python -m bench.echo --listen tcp/127.0.0.1:7450 --reply-bytes 121
"""

from __future__ import annotations

import argparse
import signal

import zenoh
from csm.client.config import zenoh_config
from csm.server.cli import StopFlag


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.echo")
    p.add_argument("--listen", required=True)
    p.add_argument("--key", default="bench/echo")
    p.add_argument("--reply-bytes", type=int, required=True)
    args = p.parse_args(argv)
    body = bytes(args.reply_bytes)
    stop = StopFlag()  # not threading.Event: setting one from a signal handler can deadlock
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    conf = zenoh_config(listen=[args.listen], multicast_scouting=False)
    with zenoh.open(conf) as session:

        def handle(query: zenoh.Query) -> None:
            with query:
                query.reply(args.key, body, encoding=zenoh.Encoding.ZENOH_SERIALIZED)

        q = session.declare_queryable(args.key, handle, complete=True)
        print("ready", flush=True)
        stop.wait()
        q.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
