"""Mutual TLS and Zenoh access control, with certificates made here."""

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from client import Client, QueryTimeoutError, open_table

from .certs import Authority
from .conftest import ROOT, default_signals, free_port


def server_config(tmp_path, ca, key, cert, endpoint) -> str:
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(ca),
                    "listen_private_key": str(key),
                    "listen_certificate": str(cert),
                    "enable_mtls": True,
                    "verify_name_on_connect": False,
                }
            }
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {
                    "id": "torque and info",
                    "permission": "allow",
                    "flows": ["ingress", "egress"],
                    "messages": ["query", "reply", "declare_queryable"],
                    "key_exprs": ["csm/*/torque", "csm/*/info"],
                },
                {
                    "id": "everything",
                    "permission": "allow",
                    "flows": ["ingress", "egress"],
                    "messages": ["query", "reply", "declare_queryable"],
                    "key_exprs": ["csm/**"],
                },
                {
                    "id": "discovery",
                    "permission": "allow",
                    "flows": ["ingress", "egress"],
                    "messages": ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
                    "key_exprs": ["csm/live/**"],
                },
            ],
            "subjects": [
                {"id": "controllers", "cert_common_names": ["controller-1"]},
                {"id": "auditors", "cert_common_names": ["auditor-1"]},
            ],
            "policies": [
                {"rules": ["torque and info", "discovery"], "subjects": ["controllers"]},
                {"rules": ["everything", "discovery"], "subjects": ["auditors"]},
            ],
        },
    }
    path = tmp_path / "server.json5"
    path.write_text(json.dumps(conf))
    return str(path)


def client_config(tmp_path, name, ca, key=None, cert=None) -> str:
    tls = {"root_ca_certificate": str(ca), "verify_name_on_connect": False}
    if key:
        tls.update(connect_private_key=str(key), connect_certificate=str(cert), enable_mtls=True)
    conf = {
        "mode": "peer",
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
        [sys.executable, "-m", "server", str(puma_table), "--config", conf],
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
    with pytest.raises(QueryTimeoutError):  # no client certificate: the TLS handshake is refused
        Client("puma560", endpoint, config=client_config(tmp_path, "anonymous", ca.path), timeout=1.5).close()
    rogue = Authority(tmp_path, "rogue-ca")
    key, cert = rogue.issue("controller-1")  # the right name, from the wrong authority
    with pytest.raises(QueryTimeoutError):
        Client(
            "puma560", endpoint, config=client_config(tmp_path, "rogue", ca.path, key, cert), timeout=1.5
        ).close()
    key, cert = ca.issue("stranger")  # a valid certificate whose name no policy lists
    with pytest.raises(QueryTimeoutError):
        Client(
            "puma560", endpoint, config=client_config(tmp_path, "stranger", ca.path, key, cert), timeout=1.5
        ).close()
