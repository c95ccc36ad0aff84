"""Hostile and careless clients against a real server: new gravity vectors on every query, large queries
from many clients at once, and options where a query takes none."""

import threading
import time

import numpy as np
import psutil
import pytest
import zenoh
from csm.client import Client, Payload, open_table, wire
from csm.server import RobotService

from .conftest import free_port, raw_get


def _session(endpoint: str, listen: bool = False) -> zenoh.Session:
    from csm.client import zenoh_config

    if listen:
        return zenoh.open(zenoh_config(mode="peer", listen=[endpoint], multicast_scouting=False))
    return zenoh.open(zenoh_config(mode="client", connect=[endpoint], multicast_scouting=False))


def _ask(querier, payload: bytes) -> tuple[bool, bytes]:
    for r in querier.get(payload=payload, encoding=zenoh.Encoding.ZENOH_SERIALIZED):
        return (True, r.ok.payload.to_bytes()) if r.ok is not None else (False, r.err.payload.to_bytes())
    return False, b"no reply"


def _matched(querier, seconds: float = 10) -> None:
    deadline = time.monotonic() + seconds
    while not querier.matching_status.matching:
        assert time.monotonic() < deadline, "the server's queryable never became visible"
        time.sleep(0.01)


# -- a new gravity vector on every query -------------------------------------------------------------------


def test_a_new_gravity_vector_costs_no_compile(puma_payload_table):
    """G is linear in the gravity vector: a new one is a weighted sum of the unit terms, not a new plan."""
    t = open_table(puma_payload_table)
    q = np.full(6, 0.3)
    rng = np.random.default_rng(7)
    t.torque(q, q, q, gravity=[1.0, 2.0, -9.0])  # the form for all three components, made once
    p = Payload(1.5, [0.0, 0.01, 0.05])
    t.torque(q, q, q, payload=p, gravity=[1.0, 2.0, -9.0])
    costs = []
    for _ in range(60):
        g = rng.normal(size=3) * 9.81
        start = time.thread_time()
        tau = t.torque(q, q, q, gravity=g)
        t.torque(q, q, q, payload=p, gravity=g)
        t.gravity(q, gravity=g)
        costs.append(time.thread_time() - start)
        # G is exactly linear in g: the torque under g is the rigid-body torque at qdd = qd = 0 ...
        np.testing.assert_allclose(
            tau - t.torque(q, q, q, gravity=np.zeros(3)), t.gravity(q, gravity=g), atol=1e-9
        )
    # a compile of the PUMA's plan took 28 ms of CPU; three quantities under a new vector now take far less
    assert np.median(costs) < 3e-3, np.median(costs)
    assert len(t._forms) <= 8  # one form per set of nonzero components, whatever the vectors
    assert len(t._variants) <= 8


def test_a_gravity_flood_costs_the_server_little_and_leaves_others_the_fast_path(puma_payload_table):
    """One client sends a new gravity vector with every query; another holds one. The first fills nothing:
    a combination is answered in C only from its second query on, and the holder keeps its place."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    table = open_table(puma_payload_table)
    with _session(endpoint, listen=True) as server_session:
        service = RobotService(server_session, table)
        try:
            with (
                _session(endpoint) as s,
                s.declare_querier("csm/puma560/torque", timeout=10) as querier,
            ):
                _matched(querier)
                q = np.full(6, 0.3)
                held = np.array([0.0, 9.81, 0.0])
                mine = wire.encode_torque_request(q[None], q[None], q[None], None, held)
                for _ in range(3):
                    ok, body = _ask(querier, mine)
                    assert ok, body
                assert len(service._state.options) == 1  # admitted on its second query
                rng = np.random.default_rng(1)
                before = psutil.Process().cpu_times()
                for i in range(150):
                    g = rng.normal(size=3) * 9.81
                    ok, body = _ask(querier, wire.encode_torque_request(q[None], q[None], q[None], None, g))
                    assert ok, body
                    _, (tau,) = wire.decode_reply("torque", body)
                    np.testing.assert_allclose(tau, table.torque(q, q, q, gravity=g), rtol=0, atol=1e-9)
                    if i % 10 == 0:
                        assert _ask(querier, mine)[0]
                used = sum(psutil.Process().cpu_times()[:2]) - sum(before[:2])
                # each new vector used to compile a plan: 3.5 s of CPU for these 150 queries, 0.3 s now
                assert used < 1.2, used
                assert list(service._state.options) == [mine[service._state.state_len :]]
        finally:
            service.close()


# -- large queries from many clients -----------------------------------------------------------------------


def test_large_queries_in_hand_are_bounded_and_refused_by_name(server_factory, puma_table):
    """Six clients send 12 MB queries at once; what they hold in the server stays within --max-inflight-mb."""
    server = server_factory(
        [puma_table], extra=["--max-inflight-mb", "30", "--max-batch", "1000000", "--max-reply", "100000000"]
    )
    states = 12_000_000 // (8 * 18)
    blob = wire.encode_floats(np.zeros((states, 3, 6)))
    outcomes: list[str] = []
    go = threading.Barrier(6)

    def client() -> None:
        with _session(server.endpoint) as s, s.declare_querier("csm/puma560/torque", timeout=60) as querier:
            _matched(querier)
            go.wait()
            for _ in range(3):
                ok, body = _ask(querier, blob)
                outcomes.append("ok" if ok else body.decode())

    threads = [threading.Thread(target=client) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    busy = [o for o in outcomes if "server busy" in o]
    assert len(outcomes) == 18 and "ok" in outcomes, outcomes
    assert busy and all("would pass the bound of 31 MB (--max-inflight-mb)" in o for o in busy), busy
    assert set(outcomes) <= {"ok", *busy}, outcomes
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        health = c.info()["server"]
        assert health["limits"]["max_inflight"] == 30 * 2**20
        assert health["inflight"]["held"] == 0 and health["inflight"]["refused"] == len(busy)
        # one query (24 MB held: Zenoh's copy and the server's) at a time, never two
        assert 2 * len(blob) <= health["inflight"]["peak"] < 4 * len(blob), health["inflight"]


def test_queries_that_cannot_fit_the_limits_are_refused_from_their_size(server_factory, puma_table):
    server = server_factory([puma_table])  # default limits: 100,000 states, 4 MiB replies
    blob = wire.encode_floats(np.zeros((200_000, 3, 6)))  # 29 MB
    ok, body, _ = raw_get(server, "csm/puma560/torque", blob, encoding=zenoh.Encoding.ZENOH_SERIALIZED)
    assert not ok and b"holds more than 87381 states of 144 bytes" in body, body
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        assert c.info()["server"]["inflight"]["peak"] == 0  # never copied, never queued


def test_zenoh_reassembles_no_query_larger_than_max_payload(server_factory, puma_table):
    """Zenoh holds what it reassembles from every link at once, before the server sees a query: the server
    bounds each message by --max-payload, where Zenoh's own bound is 1 GiB."""
    server = server_factory([puma_table], extra=["--max-payload", "2000000"])
    proc = psutil.Process(server.proc.pid)
    idle = proc.memory_info().rss
    blob = b"\x00" * 40_000_000
    peak = [idle]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.01):
            peak.append(proc.memory_info().rss)

    outcomes: list[str] = []

    def client() -> None:
        with _session(server.endpoint) as s, s.declare_querier("csm/puma560/torque", timeout=3) as querier:
            _matched(querier)
            outcomes.append(_ask(querier, blob)[1].decode(errors="replace"))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    threads = [threading.Thread(target=client) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    done.set()
    sampler.join()
    assert outcomes == ["Timeout"] * 6, outcomes  # dropped by Zenoh: never reassembled, never answered
    assert max(peak) - idle < 60e6, (max(peak) - idle) / 1e6  # 6 x 40 MB without the bound
    ok, body, _ = raw_get(server, "csm/puma560/torque", wire.encode_floats(np.zeros(18)))
    assert ok, body  # the sessions and the server are fine


# -- options where a query takes none ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "json_extra", "named"),
    [
        ((Payload(1.0, [0.0, 0.0, 0.05]), None), {"payload": {"mass": 1.0}}, "a payload"),
        ((None, np.array([0.0, 9.81, 0.0])), {"gravity": [0.0, 9.81, 0.0]}, "a gravity vector"),
        ((Payload(2.0), np.array([0.0, 0.0, -9.81])), None, "a payload and a gravity vector"),
    ],
)
def test_friction_refuses_a_payload_or_gravity_vector(server_factory, puma_table, options, json_extra, named):
    server = server_factory([puma_table])
    qd = np.full(6, 0.5)
    expect = open_table(puma_table).friction(qd)
    ok, body, _ = raw_get(server, "csm/puma560/friction", wire.encode_floats(qd))
    assert ok and np.array_equal(wire.decode_reply("torque", body)[1][0], expect)  # without: answered
    ok, body, _ = raw_get(
        server, "csm/puma560/friction", wire.encode_floats(qd) + wire.encode_options(*options)
    )
    assert not ok and f"friction takes qd alone, got {named}".encode() in body, body
    if json_extra is not None:
        import json

        doc = json.dumps({"qd": qd.tolist(), **json_extra}).encode()
        ok, body, _ = raw_get(server, "csm/puma560/friction", doc, encoding=zenoh.Encoding.APPLICATION_JSON)
        assert not ok and f"friction takes qd alone, got {named}".encode() in body, body


def test_friction_refuses_an_all_zero_payload_too(server_factory, puma_table):
    """All zeros means no payload on the other queries; after qd it is still something friction ignores."""
    server = server_factory([puma_table])
    payload = wire.encode_floats(np.zeros(6)) + wire.encode_floats(np.zeros(10))
    ok, body, _ = raw_get(server, "csm/puma560/friction", payload)
    assert not ok and b"friction takes qd alone, got 81 bytes after qd" in body, body
