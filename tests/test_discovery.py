"""Discovery: liveliness tokens, client list, two tables under one robot name, servers that come and go."""

from __future__ import annotations

import contextlib
import json
import signal
import time

import numpy as np
import pytest
from csm.client import AmbiguousTableError, Client, ServiceError, list_robots, open_table

from .conftest import PUMA_URDF, TEST_DATA, RouterProcess, ServerProcess, run_cli


@pytest.fixture(scope="module")
def rigid_puma(tmp_path_factory):
    """The PUMA under its own name, built without its drive file: another table for the same robot."""
    from csm.tablegen import build_table, load_urdf

    out = tmp_path_factory.mktemp("other") / "puma560_rigid.csm"
    build_table(load_urdf(PUMA_URDF, drives=None, allow_nonphysical=True), out, workers=1, verify_samples=10)
    return out


@pytest.fixture
def router():
    r = RouterProcess()
    yield r
    r.stop()


def behind(router, *tables) -> list[ServerProcess]:
    return [
        ServerProcess(list(t), extra=["--mode", "client", "--connect", router.endpoint]).wait_ready()
        for t in tables
    ]


def client(router, **kw) -> Client:
    return Client("puma560", router.endpoint, mode="client", multicast_scouting=False, timeout=3, **kw)


def wait_until(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_list_shows_robots_tables_and_servers(router, puma_table, tmp_path):
    servers = behind(router, [puma_table], [puma_table])
    try:
        checksum = open_table(puma_table).checksum
        (robot,) = list_robots(router.endpoint, mode="client", multicast_scouting=False, timeout=2)
        assert robot.robot == "puma560" and robot.dof == 6 and not robot.conflict
        assert list(robot.tables) == [checksum] and len(robot.tables[checksum]) == 2
        ids = {s.server for s in robot.tables[checksum]}
        r = run_cli(
            "client", "list", "-e", router.endpoint, "-m", "client", "--no-multicast-scouting", "--json"
        )
        assert r.returncode == 0, r.stderr
        (doc,) = json.loads(r.stdout)
        assert doc["conflict"] is False and {s["id"] for s in doc["tables"][0]["servers"]} == ids
        with client(router) as c:
            info = c.info()["server"]
            assert info["id"] in ids and [o["id"] for o in info["others"]] == sorted(ids - {info["id"]})
            assert info["conflicts"] == [] and set(c.tables) == {checksum}
        assert list_robots(router.endpoint, robot="ur5", mode="client", multicast_scouting=False) == []
    finally:
        for s in servers:
            s.stop()


def test_two_tables_under_one_name_are_flagged_and_never_mixed(router, puma_table, rigid_puma):
    ours, theirs = open_table(puma_table), open_table(rigid_puma)
    assert ours.checksum != theirs.checksum
    first, second = behind(router, [puma_table], [rigid_puma])
    try:
        # both servers warn, whichever started first
        assert wait_until(lambda: any("another table, " + ours.checksum in line for line in second.stderr))
        assert wait_until(lambda: any("another table, " + theirs.checksum in line for line in first.stderr))
        r = run_cli("client", "list", "-e", router.endpoint, "-m", "client", "--no-multicast-scouting")
        assert r.returncode == 1 and "CONFLICT: puma560 is served with 2 tables" in r.stdout
        assert ours.checksum in r.stdout and theirs.checksum in r.stdout
        # without a pinned checksum the client refuses, naming both tables
        with pytest.raises(AmbiguousTableError, match=r"served with 2 tables.*pin one") as e:
            with client(router):  # closed, should it open: a session left open would hold the run at exit
                pass
        assert ours.checksum in str(e.value) and theirs.checksum in str(e.value)
        # pinned, every answer comes from the pinned table, for either pin
        rng = np.random.default_rng(0)
        for table in (ours, theirs):
            with client(router, checksum=table.checksum) as c:
                assert c.info()["server"]["conflicts"][0]["checksum"] != table.checksum
                for _ in range(30):
                    q, qd, qdd = rng.uniform(-1, 1, (3, 6))
                    np.testing.assert_array_equal(c.torque(q, qd, qdd), table.torque(q, qd, qdd))
                    np.testing.assert_array_equal(c.gravity(q), table.gravity(q))
                assert c.checksum == table.checksum
        # once the other server stops, the unpinned client works again
        second.stop()
        with client(router) as c:
            assert wait_until(lambda: len(c.tables) == 1)
            np.testing.assert_array_equal(c.torque(q, qd, qdd), ours.torque(q, qd, qdd))
    finally:
        first.stop()
        second.stop()


def test_the_client_sees_servers_go_and_come_back_without_querying(router, puma_table):
    a, b = behind(router, [puma_table], [puma_table])
    try:
        with client(router, retries=1) as c:
            assert wait_until(lambda: sum(len(s) for s in c.tables.values()) == 2)
            a.stop(signal.SIGKILL)
            t0 = time.monotonic()
            assert wait_until(lambda: sum(len(s) for s in c.tables.values()) == 1)
            noticed = time.monotonic() - t0
            assert noticed < 5, noticed
            q = np.zeros(6)
            c.torque(q, q, q)  # the other server answers
            b.stop(signal.SIGKILL)
            assert wait_until(lambda: not c.tables)
            t0 = time.monotonic()
            with pytest.raises(Exception, match=r"went away .* s ago") as e:
                c.torque(q, q, q)
            assert type(e.value).__name__ == "QueryTimeoutError" and time.monotonic() - t0 < 3 * c.timeout + 1
            # a server coming back is seen, and used
            back = behind(router, [puma_table])[0]
            try:
                assert wait_until(lambda: len(c.tables) == 1)
                np.testing.assert_array_equal(c.torque(q, q, q), open_table(puma_table).torque(q, q, q))
                assert c.info()["server"]["id"] == next(iter(c.tables.values()))[0].server
            finally:
                back.stop()
    finally:
        a.stop()
        b.stop()


def torque_records(directory) -> list[tuple[int, str]]:
    """(batch, key word) of each torque record a server has written to ``directory`` so far."""
    from csm.client import iter_records
    from csm.client.replay import recording_files

    if not directory.exists():
        return []
    out = []
    for f in recording_files([directory]):
        out += [(r["batch"], r["key"].split("/")[2]) for r in iter_records(f) if r["kind"] == "torque"]
    return out


def test_a_batch_spread_over_two_servers_comes_back_whole_and_in_order(router, puma_table, tmp_path):
    servers = [
        ServerProcess(
            [puma_table],
            record=tmp_path / f"rec{i}",
            extra=["--mode", "client", "--connect", router.endpoint],
        ).wait_ready()
        for i in range(2)
    ]
    table = open_table(puma_table)
    rng = np.random.default_rng(5)
    q, qd, qdd = rng.uniform(-1, 1, (3, 3001, 6))
    try:
        with client(router) as c:
            assert wait_until(lambda: sum(len(s) for s in c.tables.values()) == 2)
            np.testing.assert_array_equal(c.torque(q, qd, qdd, spread=True), table.torque(q, qd, qdd))
            np.testing.assert_array_equal(
                c.torque(q[:5], qd[:5], qdd[:5], spread=True, rigid=True),
                table.torque(q[:5], qd[:5], qdd[:5], rigid=True),
            )
            # one server gone: its share is sent again the usual way. First wait until what it answered is on
            # disk: the recorder flushes every 50 ms, but on a loaded machine its thread may run later.
            assert wait_until(lambda: len(torque_records(tmp_path / "rec0")) >= 2, timeout=30)
            servers[0].stop(signal.SIGKILL)
            np.testing.assert_array_equal(c.torque(q, qd, qdd, spread=True), table.torque(q, qd, qdd))
    finally:
        for s in servers:
            s.stop()
    shares = {i: torque_records(tmp_path / f"rec{i}") for i in range(2)}
    assert sorted(b for b, _ in shares[0] + shares[1])[:2] == [2, 3]  # the five rigid states, in two shares
    assert (1500, "server") in shares[0] + shares[1] and (1501, "server") in shares[0] + shares[1]


def test_a_csm_server_in_router_mode_routes_for_the_others(puma_table):
    hub = ServerProcess([TEST_DATA / "tiny.csm"], extra=["--mode", "router"]).wait_ready()
    other = ServerProcess([puma_table], extra=["--mode", "client", "--connect", hub.endpoint]).wait_ready()
    try:
        listed = list_robots(hub.endpoint, mode="client", multicast_scouting=False, timeout=2)
        assert [(r.robot, len(r.tables)) for r in listed] == [("puma560", 1), ("tiny", 1)]
        with Client("puma560", hub.endpoint, mode="client", multicast_scouting=False, timeout=3) as c:
            q = np.full(6, 0.2)
            np.testing.assert_array_equal(c.torque(q, q, q), open_table(puma_table).torque(q, q, q))
    finally:
        other.stop()
        hub.stop()


def test_a_client_never_closed_does_not_hold_the_interpreter_at_exit(server_factory, puma_table):
    import subprocess
    import sys

    from .conftest import ROOT

    server = server_factory([puma_table])
    script = (
        "import numpy as np\n"
        "from client import Client\n"
        f"c = Client('puma560', {server.endpoint!r}, multicast_scouting=False, timeout=5)\n"
        "c.torque(np.zeros(6), np.zeros(6), np.zeros(6))\n"
        "print('leaving', flush=True)\n"
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0 and "leaving" in r.stdout, r.stderr


# -- hostile tokens --------------------------------------------------------------------------------------

TINY_DIGEST = "918a7fc6cfe09a3baa580c9a472764a1420fff32773b26f4a099ef1e7bc3a5a4"  # tests/data/tiny.csm


@contextlib.contextmanager
def tokens_declared(endpoint: str, keys):
    """A Zenoh client session of the router's that declares a liveliness token for each key, for real."""
    import zenoh
    from csm.client import zenoh_config

    with zenoh.open(zenoh_config(mode="client", connect=[endpoint], multicast_scouting=False)) as s:
        held = [s.liveliness().declare_token(k) for k in keys]
        try:
            yield s
        finally:
            if not s.is_closed():
                for t in held:
                    t.undeclare()


def tiny_behind(router) -> ServerProcess:
    return behind(router, [TEST_DATA / "tiny.csm"])[0]


def list_cli(router, *extra: str):
    return run_cli(
        "client", "list", "-e", router.endpoint, "-m", "client", "--no-multicast-scouting", *extra, timeout=60
    )


def test_malformed_tokens_are_ignored_and_counted(router):
    """Keys under csm/live that no server writes: each one used to break every new client and client list
    with a ValueError (a dof of "²" passes str.isdigit(); 5,000 digits are past int()'s limit)."""
    malformed = [
        f"csm/live/tiny/²/{TINY_DIGEST}/1f2e3d/host-1",
        f"csm/live/tiny/{'9' * 5000}/{TINY_DIGEST}/1f2e3d/host-1",
        f"csm/live/tiny/0/{TINY_DIGEST}/1f2e3d/host-1",
        f"csm/live/tiny/1025/{TINY_DIGEST}/1f2e3d/host-1",
        f"csm/live/tiny/2/{TINY_DIGEST.upper()}/1f2e3d/host-1",
        f"csm/live/tiny/2/{TINY_DIGEST[:-1]}/1f2e3d/host-1",
        f"csm/live/tiny/2/{TINY_DIGEST}/not-hex/host-1",
        f"csm/live/tiny/2/{TINY_DIGEST}/{'a' * 33}/host-1",
        f"csm/live/tiny/2/{TINY_DIGEST}/1f2e3d/host 1",
        f"csm/live/tiny/2/{TINY_DIGEST}/1f2e3d/host-1/more",
        f"csm/live/-tiny/2/{TINY_DIGEST}/1f2e3d/host-1",
    ]
    server = tiny_behind(router)
    table = open_table(TEST_DATA / "tiny.csm")
    try:
        with tokens_declared(router.endpoint, malformed):
            listed = list_robots(router.endpoint, mode="client", multicast_scouting=False, timeout=10)
            assert [(r.robot, list(r.tables)) for r in listed] == [("tiny", [table.checksum])]
            assert listed.tokens == 1 and listed.ignored == len(malformed)
            assert sorted(listed.ignored_keys) == sorted(malformed)
            r = list_cli(router, "--json", "--timeout", "10")
            assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
            assert [d["robot"] for d in json.loads(r.stdout)] == ["tiny"]
            assert f"warning: ignored {len(malformed)} key(s)" in r.stderr
            with Client("tiny", router.endpoint, mode="client", multicast_scouting=False, timeout=5) as c:
                assert wait_until(
                    lambda: c._watch.ignored == len(malformed) - 1
                )  # -tiny is another robot's key
                assert list(c.tables) == [table.checksum]
                np.testing.assert_array_equal(
                    c.torque([0.1, 0.2], [0, 0], [0, 0]), table.torque([0.1, 0.2], [0, 0], [0, 0])
                )
    finally:
        server.stop()


def test_token_fields_reach_no_listing_or_log_raw(router):
    """A host with U+202E (which reverses the text after it) and a terminal escape, and a server id with
    U+202E: they used to be printed as they were, by client list, in the client's errors and in the servers'
    warnings. Such a token is not what a server writes; it is ignored, and its key shown escaped."""
    other = "e" * 64
    hostile = [
        f"csm/live/tiny/2/{other}/1f2e3d/evil\u202e\x1b[2J-1",
        f"csm/live/tiny/2/{other}/1f\u202e2e/host-1",
    ]
    server = tiny_behind(router)
    table = open_table(TEST_DATA / "tiny.csm")
    try:
        with tokens_declared(router.endpoint, hostile):
            for fmt in ((), ("--json",)):
                r = list_cli(router, *fmt, "--timeout", "10")
                assert r.returncode == 0, r.stderr  # no conflict: neither token counts
                out = r.stdout + r.stderr
                assert "\u202e" not in out and "\x1b" not in out, out
                assert "warning: ignored 2 key(s)" in r.stderr and "evil\\u202e\\x1b[2J-1" in r.stderr
            with Client("tiny", router.endpoint, mode="client", multicast_scouting=False, timeout=5) as c:
                assert wait_until(lambda: c._watch.ignored == 2) and list(c.tables) == [table.checksum]
                c.torque([0.1, 0.2], [0, 0], [0, 0])  # not refused as ambiguous
            # the server ignored them too, and said so escaped
            assert wait_until(lambda: any("ignoring token" in line for line in server.stderr))
    finally:
        server.stop()
    log = "".join(server.stderr)
    assert "\u202e" not in log and "\x1b" not in log and "another table" not in log, log


def test_thousands_of_tokens_neither_blind_nor_stall_discovery(router):
    """2,000 tokens of made-up servers of the real table. A fresh Zenoh session takes them in slowly (Zenoh
    1.10 matches each new key against its siblings). A listing cut short by the query's timeout used to be
    printed as if it were whole, with exit 0 (without the real server, or empty); it now fails, and one given
    time lists every server. A Client used to spend time quadratic in the tokens on Zenoh's thread."""
    n = 2000
    fakes = [f"csm/live/tiny/2/{TINY_DIGEST}/{i + 1:x}/fake-{i}" for i in range(n)]
    server = tiny_behind(router)
    table = open_table(TEST_DATA / "tiny.csm")
    try:
        with tokens_declared(router.endpoint, fakes):

            def every_server() -> bool:
                try:
                    listed = list_robots(router.endpoint, mode="client", multicast_scouting=False, timeout=30)
                except ServiceError:
                    return False
                return sum(len(s) for robot in listed for s in robot.tables.values()) == n + 1

            assert wait_until(every_server, 60)  # the router has them all
            r = list_cli(router, "--json", "--timeout", "0.05")
            assert r.returncode == 2 and "is incomplete: Zenoh answered 'Timeout'" in r.stderr, (
                r.stdout,
                r.stderr,
            )
            assert "Raise the timeout" in r.stderr and r.stdout == ""
            r = list_cli(router, "--json", "--timeout", "30")
            assert r.returncode == 0, r.stderr
            ((listed_table,),) = [d["tables"] for d in json.loads(r.stdout)]
            ids = {s["id"] for s in listed_table["servers"]}
            assert listed_table["checksum"] == table.checksum and len(ids) == n + 1
            t0 = time.monotonic()
            with Client("tiny", router.endpoint, mode="client", multicast_scouting=False, timeout=10) as c:
                built = time.monotonic() - t0
                assert wait_until(lambda: sum(len(s) for s in c.tables.values()) == n + 1)
                assert c.info()["server"]["id"] in ids
                np.testing.assert_array_equal(
                    c.torque([0.1, 0.2], [0, 0], [0, 0]), table.torque([0.1, 0.2], [0, 0], [0, 0])
                )
            assert built < 10, built
    finally:
        server.stop()


def test_a_token_that_copies_a_real_servers_id_with_another_table_is_a_conflict(router):
    """A token with the real server's id and another table's checksum. The watch kept one token per server
    id, so the two tables looked like one: the conflict went unnoticed, or (once tables were counted by
    token) an unpinned client failed with an AttributeError instead of naming it."""
    server = tiny_behind(router)
    table = open_table(TEST_DATA / "tiny.csm")
    try:
        with Client("tiny", router.endpoint, mode="client", multicast_scouting=False, timeout=5) as c:
            ((real,),) = c.tables.values()
        with tokens_declared(router.endpoint, [f"csm/live/tiny/2/{'e' * 64}/{real.server}/fake-1"]):
            with pytest.raises(AmbiguousTableError, match=r"served with 2 tables") as e:
                with Client("tiny", router.endpoint, mode="client", multicast_scouting=False, timeout=5) as c:
                    assert wait_until(lambda: len(c.tables) == 2)
                    c.torque([0.1, 0.2], [0, 0], [0, 0])
            assert str(e.value).count(real.server[:8]) == 2  # the one id, under both tables
            pinned = Client(
                "tiny",
                router.endpoint,
                mode="client",
                multicast_scouting=False,
                timeout=5,
                checksum=table.checksum,
            )
            with pinned as c:  # pinned, the real table's answers are taken
                np.testing.assert_array_equal(
                    c.torque([0.1, 0.2], [0, 0], [0, 0]), table.torque([0.1, 0.2], [0, 0], [0, 0])
                )
    finally:
        server.stop()


def test_a_rogue_servers_error_text_is_shown_escaped():
    """Error replies are a peer's text as much as tokens are: one with a terminal escape, U+202E, a newline
    and bytes that are not UTF-8 used to reach the client's RemoteError and the command line as they were
    (or fail to decode)."""
    import zenoh
    from csm.client import RemoteError, zenoh_config

    from .conftest import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    meta = {"dof": 2, "joints": [{"name": "a"}, {"name": "b"}], "checksum": "sha256:" + "a" * 64}
    hostile = b"csm torque refused: \x1b[2J\xe2\x80\xae\nevil \xff"

    def answer(kind):
        def handle(query):
            with query:
                if kind == "info":
                    query.reply(f"csm/rogue/{kind}", json.dumps(meta).encode())
                else:
                    query.reply_err(hostile)

        return handle

    with zenoh.open(zenoh_config(mode="peer", listen=[ep], multicast_scouting=False)) as rogue:
        qs = [rogue.declare_queryable(f"csm/rogue/{k}", answer(k)) for k in ("torque", "info")]
        with Client("rogue", ep, multicast_scouting=False, timeout=5) as c:
            with pytest.raises(RemoteError) as e:
                c.torque([0, 0], [0, 0], [0, 0])
            with pytest.raises(RemoteError) as general:
                c.torque(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)))  # the general path
        for text in (str(e.value), str(general.value)):
            assert text == "csm torque refused: \\x1b[2J\\u202e\\x0aevil \ufffd", text
        r = run_cli(
            "client", "torque", "-e", ep, "--no-multicast-scouting", "--robot", "rogue", "--q", "0", "0"
        )
        assert r.returncode == 2 and "\\x1b[2J\\u202e\\x0aevil" in r.stderr, r.stderr
        assert "\x1b" not in r.stderr and "\u202e" not in r.stderr
        for q in qs:
            q.undeclare()


def test_a_flood_past_the_watch_bound_never_hides_another_table(router):
    """A watch follows at most max_tokens tokens (10,000 by default; 40 here, with real tokens). A flood of
    one table's tokens must not hide a server of another table that comes after it (the conflict would go
    unseen, and answers could mix), nor make a live server whose token came past the bound look gone once
    the flood is withdrawn."""
    import zenoh
    from csm.client import ServerWatch, zenoh_config

    fakes = [f"csm/live/tiny/2/{TINY_DIGEST}/{i + 1:x}/fake-{i}" for i in range(60)]
    with zenoh.open(zenoh_config(mode="client", connect=[router.endpoint], multicast_scouting=False)) as s:
        with tokens_declared(router.endpoint, fakes) as flood:
            watch = ServerWatch(s, "tiny", max_tokens=40)
            try:
                assert wait_until(lambda: watch.ignored == 20) and watch.table_count == 1
                server = tiny_behind(router)  # its token comes past the bound: not followed
                try:
                    assert wait_until(lambda: watch.ignored == 21)
                    other = flood.liveliness().declare_token(f"csm/live/tiny/2/{'e' * 64}/abc/other-1")
                    assert wait_until(lambda: watch.table_count == 2)  # another table: followed all the same
                    assert set(watch.tables) == {f"sha256:{TINY_DIGEST}", "sha256:" + "e" * 64}
                    other.undeclare()
                    assert wait_until(lambda: watch.table_count == 1)
                    flood.close()  # the flood withdrawn: the watch follows no token now, yet a server lives
                    assert wait_until(lambda: not watch.servers) and watch.alive
                    with Client(
                        "tiny", router.endpoint, mode="client", multicast_scouting=False, timeout=5
                    ) as c:
                        c.torque([0.1, 0.2], [0, 0], [0, 0])
                finally:
                    server.stop()
            finally:
                watch.close()


def test_a_short_or_malformed_checksum_is_refused_at_once(server_factory, puma_table):
    """``--checksum dbaf33bb`` (a prefix, as a listing might shorten it) used to be accepted and then never
    matched any reply: every query failed as a mismatch. A pin is the full ``sha256:<64 hex>``; anything
    else is refused before a session is opened, by the Client and the command line alike."""
    from csm.client import InputError

    server = server_factory([puma_table])
    full = open_table(puma_table).checksum
    digest = full.removeprefix("sha256:")
    for bad in (digest[:8], f"sha256:{digest[:8]}", digest, f"sha256:{digest.upper()}", f"sha256:{digest}0"):
        t0 = time.monotonic()
        with pytest.raises(InputError, match=r"not a table checksum: expected the full sha256:") as e:
            Client("puma560", server.endpoint, multicast_scouting=False, timeout=5, checksum=bad)
        assert time.monotonic() - t0 < 0.5 and repr(bad) in str(e.value)
    args = ("-e", server.endpoint, "--no-multicast-scouting", "--robot", "puma560", "--timeout", "5")
    r = run_cli("client", "torque", *args, "--q", *["0"] * 6, "--checksum", digest[:8])
    assert r.returncode == 2 and "error: checksum" in r.stderr and "full sha256:" in r.stderr, r.stderr
    r = run_cli("client", "list", *args, "--checksum", digest[:8])
    assert r.returncode == 2 and "error: checksum" in r.stderr, (r.stdout, r.stderr)
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=5, checksum=full) as c:
        assert c.checksum == full
    r = run_cli("client", "torque", *args, "--q", *["0"] * 6, "--checksum", full)
    assert r.returncode == 0 and full in r.stdout, r.stderr


def listed_servers(listing) -> dict[str, int]:
    """Robot -> how many servers a listing (``list_robots``'s, or ``csm list --json``'s) shows for it."""
    if listing and isinstance(listing[0], dict):
        return {d["robot"]: sum(len(t["servers"]) for t in d["tables"]) for d in listing}
    return {r.robot: sum(len(s) for s in r.tables.values()) for r in listing}


def test_list_sees_every_server_a_query_sees_behind_a_csm_router_in_every_mode(puma_table):
    """A csm server in router mode, a second server in peer mode and a third in client mode connected to it.
    ``csm list --connect ROUTER`` in the default peer mode used to show only the router's own table, or
    nothing, even with --timeout 6 (a one-shot liveliness query from a peer behind a router sees only the
    router's tokens), while ``csm torque`` through the same router found the peer's table."""
    hub = ServerProcess([TEST_DATA / "tiny.csm"], extra=["--mode", "router"]).wait_ready()
    peer = ServerProcess([puma_table], extra=["--mode", "peer", "--connect", hub.endpoint]).wait_ready()
    third = ServerProcess([TEST_DATA / "tiny.csm"], extra=["--mode", "client", "--connect", hub.endpoint])
    third.wait_ready()
    expected = {"puma560": 1, "tiny": 2}
    try:
        assert wait_until(
            lambda: (
                listed_servers(list_robots(hub.endpoint, mode="client", multicast_scouting=False)) == expected
            )
        )
        for mode in ("peer", "client", "peer", "peer", "peer"):  # the query alone missed some, now and then
            listed = list_robots(hub.endpoint, mode=mode, multicast_scouting=False, timeout=2)
            assert listed_servers(listed) == expected, mode
        for mode in ((), ("-m", "client")):
            r = run_cli("client", "list", "-e", hub.endpoint, "--no-multicast-scouting", *mode, "--json")
            assert r.returncode == 0, r.stderr
            assert listed_servers(json.loads(r.stdout)) == expected, (mode, r.stdout)
        args = ("-e", hub.endpoint, "--no-multicast-scouting", "--robot", "puma560", "--q", *["0.1"] * 6)
        r = run_cli("client", "torque", *args)  # through the router, as the user did
        assert r.returncode == 0 and open_table(puma_table).checksum in r.stdout, r.stderr
    finally:
        for s in (third, peer, hub):
            s.stop()


def test_list_with_nothing_found_waits_its_timeout_and_fails(router):
    """Nothing served: ``csm list`` printed "no csm server found" and exited 0 in 0.33 s, whatever
    --timeout said. It now waits the timeout for a first server, as a query does, and exits 3."""
    for extra, timeout in (((), 1.5), (("--json", "--robot", "tiny"), 1.0)):
        t0 = time.monotonic()
        r = list_cli(router, *extra, "--timeout", str(timeout))
        took = time.monotonic() - t0
        assert r.returncode == 3 and "no csm server found" in r.stderr, (r.stdout, r.stderr)
        assert took >= timeout, took
        assert r.stdout == ("[]\n" if "--json" in extra else "")
    t0 = time.monotonic()
    assert list_robots(router.endpoint, mode="peer", multicast_scouting=False, timeout=1.0) == []
    assert time.monotonic() - t0 >= 1.0
    # one server found: no waiting for the rest of the timeout
    server = tiny_behind(router)
    try:
        t0 = time.monotonic()
        assert listed_servers(
            list_robots(router.endpoint, mode="client", multicast_scouting=False, timeout=20)
        )
        assert time.monotonic() - t0 < 5
    finally:
        server.stop()


def _listening(port: int, proc, timeout: float = 30) -> None:
    """Wait until ``proc`` listens on ``port``; it must not have ended before (given up, without a server)."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"{proc.args[3]} ended before any server came: {proc.communicate()}"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on port {port}")


def test_list_without_connect_waits_for_a_server_as_a_query_does(puma_table):
    """Without --connect, ``csm list`` asked the network once, at once, and said "no csm server found" while
    ``csm torque`` started beside it waited for a server and found one. Here neither connects anywhere:
    each listens, and the server, started after them, connects to both."""
    import subprocess
    import sys

    from .conftest import ROOT, free_port

    ports = [free_port(), free_port()]
    common = ["--no-multicast-scouting", "--timeout", "30"]
    commands = [
        ["list", "--listen", f"tcp/127.0.0.1:{ports[0]}", *common, "--json"],
        # no --retries: the server connects after the client and declares its queryables one by one, and
        # the client's first query (info) waits for the info key's route, not only the torque key's
        [
            "torque",
            "--listen",
            f"tcp/127.0.0.1:{ports[1]}",
            *common,
            "--robot",
            "puma560",
            "--q",
            *["0.1"] * 6,
        ],
    ]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "csm.client", *c], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        for c in commands
    ]
    server = None
    try:
        for port, proc in zip(ports, procs, strict=True):
            _listening(port, proc)
        time.sleep(0.5)  # both wait on an open session now
        connects = [x for p in ports for x in ("--connect", f"tcp/127.0.0.1:{p}")]
        server = ServerProcess([puma_table], extra=connects).wait_ready()
        ready = time.monotonic()
        outs = [p.communicate(timeout=60) for p in procs]
        took = time.monotonic() - ready
        (listed, _), (torque, _) = outs
        assert [p.returncode for p in procs] == [0, 0], outs
        assert listed_servers(json.loads(listed)) == {"puma560": 1}
        assert open_table(puma_table).checksum.encode() in torque
        assert took < 15, took  # found, not timed out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
        if server is not None:
            server.stop()


def test_a_listing_ends_though_tokens_never_stop_coming(router):
    """A listing goes on while tokens keep coming: a session that declares a new token every 50 ms, for
    ever, must not hold it past a timeout after its query."""
    import threading

    import zenoh
    from csm.client import zenoh_config

    stop = threading.Event()

    def flood():
        with zenoh.open(
            zenoh_config(mode="client", connect=[router.endpoint], multicast_scouting=False)
        ) as s:
            held = []  # a token dropped is undeclared
            while not stop.wait(0.05) and len(held) < 1000:
                i = len(held)
                held.append(
                    s.liveliness().declare_token(f"csm/live/tiny/2/{TINY_DIGEST}/{i + 1:x}/flood-{i}")
                )
                if i % 2:
                    held[-1].undeclare()

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)
        t0 = time.monotonic()
        listed = list_robots(router.endpoint, mode="client", multicast_scouting=False, timeout=1.0)
        took = time.monotonic() - t0
        assert listed_servers(listed)["tiny"] > 0 and 1.0 <= took < 5, took
    finally:
        stop.set()
        thread.join(10)


@pytest.mark.parametrize("topology", ["peer", "router"])
def test_a_client_started_before_its_server_waits_for_every_queryable_it_asks(topology, puma_table):
    """A server that connects after the client declares its queryables one at a time. The client waited only
    for the torque key's, asked info at once, and failed with "no reply from csm/puma560/info after 0.000 s"
    (here 12 of 12 starts in peer mode, 10 of 12 behind a router); or, once the client waited for info, the
    server answered info with an internal error, its watch of the other servers not yet made (1 in 24).
    Here the client starts first, waiting on its session (listening, or connected to a router), and a real
    server (RobotService on a Zenoh session of its own) connects after it, many times over."""
    import threading

    import zenoh
    from csm.client import zenoh_config
    from csm.server.service import RobotService

    from .conftest import free_port

    table = open_table(puma_table)
    q = np.full(6, 0.1)
    router = RouterProcess() if topology == "router" else None
    failures, took = [], []
    try:
        for _ in range(12):
            if router is None:  # the client listens and the server connects to it, as csm torque --listen
                endpoint = f"tcp/127.0.0.1:{free_port()}"
                mine = zenoh_config(mode="peer", listen=[endpoint], multicast_scouting=False)
            else:
                endpoint = router.endpoint
                mine = zenoh_config(mode="client", connect=[endpoint], multicast_scouting=False)
            got: dict = {}

            def start(session, got=got):
                t0 = time.monotonic()
                try:
                    with Client("puma560", session=session, timeout=5) as c:
                        got["tau"] = c.torque(q, q, q)
                        got["terms"] = c.terms(q).J  # every kind is served once info is
                except Exception as e:  # the test's report names it
                    got["error"] = f"{type(e).__name__}: {e}"
                took.append(time.monotonic() - t0)

            with zenoh.open(mine) as session:
                thread = threading.Thread(target=start, args=(session,))
                thread.start()
                time.sleep(0.05)  # the client waits for a server now
                theirs = zenoh_config(
                    mode="peer" if router is None else "client", connect=[endpoint], multicast_scouting=False
                )
                with zenoh.open(theirs) as server_session:
                    service = RobotService(server_session, table)
                    thread.join(30)
                    service.close()
            assert not thread.is_alive()
            if "error" in got:
                failures.append(got["error"])
            else:
                np.testing.assert_array_equal(got["tau"], table.torque(q, q, q))
                np.testing.assert_array_equal(got["terms"], table.terms(q).J)
    finally:
        if router is not None:
            router.stop()
    assert not failures, f"{len(failures)} of 12 starts failed: {failures[:3]}"
    print(f"{topology}: 12 of 12 clients started before their server; slowest start {max(took) * 1e3:.0f} ms")


def test_a_query_nothing_takes_waits_its_timeout_for_a_route_and_says_why(puma_table):
    """A query that no queryable takes ends at once; it goes again once it has a route, within its timeout,
    and not in a spin when a queryable ends every query without replying. The server here is a bare Zenoh
    session serving torque and info as csm does, nothing on terms, and an inertia that ends every query."""
    import zenoh
    from csm.client import QueryTimeoutError, zenoh_config

    from .conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    info = json.dumps(open_table(puma_table).info()).encode()
    asked = []

    def answer(query):
        with query:
            query.reply(query.key_expr, info)

    def drop(query):  # ends the query without a reply
        asked.append(1)
        query.drop()

    with zenoh.open(zenoh_config(mode="peer", listen=[endpoint], multicast_scouting=False)) as s:
        held = [
            s.declare_queryable("csm/bare/torque", drop, complete=True),
            s.declare_queryable("csm/bare/info", answer, complete=True),
            s.declare_queryable("csm/bare/inertia", drop, complete=True),
        ]
        with Client("bare", endpoint, multicast_scouting=False, timeout=0.5) as c:
            assert c.dof == 6  # positive control: info answered
            q = np.zeros(6)
            t0 = time.monotonic()
            with pytest.raises(QueryTimeoutError, match=r"nothing serves csm/bare/terms"):
                c.terms(q)
            assert 0.5 <= time.monotonic() - t0 < 1.5
            asked.clear()
            t0 = time.monotonic()
            with pytest.raises(QueryTimeoutError, match="every query ended without a reply"):
                c.inertia(q)
            took = time.monotonic() - t0
            assert 0.5 <= took < 1.5 and 2 <= len(asked) <= 40, (took, len(asked))
            print(f"a queryable that ends every query: asked {len(asked)} times in {took:.2f} s")
        for h in held:
            h.undeclare()
