"""Mutual TLS and Zenoh access control, with certificates made here."""

import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from csm.client import Client, QueryTimeoutError, ServiceError, open_table

from .certs import Authority
from .conftest import ROOT, default_signals, free_port


def readme_server_config() -> str:
    """The server configuration of docs/deployment.md's Secure deployment, as written there (json5)."""
    text = (ROOT / "docs" / "deployment.md").read_text()
    section = text[text.index("## Secure deployment") :]
    return section[
        section.index("```json5\n") + len("```json5\n") : section.index("\n```", section.index("```json5"))
    ]


def server_config(tmp_path, ca, key, cert, endpoint) -> str:
    """The documented server configuration with this test's certificates and endpoint: what the test checks is
    the policy users copy."""
    conf = readme_server_config()
    for placeholder, value in (
        ('"ca.pem"', ca),
        ('"server.key.pem"', key),
        ('"server.cert.pem"', cert),
        ('"tls/0.0.0.0:7447"', endpoint),
    ):
        assert conf.count(placeholder) == 1, placeholder
        conf = conf.replace(placeholder, json.dumps(str(value)))
    path = tmp_path / "server.json5"
    path.write_text(conf)
    return str(path)


def client_config(tmp_path, name, ca, key=None, cert=None) -> str:
    tls = {"root_ca_certificate": str(ca), "verify_name_on_connect": False}
    if key:
        tls.update(connect_private_key=str(key), connect_certificate=str(cert), enable_mtls=True)
    conf = {
        "mode": "client",  # as the docs say: a peer would also take what other peers send it directly
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
    }
    path = tmp_path / f"{name}.json5"
    path.write_text(json.dumps(conf))
    return str(path)


@pytest.fixture
def secure_server(tmp_path, puma_table):
    ca = Authority(tmp_path, "csm-test-ca")
    key, cert = ca.issue("csm-server")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = server_config(tmp_path, ca.path, key, cert, endpoint)
    proc = subprocess.Popen(
        [sys.executable, "-m", "csm.server", str(puma_table), "--config", conf],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    line = proc.stdout.readline()
    assert line.startswith("ready"), proc.stderr.read() if proc.poll() is not None else line
    yield ca, endpoint
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(15)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()


def test_a_client_with_a_valid_certificate_gets_torques_but_not_terms(secure_server, tmp_path, puma_table):
    ca, endpoint = secure_server
    key, cert = ca.issue("controller-1")
    conf = client_config(tmp_path, "controller", ca.path, key, cert)
    with Client("puma560", endpoint, config=conf, timeout=5) as c:
        q = np.full(6, 0.1)
        np.testing.assert_array_equal(c.torque(q, q, q), open_table(puma_table).torque(q, q, q))
        assert list(c.tables) == [open_table(puma_table).checksum]  # discovery works through the policy
        c.timeout = 0.5
        with pytest.raises(QueryTimeoutError):
            c.terms(q)


def test_an_auditor_may_read_terms(secure_server, tmp_path):
    ca, endpoint = secure_server
    key, cert = ca.issue("auditor-1")
    with Client(
        "puma560", endpoint, config=client_config(tmp_path, "auditor", ca.path, key, cert), timeout=5
    ) as c:
        assert c.terms(np.zeros(6)).J.shape == (6, 6)


def test_clients_without_a_valid_certificate_cannot_query(secure_server, tmp_path):
    ca, endpoint = secure_server
    key, cert = ca.issue("controller-1")  # positive control: the server is up and a valid client gets in
    with Client(
        "puma560", endpoint, config=client_config(tmp_path, "ok", ca.path, key, cert), timeout=5
    ) as c:
        assert c.torque(np.zeros(6), np.zeros(6), np.zeros(6)).shape == (6,)
    # In client mode a refused TLS handshake ends the session at open: "cannot open Zenoh session"
    refused = r"cannot open Zenoh session|no csm server"
    with pytest.raises(ServiceError, match=refused):  # no client certificate: the handshake is refused
        Client("puma560", endpoint, config=client_config(tmp_path, "anonymous", ca.path), timeout=1.5).close()
    rogue = Authority(tmp_path, "rogue-ca")
    key, cert = rogue.issue("controller-1")  # the right name, from the wrong authority
    with pytest.raises(ServiceError, match=refused):
        Client(
            "puma560", endpoint, config=client_config(tmp_path, "rogue", ca.path, key, cert), timeout=1.5
        ).close()
    key, cert = ca.issue("stranger")  # a valid certificate whose name no policy lists
    with pytest.raises(QueryTimeoutError):  # it connects, and sees no server
        Client(
            "puma560", endpoint, config=client_config(tmp_path, "stranger", ca.path, key, cert), timeout=1.5
        ).close()


def test_only_servers_declare_tokens_and_queryables(secure_server, tmp_path, puma_table):
    """A controller or an auditor posing as a server: a token of another table (which would make every
    unpinned client refuse to query) and a queryable answering torques with the table's checksum and made-up
    values. Under the documented policy neither reaches another client; the same from a server's certificate
    does (the positive control)."""
    import time

    import zenoh
    from csm.client import list_robots, wire
    from csm.client.config import zenoh_config

    ca, endpoint = secure_server
    table = open_table(puma_table)
    conf = {
        name: client_config(tmp_path, name, ca.path, *ca.issue(name))
        for name in ("controller-1", "auditor-1", "csm-server")
    }
    fake = {}  # poser -> its made-up torque, and the queries it got
    digest = {"controller-1": "c" * 64, "auditor-1": "a" * 64, "csm-server": "e" * 64}

    def pose(name: str, session):
        tau = np.full(6, float(len(fake) + 7))
        asked = []

        def answer(query):
            asked.append(1)
            with query:
                query.reply(
                    "csm/puma560/torque", wire.encode_string(table.checksum) + wire.encode_floats(tau)
                )

        fake[name] = (tau, asked)
        return (
            session.liveliness().declare_token(
                f"csm/live/puma560/6/{digest[name]}/abcdef{len(fake)}/poser-1"
            ),
            session.declare_queryable("csm/puma560/torque", answer, complete=True),
        )

    def open_as(name: str, mode: str | None = None):
        return zenoh.open(zenoh_config(conf[name], mode, None, [endpoint], False))

    def tables_seen(session) -> set[str]:
        (robot,) = list_robots(session=session, timeout=3)
        return set(robot.tables)

    q = np.full(6, 0.3)
    state = wire.encode_floats(np.concatenate([q, q, q]))
    # the posers as peers, which listen and gossip: the most a client session can do
    with (
        open_as("controller-1", "peer") as rogue,
        open_as("auditor-1", "peer") as auditor,
        open_as("controller-1") as victim,
    ):
        held = [*pose("controller-1", rogue), *pose("auditor-1", auditor)]
        with open_as("csm-server", "peer") as server:
            held += pose("csm-server", server)
            want = {table.checksum, "sha256:" + digest["csm-server"]}
            deadline = time.monotonic() + 10
            while tables_seen(victim) != want and time.monotonic() < deadline:
                time.sleep(0.1)
            assert tables_seen(victim) == want  # the server's token is there; the posers' are not
            # every queryable on the key answers: the real server and the other server, never a poser
            answers = []
            for reply in victim.get(
                "csm/puma560/torque",
                payload=state,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=3,
            ):
                assert reply.ok is not None, reply.err.payload.to_string()
                body = memoryview(reply.ok.payload.to_bytes())
                checksum, pos = wire.decode_string(body)
                answers.append((checksum, wire.decode_floats(body, pos)[0].tolist()))
            expected = [
                (table.checksum, table.torque(q, q, q).tolist()),
                (table.checksum, fake["csm-server"][0].tolist()),
            ]
            assert sorted(answers) == sorted(expected)
            assert not fake["controller-1"][1] and not fake["auditor-1"][1]
        # once the other server has gone, an unpinned controller is not blocked by the posers' tokens
        with Client("puma560", endpoint, config=conf["controller-1"], timeout=5) as c:
            assert c.tables.keys() == {table.checksum}
            for _ in range(20):
                np.testing.assert_array_equal(c.torque(q, q, q), table.torque(q, q, q))
        assert not fake["controller-1"][1] and not fake["auditor-1"][1]
        for h in held:
            h.undeclare()
