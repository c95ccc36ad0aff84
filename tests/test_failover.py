"""Two servers behind one Zenoh router: kill one while a client runs; the client's retries carry it over."""

import signal
import threading
import time

import numpy as np
from csm.client import Client, QueryTimeoutError, open_table

from .conftest import RouterProcess, ServerProcess


def test_failover_behind_a_router(puma_table):
    router = RouterProcess()
    router_ep = router.endpoint
    servers = []
    try:
        for _ in range(2):
            s = ServerProcess([puma_table], extra=["--mode", "client", "--connect", router_ep])
            servers.append(s.wait_ready())
        table = open_table(puma_table)
        results = {"ok": 0, "failed": [0, 0, 0], "gaps": []}
        phase = [0]  # 0: both up, 1: one killed, 2: both killed
        stop = threading.Event()

        def run():
            with Client(
                "puma560", router_ep, mode="client", multicast_scouting=False, timeout=0.5, retries=4
            ) as c:
                last = time.monotonic()
                i = 0
                while not stop.is_set():
                    q = np.full(6, 0.001 * i)
                    try:
                        tau = c.torque(q, q, q)
                        np.testing.assert_array_equal(tau, table.torque(q, q, q))
                        results["ok"] += 1
                        now = time.monotonic()
                        if phase[0] < 2:
                            results["gaps"].append(now - last)
                        last = now
                    except QueryTimeoutError:
                        results["failed"][phase[0]] += 1
                    i += 1
                    time.sleep(0.001)
                results["retried"] = c.retried

        t = threading.Thread(target=run)
        t.start()
        time.sleep(1.5)
        servers[0].stop(signal.SIGKILL)
        phase[0] = 1
        time.sleep(1.5)
        phase[0] = 2
        servers[1].stop(signal.SIGKILL)  # now nothing serves: queries must fail, not hang
        time.sleep(3)
        stop.set()
        t.join(30)
        assert not t.is_alive()
        assert results["ok"] > 100
        assert results["failed"][:2] == [0, 0], results["failed"]
        assert results["failed"][2] > 0  # with nothing serving, queries fail within their retries
        gaps = np.array(results["gaps"])
        # One kill costs at most about one timeout; the queries themselves never fail while a server lives.
        assert gaps.max() < 1.5, gaps.max()
        print(
            f"failover: {results['ok']} ok, {results['failed']} failed per phase, "
            f"{results['retried']} retries, longest gap {gaps.max() * 1e3:.0f} ms"
        )
    finally:
        for s in servers:
            s.stop(signal.SIGKILL)
        router.stop()
