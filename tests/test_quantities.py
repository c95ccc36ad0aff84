"""Named quantities and forward dynamics of a table, in process, against Pinocchio."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from csm.client import InputError, Payload, open_table
from csm.tablegen import build_table, load_urdf
from csm.tablegen.verify import random_states, with_payload
from hypothesis import HealthCheck, given, settings

from .chains import chain_table, chains
from .conftest import TEST_DATA


def pinocchio_quantities(robot, q, qd):
    m, d = robot.model, robot.model.createData()
    pq = robot.pin_q(q)
    j = pin.crba(m, d, pq)
    j = np.triu(j) + np.triu(j, 1).T
    g = pin.computeGeneralizedGravity(m, d, pq)
    h = pin.nonLinearEffects(m, d, pq, qd) - g
    return j, g, h


def check_against_pinocchio(t, robot, states: int, seed: int) -> None:
    q, qd, qdd = random_states(t, states, seed=seed)
    scale = 1e-9 * np.array([max(1.0, j.effort) for j in t.joints])
    j_all, g_all, h_all = t.inertia(q), t.gravity(q), t.coriolis(q, qd)
    for s in range(states):
        j, g, h = pinocchio_quantities(robot, q[s], qd[s])
        np.testing.assert_allclose(j_all[s], j, rtol=0, atol=1e-9 * max(1.0, np.abs(j).max()))
        np.testing.assert_allclose(g_all[s], g, rtol=0, atol=scale.max())
        np.testing.assert_allclose(h_all[s], h, rtol=0, atol=scale.max())
    if t.evaluator == "compiled":  # one state: the same bits as in the batch (numpy's BLAS may differ)
        np.testing.assert_array_equal(t.inertia(q[0]), j_all[0])
    np.testing.assert_allclose(t.friction(qd), robot.drives.friction(qd))
    # forward dynamics: the rigid body against aba, and the inverse of torque with the drives
    rigid = robot.model.copy()
    rigid.armature = np.zeros(rigid.nv)
    tau = np.random.default_rng(seed).uniform(-20, 20, q.shape)
    for s in range(states):
        want = pin.aba(rigid, rigid.createData(), robot.pin_q(q[s]), qd[s], tau[s])
        got = t.accel(q[s], qd[s], tau[s], rigid=True)
        assert np.abs(got - want).max() <= 1e-9 * max(1.0, np.abs(want).max()), (got, want)
    away = np.where(np.abs(qd) < 0.05, 0.05 * np.sign(qd + 1e-12), qd)  # off the Coulomb discontinuity
    back = t.accel(q, away, t.torque(q, away, qdd))
    np.testing.assert_allclose(back, qdd, rtol=0, atol=1e-9 * max(1.0, np.abs(qdd).max()))


def test_puma_quantities_match_pinocchio(puma_table, puma_robot):
    check_against_pinocchio(open_table(puma_table), puma_robot, 100, seed=1)
    check_against_pinocchio(open_table(puma_table, compiled=False), puma_robot, 10, seed=2)


@given(chains(max_joints=4))
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_chains_quantities_match_pinocchio(tmp_path_factory, chain):
    robot, path = chain_table(tmp_path_factory, chain, verify_samples=20, verify_payloads=0)
    check_against_pinocchio(open_table(path), robot, 20, seed=3)


def test_gravity_evaluates_only_the_gravity_terms(puma_table):
    t = open_table(puma_table)
    g_only = t._only("G")
    assert {grp.quantity for grp in g_only.groups} == {"G"}
    assert g_only._plan.nnz < t._plan.nnz / 4  # a fraction of what torque evaluates
    q = np.random.default_rng(0).uniform(-2, 2, (5, 6))
    np.testing.assert_array_equal(t.gravity(q), t.terms(q).G)


def test_quantities_take_a_payload_and_gravity(tmp_path, puma_robot):
    out = tmp_path / "p.csm"
    build_table(puma_robot, out, workers=1, verify_samples=20, payload_link="auto", verify_payloads=0)
    t = open_table(out)
    payload, wall = (
        Payload(2.0, [0.0, 0.01, 0.05], [0.004, 0, 0, 0.004, 0, 0.002]),
        np.array([0.0, 9.81, 0.0]),
    )
    q, qd, _ = random_states(t, 3, seed=7)
    m = with_payload(puma_robot, "tool0", payload, wall)
    d = m.createData()
    for s in range(3):
        j = pin.crba(m, d, q[s])
        np.testing.assert_allclose(t.inertia(q[s], payload=payload), np.triu(j) + np.triu(j, 1).T, atol=1e-11)
        g = pin.computeGeneralizedGravity(m, d, q[s])
        np.testing.assert_allclose(t.gravity(q[s], payload=payload, gravity=wall), g, atol=1e-10)
        h = pin.nonLinearEffects(m, d, q[s], qd[s]) - g
        np.testing.assert_allclose(t.coriolis(q[s], qd[s], payload=payload), h, atol=1e-10)
        terms = t.terms(q[s], payload=payload, gravity=wall)
        np.testing.assert_allclose(terms.J, np.triu(j) + np.triu(j, 1).T, atol=1e-11)
        np.testing.assert_allclose(terms.G, g, atol=1e-10)
        np.testing.assert_allclose(np.einsum("ijk,j,k->i", terms.C, qd[s], qd[s]), h, atol=1e-10)
        qdd = np.random.default_rng(s).normal(size=t.dof)
        rigid = pin.rnea(m, d, q[s], qd[s], qdd)  # armature included, as the table's J
        tau = t.torque(q[s], qd[s], qdd, payload=payload, gravity=wall, rigid=True)
        np.testing.assert_allclose(tau + t.drives.armature * qdd, rigid, atol=1e-10)
        back = t.accel(
            q[s],
            qd[s],
            t.torque(q[s], qd[s], qdd, payload=payload, gravity=wall),
            payload=payload,
            gravity=wall,
        )
        np.testing.assert_allclose(back, qdd, atol=1e-9)


def test_a_singular_mass_matrix_has_no_acceleration(tmp_path):
    from .test_trust import two_link

    (tmp_path / "tip.urdf").write_text(two_link(""))  # a massless tip
    build_table(load_urdf(tmp_path / "tip.urdf"), tmp_path / "t.csm", workers=1, verify_samples=10)
    t = open_table(tmp_path / "t.csm")
    z = np.zeros(2)
    with pytest.raises(InputError, match=r"state 0: the mass matrix is not positive definite"):
        t.accel(z, z, z)
    tiny = open_table(TEST_DATA / "tiny.csm")
    assert np.isfinite(tiny.accel(z, z, [1.0, 0.5])).all()  # positive control


def test_each_quantity_over_the_wire_recorded_and_replayed(server_factory, puma_table, tmp_path):
    import json

    from csm.client import Client, RemoteError, replay

    from .conftest import raw_get, run_cli

    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    t = open_table(puma_table)
    rng = np.random.default_rng(4)
    q, qd, tau = rng.uniform(-2, 2, (3, 5, 6))
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        for one in (slice(0, 1), slice(None)):
            pick = (lambda a: a[0]) if one.stop == 1 else (lambda a: a)
            np.testing.assert_array_equal(c.inertia(pick(q)), t.inertia(pick(q)))
            np.testing.assert_array_equal(c.gravity(pick(q)), t.gravity(pick(q)))
            np.testing.assert_array_equal(c.coriolis(pick(q), pick(qd)), t.coriolis(pick(q), pick(qd)))
            np.testing.assert_array_equal(c.friction(pick(qd)), t.friction(pick(qd)))
            np.testing.assert_array_equal(
                c.accel(pick(q), pick(qd), pick(tau)), t.accel(pick(q), pick(qd), pick(tau))
            )
        np.testing.assert_array_equal(c.accel(q, qd, tau, rigid=True), t.accel(q, qd, tau, rigid=True))
        np.testing.assert_array_equal(c.gravity(q, gravity=[9.81, 0, 0]), t.gravity(q, gravity=[9.81, 0, 0]))
        with pytest.raises(RemoteError, match="unknown selector parameter 'rigid' for gravity"):
            c._get("gravity", bytes([6]) + q[0].tobytes(), None, "rigid=true")
        # one state the server's fast path cannot take goes to its general path, which names the problem
        nan = q[0].copy()
        nan[2] = np.nan
        with pytest.raises(RemoteError, match=r"gravity: .*q.*not finite|gravity: .*nan"):
            c._get("gravity", bytes([6]) + nan.tobytes(), None)
        with pytest.raises(RemoteError, match="6 float64 values, expected a positive multiple of 12"):
            c._get("coriolis", bytes([6]) + q[0].tobytes(), None)
    ok, body, _ = raw_get(
        server, "csm/puma560/coriolis", json.dumps({"q": q[0].tolist(), "qd": qd[0].tolist()})
    )
    assert ok and np.allclose(json.loads(body)["h"], t.coriolis(q[0], qd[0]), rtol=0, atol=1e-15)
    ok, body, _ = raw_get(server, "csm/puma560/inertia", json.dumps({"q": q[:2].tolist()}))
    assert ok and np.asarray(json.loads(body)["J"]).shape == (2, 6, 6)
    args = ("--connect", server.endpoint, "--no-multicast-scouting", "--robot", "puma560", "--json")
    r = run_cli(
        "client", "accel", *args, "--q", *map(str, q[0]), "--qd", *map(str, qd[0]), "--tau", *map(str, tau[0])
    )
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(json.loads(r.stdout)["qdd"], t.accel(q[0], qd[0], tau[0]))
    assert server.stop() == 0
    from csm.client import iter_records
    from csm.client.replay import recording_files

    records = [r for f in recording_files([rec]) for r in iter_records(f)]
    one = [r for r in records if r["kind"] == "accel" and r["batch"] == 1 and r["error"] is None]
    assert one and all(len(r["request"]["tau"]) == 6 and r["request"]["rigid"] is False for r in one)
    assert all(r["reply"]["qdd_shape"] == [6] for r in one)
    report = replay([rec], t)
    assert report.compared >= 14 and report.max_deviation == 0.0 and report.ok(0.0), report.to_json()
