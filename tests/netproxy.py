"""A userspace TCP proxy that adds latency, jitter and stalls: ``python tests/netproxy.py LISTEN TARGET``.

LISTEN and TARGET are ``host:port``. Commands on stdin, one a line:

- ``delay MS JITTER_MS``: hold every chunk MS ± JITTER_MS (uniform) in each direction, keeping order;
- ``stall MS``: forward nothing for MS, then release what was held, in order;
- ``quit``.

It prints ``ready`` once it listens, and ``ok`` after each command.
"""

from __future__ import annotations

import asyncio
import random
import sys
import time


class Faults:
    def __init__(self) -> None:
        self.delay = 0.0
        self.jitter = 0.0
        self.stalled_until = 0.0
        self.rng = random.Random(7)

    def release_time(self, previous: float) -> float:
        now = time.monotonic()
        t = now + max(0.0, self.delay + self.rng.uniform(-self.jitter, self.jitter))
        return max(t, previous, self.stalled_until)


async def pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, faults: Faults) -> None:
    queue: asyncio.Queue = asyncio.Queue()

    async def send() -> None:
        while True:
            release, data = await queue.get()
            if data is None:
                break
            while True:  # a stall that began after the chunk was scheduled holds it too
                release = max(release, faults.stalled_until)
                wait = release - time.monotonic()
                if wait <= 0:
                    break
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        writer.close()

    sender = asyncio.create_task(send())
    last = 0.0
    try:
        while data := await reader.read(65536):
            last = faults.release_time(last)
            queue.put_nowait((last, data))
    except (ConnectionError, OSError):
        pass
    queue.put_nowait((0.0, None))
    try:
        await sender
    except (ConnectionError, OSError):
        pass


async def main() -> None:
    listen, target = sys.argv[1], sys.argv[2]
    lhost, lport = listen.rsplit(":", 1)
    thost, tport = target.rsplit(":", 1)
    faults = Faults()

    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            tr, tw = await asyncio.open_connection(thost, int(tport))
        except OSError:
            w.close()
            return
        await asyncio.gather(pipe(r, tw, faults), pipe(tr, w, faults))

    server = await asyncio.start_server(handle, lhost, int(lport))
    print("ready", flush=True)
    loop = asyncio.get_running_loop()
    async with server:
        while True:
            line = await loop.run_in_executor(None, sys.stdin.readline)
            words = line.split()
            if not words or words[0] == "quit":
                break
            if words[0] == "delay":
                faults.delay, faults.jitter = float(words[1]) / 1e3, float(words[2]) / 1e3
            elif words[0] == "stall":
                faults.stalled_until = time.monotonic() + float(words[1]) / 1e3
            print("ok", flush=True)


if __name__ == "__main__":
    asyncio.run(main())
