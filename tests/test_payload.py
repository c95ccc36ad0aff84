"""Payloads and gravity vectors combined at run time, against Pinocchio with the payload in the model."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from csm.client import Client, InputError, Payload, iter_records, open_table, replay, wire
from csm.client.replay import recording_files
from csm.tablegen import build_table, load_urdf
from csm.tablegen.verify import random_gravity, random_payload, random_states, verify_payloads, with_payload
from hypothesis import HealthCheck, given, settings

from .chains import chain_table, chains
from .conftest import PUMA_URDF, TEST_DATA, exact_bound, run_cli
from .test_models import shipped_urdf


@pytest.fixture(scope="module")
def puma_payload(tmp_path_factory):
    out = tmp_path_factory.mktemp("payload") / "puma560.csm"
    build_table(load_urdf(PUMA_URDF, allow_nonphysical=True), out, workers=1, payload_link="auto")
    return out


def reference(robot, link, q, qd, qdd, payload, gravity):
    m = with_payload(robot, link, payload, gravity)
    return pin.rnea(m, m.createData(), robot.pin_q(q), qd, qdd) + robot.drives.friction(qd)


def test_puma_with_payloads_and_gravity_matches_pinocchio(puma_payload, puma_robot):
    t = open_table(puma_payload)
    assert t.payload_link["link"] == "tool0" and t.payload_link["joint_name"] == "joint_6"
    res = verify_payloads(t, puma_robot, samples=300, seed=4)
    assert np.all(res.max_abs <= exact_bound(t)), res.max_abs
    # batches too, one payload and gravity for every state
    rng = np.random.default_rng(9)
    q, qd, qdd = random_states(t, 20, seed=9)
    payload, gravity = random_payload(rng), random_gravity(rng)
    tau = t.torque(q, qd, qdd, payload=payload, gravity=gravity)
    ref = np.stack(
        [reference(puma_robot, "tool0", *s, payload, gravity) for s in zip(q, qd, qdd, strict=True)]
    )
    np.testing.assert_allclose(tau, ref, rtol=0, atol=1e-9)
    # terms: J with the payload is the payload model's mass matrix
    m = with_payload(puma_robot, "tool0", payload, gravity)
    j = pin.crba(m, m.createData(), q[0])
    full = np.triu(j) + np.triu(j, 1).T
    np.testing.assert_allclose(t.terms(q[0], payload=payload, gravity=gravity).J, full, atol=1e-12)
    g = pin.computeGeneralizedGravity(m, m.createData(), q[0])
    np.testing.assert_allclose(t.terms(q[0], payload=payload, gravity=gravity).G, g, atol=1e-11)


def test_no_payload_and_the_tables_gravity_give_the_tables_torques(puma_payload):
    t = open_table(puma_payload)
    q = np.random.default_rng(1).uniform(-2, 2, (5, 6))
    base = t.torque(q, q, q)
    np.testing.assert_allclose(
        t.torque(q, q, q, payload=Payload(0.0), gravity=t.gravity_vector), base, atol=1e-12
    )
    assert t.torque(q, q, q, gravity=None, payload=None) is not None
    np.testing.assert_array_equal(t.torque(q, q, q), base)  # the plain path is untouched, bit for bit


@pytest.mark.parametrize("urdf", ["ur5_robot.urdf", "xarm7.urdf"])
def test_held_out_arms_with_payloads_match_pinocchio(urdf, tmp_path):
    robot = load_urdf(shipped_urdf(urdf))
    out = tmp_path / "t.csm"
    rep = build_table(robot, out, workers=2, verify_samples=50, payload_link="auto", verify_payloads=5)
    t = open_table(out)
    assert t.payload_link["link"] in ("tool0", "link_eef", "link7"), t.payload_link
    res = verify_payloads(t, robot, samples=20, seed=2)
    assert np.all(res.max_abs <= exact_bound(t)), res.max_abs
    assert rep.verification.ok


@given(chains(max_joints=3))
@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_chains_with_payloads_match_pinocchio(tmp_path_factory, chain):
    robot, path = chain_table(
        tmp_path_factory, chain, verify_samples=20, payload_link="auto", verify_payloads=5
    )
    t = open_table(path)
    res = verify_payloads(t, robot, samples=30, seed=3)
    assert np.all(res.max_abs <= exact_bound(t)), res.max_abs


def test_a_named_payload_link_and_its_frame(tmp_path, puma_robot):
    out = tmp_path / "t.csm"
    build_table(puma_robot, out, workers=1, verify_samples=20, payload_link="link_5", verify_payloads=20)
    t = open_table(out)
    assert t.payload_link["link"] == "link_5" and t.payload_link["joint_name"] == "joint_5"
    info = run_cli("tablegen", "info", out)
    assert "payload link: link_5 (on joint joint_5)" in info.stdout
    r = run_cli("tablegen", "build", PUMA_URDF, "--allow-nonphysical", "-o", out, "--payload-link", "nope")
    assert r.returncode == 2 and "payload link 'nope' is not a link of 'puma560'" in r.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((-1.0,), r"payload mass -1 kg < 0"),
        ((1.0, [0, 0, 0], [-1, 0, 0, 1, 0, 1]), r"eigenvalue -1 < 0; expected positive semi-definite"),
        ((1.0, [0, 0, 0], [0.1, 0, 0, 0.1, 0, 0.5]), r"break the triangle inequality"),
        ((np.nan,), r"payload mass is nan, expected a finite number"),
        ((1.0, [0, 0]), r"centre of mass of 3"),
        # an inertia of 1e308 made the eigenvalue solver fail (LinAlgError), and the server with it
        (
            (1.0, [0, 0, 0], [1e308, 0, 0, 1e308, 0, 1e308]),
            r"payload inertia Ixx is 1e\+308 kg m\^2, expected a",
        ),
        ((2e6,), r"payload mass 2e\+06 kg, expected at most 1e\+06 kg"),
        ((1.0, [0, 0, 2e3]), r"payload com\[2\] is 2000 m, expected a magnitude of at most 1000 m"),
        ((10**400,), r"payload mass holds an integer too large for float64"),  # was an OverflowError
        ((1.0, [0, 0, 0], [0, 0, 0, 0, 0, -(10**400)]), r"payload inertia holds an integer too large"),
    ],
)
def test_non_physical_payloads_are_refused_naming_the_condition(args, message):
    with pytest.raises(InputError, match=message):
        Payload(*args)
    assert Payload(1.0, [0, 0, 0.1], [0.01, 0, 0, 0.01, 0, 0.005]).mass == 1.0  # positive control


def test_tables_without_payload_support_or_a_gravity_basis_say_so(puma_table):
    old = open_table(TEST_DATA / "tiny.csm")  # format version 1
    with pytest.raises(InputError, match="has no gravity basis \\(format version 1\\); rebuild it"):
        old.torque([0, 0], [0, 0], [0, 0], gravity=[0, 0, -9.81])
    t = open_table(puma_table)
    with pytest.raises(InputError, match="was built without payload support; rebuild it with tablegen build"):
        t.torque(np.zeros(6), np.zeros(6), np.zeros(6), payload=Payload(1.0))
    wall = t.torque(
        np.zeros(6), np.zeros(6), np.zeros(6), gravity=[9.81, 0, 0]
    )  # every new table: any gravity
    assert np.isfinite(wall).all() and not np.allclose(wall, t.torque(np.zeros(6), np.zeros(6), np.zeros(6)))


def test_payloads_over_the_wire_recorded_and_replayed(server_factory, puma_payload, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_payload], record=rec)
    t = open_table(puma_payload)
    payload = Payload(2.5, [0.0, 0.01, 0.08], [0.004, 0.0, 0.0, 0.004, 0.0, 0.002])
    wall = [0.0, -9.81, 0.0]
    q = np.random.default_rng(3).uniform(-2, 2, (4, 6))
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        np.testing.assert_array_equal(c.torque(q[0], q[0], q[0]), t.torque(q[0], q[0], q[0]))  # unchanged
        for p, g in ((payload, None), (None, wall), (payload, wall)):
            np.testing.assert_array_equal(
                c.torque(q, q, q, payload=p, gravity=g), t.torque(q, q, q, payload=p, gravity=g)
            )
            for _ in range(2):  # the second is answered in C from the combination the first one made
                np.testing.assert_array_equal(c.torque(q[1], q[1], q[1], payload=p, gravity=g),
                                              t.torque(q[1], q[1], q[1], payload=p, gravity=g))  # fmt: skip
            np.testing.assert_array_equal(
                c.terms(q, payload=p, gravity=g).C, t.terms(q, payload=p, gravity=g).C
            )
    from .conftest import raw_get

    bad = wire.encode_torque_request(q[:1], q[:1], q[:1]) + wire.encode_floats(
        np.array([1, 0, 0, 0, 0.1, 0, 0, 0.1, 0, 0.5])  # principal moments 0.1, 0.1, 0.5
    )
    ok, body, _ = raw_get(server, "csm/puma560/torque", bad, "zenoh/serialized")
    assert not ok and b"break the triangle inequality" in body
    # JSON, as by hand
    doc = {
        "q": q[0].tolist(),
        "qd": q[0].tolist(),
        "qdd": q[0].tolist(),
        "payload": payload.to_json(),
        "gravity": wall,
    }
    ok, body, _ = raw_get(server, "csm/puma560/torque", json.dumps(doc))
    assert ok, body
    np.testing.assert_array_equal(
        json.loads(body)["tau"], t.torque(q[0], q[0], q[0], payload=payload, gravity=wall)
    )
    assert server.stop() == 0
    records = list(iter_records(recording_files([rec])[0]))
    with_payload_records = [r for r in records if r["request"] and "payload" in r["request"]]
    assert with_payload_records and all(
        r["request"]["payload"] == payload.to_json() for r in with_payload_records
    )
    assert any(r["request"].get("gravity") == wall for r in records if r["request"])
    report = replay([rec], t)
    assert report.compared == len([r for r in records if r["kind"] != "info" and not r["error"]])
    assert report.max_deviation == 0.0 and report.ok(0.0)


def test_the_command_line_takes_a_payload_and_gravity(server_factory, puma_payload):
    server = server_factory([puma_payload])
    t = open_table(puma_payload)
    args = ("--connect", server.endpoint, "--no-multicast-scouting", "--robot", "puma560", "--json")
    pl = ["--payload-mass", "3", "--payload-com", "0", "0", "0.1", "--gravity", "0", "0", "-9.81"]
    pl += ["--payload-inertia", "0.01", "0", "0", "0.01", "0", "0.005"]
    r = run_cli("client", "torque", *args, "--q", "0.1", "0.2", "0.3", "0", "0", "0", *pl)
    assert r.returncode == 0, r.stderr
    q = np.array([0.1, 0.2, 0.3, 0, 0, 0])
    want = t.torque(
        q, q * 0, q * 0, payload=Payload(3, [0, 0, 0.1], [0.01, 0, 0, 0.01, 0, 0.005]), gravity=[0, 0, -9.81]
    )
    np.testing.assert_array_equal(json.loads(r.stdout)["tau"], want)
    r = run_cli("client", "torque", *args, "--q", "0", "0", "0", "0", "0", "0", "--payload-mass", "-2")
    assert r.returncode == 2 and "payload mass -2 kg < 0" in r.stderr


def test_verify_payloads_from_the_command_line(puma_payload):
    v = run_cli("tablegen", "verify", puma_payload, "--urdf", PUMA_URDF, "--payloads", "50", "--json")
    assert v.returncode == 0, v.stderr
    assert json.loads(v.stdout)["ok"] and max(json.loads(v.stdout)["max_abs"]) < 1e-9


def test_combinations_are_cached_per_payload_and_gravity(puma_payload):
    t = open_table(puma_payload)
    p, g = Payload(1.0, [0, 0, 0.05]), [0.0, 0.0, -9.81]
    v = t.variant(p, g)
    assert t.variant(p, g) is v  # the same objects: no work at all
    assert t.variant(Payload(1.0, [0, 0, 0.05]), [0.0, 0.0, -9.81]) is v  # equal values: the cached one
    for k in range(10):
        t.variant(Payload(1.0 + k), g)
    assert len(t._variants) <= 8


def synthesized(robot, t, payload, states: int, noise: float, seed: int):
    """Torques of the robot holding ``payload``, from Pinocchio, with Gaussian noise [N m]."""
    q, qd, qdd = random_states(t, states, seed=seed)
    m = with_payload(robot, t.payload_link["link"], payload, t.gravity_vector)
    d = m.createData()
    tau = np.stack(
        [pin.rnea(m, d, q[i], qd[i], qdd[i]) + robot.drives.friction(qd[i]) for i in range(states)]
    )
    return q, qd, qdd, tau + np.random.default_rng(seed).normal(0.0, noise, tau.shape)


def test_identify_recovers_a_payload_from_noisy_torques(puma_payload, puma_robot):
    t = open_table(puma_payload)
    truth = Payload(2.5, [0.02, -0.01, 0.08], [0.004, 0.0005, 0.0, 0.005, 0.0, 0.003])
    exact = t.identify_payload(*synthesized(puma_robot, t, truth, 200, 0.0, 1))
    assert exact.rank == 10 and exact.residual_rms < 1e-10 and exact.problem == ""
    np.testing.assert_allclose(exact.payload.to_vector(), truth.to_vector(), atol=1e-9)
    est = t.identify_payload(*synthesized(puma_robot, t, truth, 400, 0.5, 2))  # 0.5 N m of noise
    mass, com = est.parameters[0], est.parameters[1:4] / est.parameters[0]  # tool0 is joint_6's frame
    assert abs(mass - truth.mass) < 0.02 and np.abs(com - truth.com).max() < 0.003, (mass, com, est.problem)
    assert 0.4 < est.residual_rms < 0.6  # the noise is what is left
    # a robot holding nothing: mass near zero, and reported as not a physical body when it comes out negative
    none = t.identify_payload(*synthesized(puma_robot, t, Payload(0.0), 200, 0.0, 3))
    assert abs(none.parameters[0]) < 1e-9


def test_identify_from_the_command_line(puma_payload, puma_robot, tmp_path):
    t = open_table(puma_payload)
    held = Payload(1.2, [0.0, 0.0, 0.05], [0.002, 0, 0, 0.002, 0, 0.001])
    q, qd, qdd, tau = synthesized(puma_robot, t, held, 150, 0.01, 4)
    names = [j.name for j in t.joints]
    header = [f"{k}_{n}" for k in ("q", "qd", "qdd", "tau") for n in names]
    rows = np.hstack([q, qd, qdd, tau])
    (tmp_path / "m.csv").write_text(
        ",".join(header) + "\n" + "\n".join(",".join(map(repr, r.tolist())) for r in rows)
    )
    r = run_cli("client", "identify", tmp_path / "m.csv", "--table", puma_payload, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert abs(doc["payload"]["mass"] - 1.2) < 0.01 and doc["rank"] == 10 and doc["samples"] == 150
    (tmp_path / "bad.csv").write_text("q_joint_1\n0.1\n")
    r = run_cli("client", "identify", tmp_path / "bad.csv", "--table", puma_payload)
    assert r.returncode == 2 and "has no column 'q_joint_2'" in r.stderr


def test_grid_tables_take_a_gravity_vector_only_when_built_for_it(tmp_path):
    robot = load_urdf(TEST_DATA / "tiny.urdf")
    plain, based = tmp_path / "g.csm", tmp_path / "gb.csm"
    build_table(robot, plain, mode="grid", points=5, workers=1, verify_samples=10, tolerance=1e3)
    build_table(
        robot, based, mode="grid", points=5, workers=1, verify_samples=10, tolerance=1e3, gravity_basis=True
    )
    q = [0.3, 0.1]
    with pytest.raises(InputError, match=r"has no gravity basis \(built without --gravity-basis\)"):
        open_table(plain).torque(q, q, q, gravity=[9.81, 0, 0])
    t = open_table(based)
    np.testing.assert_allclose(t.torque(q, q, q, gravity=t.gravity_vector), t.torque(q, q, q), atol=1e-12)
    assert open_table(based).nbytes > open_table(plain).nbytes


def test_a_gravity_array_updated_in_place_is_read_anew(server_factory, puma_payload):
    t = open_table(puma_payload)
    q = np.full(6, 0.3)
    g = np.array([0.0, 0.0, -9.81])
    imu = [t.torque(q, q, q, gravity=g)]
    g[:] = [9.81, 0.0, 0.0]  # the controller's IMU array, updated in place
    imu.append(t.torque(q, q, q, gravity=g))
    np.testing.assert_allclose(imu[1], t.torque(q, q, q, gravity=[9.81, 0.0, 0.0]), atol=1e-12)
    assert not np.allclose(imu[0], imu[1])
    server = server_factory([puma_payload])
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        g[:] = [0.0, 0.0, -9.81]
        first = c.torque(q, q, q, gravity=g)
        g[:] = [9.81, 0.0, 0.0]
        np.testing.assert_array_equal(c.torque(q, q, q, gravity=g), t.torque(q, q, q, gravity=[9.81, 0, 0]))
        np.testing.assert_array_equal(first, t.torque(q, q, q, gravity=[0, 0, -9.81]))


def test_identify_from_a_simulation_log(puma_payload, tmp_path):
    from csm.client import PDController, simulate
    from csm.client.simulation import write_trajectory

    t = open_table(puma_payload)
    held = Payload(1.7, [0.01, 0.0, 0.06], [0.003, 0, 0, 0.003, 0, 0.0015])
    times = np.linspace(0, 2, 81)
    ref = 0.5 * np.sin(2 * np.pi * times[:, None] * np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.7]) + np.arange(6))
    pd = PDController.of(times, ref, kp=[400, 400, 400, 40, 40, 40], kd=[40, 40, 40, 4, 4, 4])
    traj = simulate(t, ref[0], None, pd, dt=0.002, steps=1000, payload=held)
    write_trajectory(tmp_path / "sim.mcap", traj, t.robot)
    r = run_cli("client", "identify", tmp_path / "sim.mcap", "--table", puma_payload, "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(r.stdout)
    assert doc["samples"] == 1001 and doc["rank"] == 10
    np.testing.assert_allclose(Payload.from_json(doc["payload"]).to_vector(), held.to_vector(), atol=1e-6)
    r = run_cli("client", "identify", tmp_path / "sim.mcap", "--table", puma_payload, "--topic", "/nothing")
    assert r.returncode == 2 and "no message with q, qd, qdd and tau of 6 values" in r.stderr


def test_the_kernel_and_the_numpy_reference_agree_with_a_payload(puma_payload):
    compiled, reference_ = open_table(puma_payload), open_table(puma_payload, compiled=False)
    assert compiled.evaluator == "compiled" and reference_.evaluator == "numpy"
    rng = np.random.default_rng(5)
    q, qd, qdd = random_states(compiled, 17, seed=5)
    for payload, gravity in ((random_payload(rng), None), (random_payload(rng), random_gravity(rng))):
        for rigid in (False, True):
            a = compiled.torque(q, qd, qdd, payload=payload, gravity=gravity, rigid=rigid)
            b = reference_.torque(q, qd, qdd, payload=payload, gravity=gravity, rigid=rigid)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-11)
            one = compiled.torque(q[3], qd[3], qdd[3], payload=payload, gravity=gravity, rigid=rigid)
            np.testing.assert_allclose(one, b[3], rtol=0, atol=1e-11)
        rows = np.ascontiguousarray(np.stack([q, qd, qdd], axis=1))
        v = compiled.variant(payload, gravity)
        np.testing.assert_array_equal(v.torque_rows(rows), v.torque(q, qd, qdd))
    # the payload changes the torque: the check above can fail
    assert np.abs(compiled.torque(q, qd, qdd, payload=Payload(3.0)) - compiled.torque(q, qd, qdd)).max() > 1


def test_payload_support_adds_little_to_a_table(puma_payload, puma_table):
    with_support, without = open_table(puma_payload), open_table(puma_table)
    assert with_support.kinematics and not without.kinematics
    kinematic = sum(g.values.nbytes for g in with_support.kinematics)
    assert kinematic < 0.1 * without.nbytes, (kinematic, without.nbytes)
    assert with_support.nbytes < 1.2 * without.nbytes, (with_support.nbytes, without.nbytes)


def test_a_table_with_payload_terms_of_format_3_says_to_rebuild(puma_payload):
    t = open_table(puma_payload)
    meta = {**t.meta, "version": 3, "terms": [g for g in t.meta["terms"] if g["quantity"] != "K"]}
    tensors = {g.tensor: np.array(g.values) for g in t.all_groups if g.quantity != "K"}
    old = type(t).from_arrays(meta, tensors)
    q = np.zeros(6)
    np.testing.assert_array_equal(old.torque(q, q, q), t.torque(q, q, q))  # the robot is served as before
    with pytest.raises(InputError, match=r"format version 3 .*rebuild it with tablegen build --payload-link"):
        old.torque(q, q, q, payload=Payload(1.0))


PRISMATIC_TIP = """<robot name="slider">
  <link name="base"/>
  <link name="arm"><inertial><mass value="2"/><origin xyz="0.2 0 0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial></link>
  <link name="carriage"><inertial><mass value="0.5"/><origin xyz="0 0.03 0"/>
    <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial></link>
  <joint name="turn" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="50" velocity="2"/></joint>
  <joint name="slide" type="prismatic"><parent link="arm"/><child link="carriage"/>
    <origin xyz="0.3 0 0" rpy="0.2 0 0"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-0.2" upper="0.4" effort="100" velocity="1"/></joint>
</robot>
"""


def test_a_payload_on_a_prismatic_joint_matches_pinocchio(tmp_path):
    (tmp_path / "slider.urdf").write_text(PRISMATIC_TIP)
    robot = load_urdf(tmp_path / "slider.urdf")
    out = tmp_path / "slider.csm"
    build_table(robot, out, workers=1, verify_samples=20, payload_link="auto", verify_payloads=20)
    t = open_table(out)
    assert t.payload_link["motion"] == "prismatic" and t.payload_link["link"] == "carriage"
    np.testing.assert_allclose(t.payload_link["axis"], [0.6, 0.0, 0.8], atol=1e-12)
    res = verify_payloads(t, robot, samples=50, seed=1)
    assert np.all(res.max_abs <= exact_bound(t)), res.max_abs


def test_a_gravity_vector_or_payload_that_overflows_is_refused_not_dropped(puma_payload):
    t = open_table(puma_payload)
    q = np.full(6, 0.3)
    # G combined with this vector overflows: it used to be dropped as round-off, leaving torques without G
    with pytest.raises(InputError, match=r"gravity \[1e\+308, 0.0, 0.0\] m/s\^2: G overflows float64"):
        t.torque(q, q, q, gravity=np.array([1e308, 0.0, 0.0]))
    with pytest.raises(InputError, match=r"payload mass 1e\+200 kg, expected at most 1e\+06 kg"):
        t.torque(q, q, q, payload=Payload(1e200, [1e100, 0.0, 0.0]))  # out of bounds before it could overflow
    huge = t.torque(q, q, q, gravity=np.array([1e200, 0.0, 0.0]))  # large but representable: served
    assert np.isfinite(huge).all() and np.abs(huge).max() > 1e190
    np.testing.assert_allclose(t.torque(q, q, q), t.torque(q, q, q, gravity=t.gravity_vector), atol=1e-12)


def test_python_gives_the_payload_verdicts_libcsm_is_held_to():
    """``tests/data/payloads.expected`` is what Python's Payload says of each payload there; libcsm's ctest
    (``client/native/tests/test_table.c``) requires the same verdict from ``csm_table_prepare``, word for
    word."""
    lines = (TEST_DATA / "payloads.expected").read_text().splitlines()
    cases = list(zip(lines[::2], lines[1::2], strict=True))
    assert len(cases) >= 16
    for values, said in cases:
        word, *hexes = values.split()
        v = [float.fromhex(x) for x in hexes]
        assert word == "payload" and len(v) == 10
        try:
            Payload.from_vector(v)
            got = "ok"
        except InputError as e:
            got = str(e)
        assert got == said, (v, got, said)
    assert sum(said == "ok" for _, said in cases) >= 4 and any("1e+308" in said for _, said in cases)


def test_a_payload_out_of_bounds_is_named_on_every_kind(server_factory, puma_payload):
    """An inertia of 1e308 used to make the server answer ``internal server error: LinAlgError: Eigenvalues
    did not converge`` on all 7 kinds."""
    from .conftest import raw_get

    server = server_factory([puma_payload])
    huge = np.array([1.0, 0, 0, 0, 1e308, 0, 0, 1e308, 0, 1e308])
    fine = np.array([1.0, 0, 0, 0.05, 0.01, 0, 0, 0.01, 0, 0.005])
    for kind, fields in wire.FIELDS.items():
        states = wire.encode_floats(np.full((1, len(fields), 6), 0.1))
        ok, body, _ = raw_get(
            server, f"csm/puma560/{kind}", states + wire.encode_floats(huge), "zenoh/serialized"
        )
        assert not ok and b"internal server error" not in body, (kind, body)
        assert (
            b"payload inertia Ixx is 1e+308 kg m^2, expected a magnitude of at most 1e+09 kg m^2" in body
        ), (
            kind,
            body,
        )
    doc = {"q": [0.1] * 6, "qd": [0.1] * 6, "qdd": [0.1] * 6, "payload": Payload(1.0).to_json()}
    doc["payload"]["inertia"] = [1e308, 0, 0, 1e308, 0, 1e308]
    ok, body, _ = raw_get(server, "csm/puma560/torque", json.dumps(doc))
    assert not ok and b"payload inertia Ixx is 1e+308" in body, body
    doc["payload"] = {"mass": 10**400}  # an integer past float64 was an OverflowError
    ok, body, _ = raw_get(server, "csm/puma560/torque", json.dumps(doc))
    assert not ok and b"payload mass is an integer of 401 digits, expected a number in float64 range" in body
    # positive control: a physical payload on the same query is answered
    states = wire.encode_floats(np.full((1, 3, 6), 0.1))
    ok, body, _ = raw_get(server, "csm/puma560/torque", states + wire.encode_floats(fine), "zenoh/serialized")
    assert ok, body
