"""A controller never goes without an answer: a deadline, and the server's table in process behind it."""

import os
import signal
import time

import numpy as np
import pytest
from csm.client import ChecksumMismatchError, Client, InputError, Payload, open_table

PAYLOAD = Payload(1.5, com=[0.0, 0.01, 0.05], inertia=[3e-3, 0.0, 0.0, 3e-3, 0.0, 1e-3])
GRAVITY = np.array([0.5, -0.3, -9.8])


def _states(table, count: int, seed: int = 7):
    rng = np.random.default_rng(seed)
    lo = np.array([max(j.lower, -np.pi) for j in table.joints])
    hi = np.array([min(j.upper, np.pi) for j in table.joints])
    n = table.dof
    return [(rng.uniform(lo, hi), rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)) for _ in range(count)]


def _stopped(server):
    """The server process stopped (SIGSTOP) in a ``with`` block, continued after it."""

    class Stopped:
        def __enter__(self):
            os.kill(server.proc.pid, signal.SIGSTOP)

        def __exit__(self, *exc):
            os.kill(server.proc.pid, signal.SIGCONT)

    return Stopped()


def test_the_local_answer_is_the_servers_to_the_bit(puma_payload_table, server_factory):
    server = server_factory([puma_payload_table])
    table = open_table(puma_payload_table)
    states = _states(table, 30)
    calls = {
        "plain": {},
        "rigid": {"rigid": True},
        "payload and gravity": {"payload": PAYLOAD, "gravity": GRAVITY},
        "payload, rigid": {"payload": PAYLOAD, "rigid": True},
    }
    with Client(
        table.robot, server.endpoint, multicast_scouting=False, timeout=5, deadline=2.0, local=table
    ) as c:
        served = {k: [c.torque(*s, **kw) for s in states] for k, kw in calls.items()}
        assert c.stats == {"server": 4 * 30, "local": 0, "late": 0, "missing": 0}
        with _stopped(server):
            c._deadline = 0.02  # the server is stopped: no need to wait two seconds a call
            local = {k: [c.torque(*s, **kw) for s in states] for k, kw in calls.items()}
            assert c.last_answer == "local"
        stats = c.stats
    # no reply within the deadline, or (once the stopped server's link is congested) none at all
    assert stats["server"] == stats["local"] == 4 * 30 == stats["late"] + stats["missing"], stats
    for k in calls:
        for a, b in zip(served[k], local[k], strict=True):
            assert a.tobytes() == b.tobytes(), k  # bit for bit, every option as the server applied it
    # and the options change the answer: the comparison sees them
    assert served["plain"][0].tobytes() != served["payload and gravity"][0].tobytes()
    assert served["plain"][0].tobytes() != served["rigid"][0].tobytes()


def test_a_1khz_loop_keeps_answering_through_a_stalled_server_and_switches_back(puma_table, server_factory):
    server = server_factory([puma_table])
    table = open_table(puma_table)
    n, dt = table.dof, 1e-3
    center = np.array([0.0, 0.8, -2.5, 0.0, 0.8, 0.0])
    ticks = 3000  # 1 s served, 1 s stalled (SIGSTOP), 1 s after SIGCONT
    who, taus, expect = [], np.empty((ticks, n)), np.empty((ticks, n))
    with Client(
        table.robot, server.endpoint, multicast_scouting=False, timeout=2, deadline=0.8e-3, local=puma_table
    ) as c:
        for _ in range(20):  # warm the path: the first queries of a session are slow
            c.torque(center, np.zeros(n), np.zeros(n))
        before = c.stats
        due = time.perf_counter()
        for k in range(ticks):
            if k == 1000:
                os.kill(server.proc.pid, signal.SIGSTOP)
            elif k == 2000:
                os.kill(server.proc.pid, signal.SIGCONT)
            t = k * dt
            q = center + 0.4 * np.sin(2 * np.pi * 0.5 * t + np.arange(n))
            qd = 0.4 * np.pi * np.cos(2 * np.pi * 0.5 * t + np.arange(n))
            qdd = np.full(n, 0.3)
            taus[k] = c.torque(q, qd, qdd)
            who.append(c.last_answer)
            expect[k] = table.torque(q, qd, qdd)
            due += dt
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        after = c.stats
    assert server.stop() == 0  # it came back and stops cleanly
    who = np.array(who)
    counts = {k: after[k] - before[k] for k in after}
    assert counts["server"] + counts["local"] == ticks  # every tick answered, by one or the other
    # while the server was stopped, the local table answered every tick (the deadline passed)
    assert np.all(who[1001:2000] == "local"), (who[1001:2000] != "local").sum()
    assert counts["late"] >= 999
    # before the stall and after it, the server answered: the client switched back
    # (on a loaded 2-core machine a share of the replies misses 0.8 ms even when the server runs: a bound
    # that is safe there, not a latency figure; see bench.closed_loop for those)
    served_before, served_after = (who[:1000] == "server").mean(), (who[-500:] == "server").mean()
    assert served_before > 0.25 and served_after > 0.25, (served_before, served_after)
    np.testing.assert_allclose(taus, expect, rtol=0, atol=1e-9 * np.abs(expect).max())


def test_a_local_table_of_another_checksum_is_refused_naming_both(
    puma_table, puma_payload_table, server_factory
):
    server = server_factory([puma_table])
    served, other = open_table(puma_table), open_table(puma_payload_table)
    assert served.checksum != other.checksum
    with pytest.raises(ChecksumMismatchError) as e:
        Client(served.robot, server.endpoint, multicast_scouting=False, timeout=5, deadline=1e-3, local=other)
    assert other.checksum in str(e.value) and served.checksum in str(e.value)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"deadline": 1e-3}, "deadline given without local"),
        ({"local": "x.csm"}, "local given without deadline"),
        ({"deadline": 0.0, "local": "x.csm"}, r"deadline 0\.0: expected a finite number of seconds > 0"),
        ({"deadline": float("nan"), "local": "x.csm"}, "deadline nan"),
        ({"deadline": 2.0, "local": None, "timeout": 1.0}, "deadline given without local"),
        ({"deadline": 1e-3, "local": 3}, "local must be a table path or a Table, got int"),
    ],
)
def test_bad_deadline_options_are_refused_before_connecting(kw, match):
    with pytest.raises(InputError, match=match):
        Client("puma560", "tcp/127.0.0.1:9", multicast_scouting=False, **kw)


def test_a_deadline_longer_than_the_timeout_is_refused(puma_table):
    with pytest.raises(InputError, match=r"deadline 2 s is longer than the timeout 1 s"):
        Client(
            "puma560",
            "tcp/127.0.0.1:9",
            multicast_scouting=False,
            timeout=1.0,
            deadline=2.0,
            local=puma_table,
        )
