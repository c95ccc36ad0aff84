"""Simulation: the table's forward dynamics integrated, against the same integrator stepping Pinocchio."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from mcap.reader import make_reader

from client import Client, InputError, open_table
from client.simulation import PDController, SimulationError, TorqueProfile, simulate

from .chains import chain_table, chains
from .conftest import DATA, TEST_DATA, run_cli


class PinocchioDynamics:
    """Rigid-body forward dynamics from Pinocchio's aba, one state at a time, batched like Table.accel."""

    def __init__(self, robot):
        self.robot = robot
        self.model = robot.model.copy()
        self.model.armature = np.zeros(self.model.nv)
        self.data = self.model.createData()

    def accel(self, q, qd, tau, rigid):
        assert rigid
        return np.stack(
            [
                pin.aba(self.model, self.data, self.robot.pin_q(q[b]), qd[b], tau[b]).copy()
                for b in range(q.shape[0])
            ]
        )


def tracking(table, n: int, seconds: float = 1.0, gravity=None, hz: float = 4.0, rigid=True) -> PDController:
    t = np.linspace(0.0, seconds, 51)
    lo, hi = np.array([j.lower for j in table.joints]), np.array([j.upper for j in table.joints])
    mid, amp = (lo + hi) / 2, np.minimum(0.25 * (hi - lo), 0.4)
    q_ref = mid + amp * np.sin(2 * np.pi * t[:, None] / seconds + np.arange(n))
    # gains for a 4 Hz, critically damped joint on the rigid body's own inertia: stable at the steps used
    inertia = np.diag(table.inertia(mid)) - (table.drives.armature if rigid else 0.0)
    w = 2 * np.pi * hz
    return PDController.of(t, q_ref, kp=w**2 * inertia, kd=2 * w * inertia, gravity=gravity)


def start(table, seed: int):
    rng = np.random.default_rng(seed)
    lo, hi = np.array([j.lower for j in table.joints]), np.array([j.upper for j in table.joints])
    mid = (lo + hi) / 2
    return mid + rng.uniform(-0.1, 0.1, table.dof), rng.uniform(-0.5, 0.5, table.dof)


def worst_relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_the_integrator_on_the_table_follows_it_on_pinocchio_aba(puma_table, puma_robot, method):
    t = open_table(puma_table)
    pin_dyn = PinocchioDynamics(puma_robot)
    controller = tracking(t, t.dof, gravity=lambda q: t.gravity(q))
    q0, qd0 = start(t, 1)
    kw = {"dt": 0.002, "steps": 250, "method": method, "rigid": True}
    ours = simulate(t, q0, qd0, controller, **kw)
    theirs = simulate(pin_dyn, q0, qd0, controller, **kw)
    assert ours.q.shape == (251, 6) and np.ptp(ours.q, axis=0).min() > 0.05  # it moved
    # every node of the whole trajectory
    for name in ("q", "qd", "qdd"):
        assert worst_relative(getattr(ours, name), getattr(theirs, name)) <= 1e-9, name
    # and each step from the same state
    for k in range(0, 250, 25):
        one = simulate(
            t,
            theirs.q[k],
            theirs.qd[k],
            controller,
            dt=0.002,
            steps=1,
            method=method,
            t0=theirs.t[k],
            rigid=True,
        )
        assert worst_relative(one.q[1], theirs.q[k + 1]) <= 1e-9
        assert worst_relative(one.qd[1], theirs.qd[k + 1]) <= 1e-9


@given(chains(max_joints=5))
@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_chains_simulate_as_pinocchio_does(tmp_path_factory, chain):
    robot, path = chain_table(tmp_path_factory, chain, verify_samples=10, verify_payloads=0)
    t = open_table(path)
    q0, qd0 = start(t, 2)
    controller = tracking(t, t.dof, seconds=0.2)
    kw = {"dt": 0.001, "steps": 60, "method": "rk4", "rigid": True}
    try:
        ours = simulate(t, q0, qd0, controller, **kw)
    except SimulationError as e:  # a light chain can swing out of its table's range: compare what ran
        ours = e.trajectory
        kw["steps"] = len(ours.t) - 1
    theirs = simulate(PinocchioDynamics(robot), q0, qd0, controller, **kw)
    assert len(ours.t) > 1
    assert worst_relative(ours.q, theirs.q) <= 1e-9 and worst_relative(ours.qd, theirs.qd) <= 1e-9


def test_with_drives_a_pd_controller_tracks_its_reference(puma_table):
    t = open_table(puma_table)
    controller = tracking(t, t.dof, gravity=lambda q: t.gravity(q), hz=10.0, rigid=False)
    traj = simulate(t, controller.q_ref[0], controller.qd_ref[0], controller, dt=0.001, steps=1000)
    ref = np.stack([np.interp(traj.t, controller.t, controller.q_ref[:, j]) for j in range(t.dof)], 1)
    assert np.abs(traj.q - ref).max() < 0.03  # PD with gravity compensation, friction and rotor inertia
    open_loop = simulate(
        t, controller.q_ref[0], np.zeros(6), TorqueProfile.of([0], np.zeros((1, 6))), dt=0.001, steps=100
    )
    assert np.abs(open_loop.q[-1] - open_loop.q[0]).max() > 1e-3  # gravity acts: the test can fail


def test_leaving_the_table_range_stops_with_the_time_and_keeps_the_trajectory():
    t = open_table(TEST_DATA / "tiny.csm")  # its slide is valid on [-0.1, 0.3] m
    push = TorqueProfile.of([0.0], [[0.0, 40.0]])
    with pytest.raises(SimulationError, match=r"stopped at t=0\.\d+ s \(step \d+ of 2000\).*'slide'") as e:
        simulate(t, [0.0, 0.1], None, push, dt=0.001, steps=2000)
    part = e.value.trajectory
    assert 1 < len(part.t) < 2001 and np.isfinite(part.q).all()
    assert part.q[-1, 1] > 0.25  # it got near the limit


def test_bad_simulation_inputs_are_named(puma_table):
    t = open_table(puma_table)
    zero = TorqueProfile.of([0.0], np.zeros((1, 6)))
    with pytest.raises(InputError, match="method 'verlet'"):
        simulate(t, np.zeros(6), None, zero, dt=0.001, steps=1, method="verlet")
    with pytest.raises(InputError, match=r"dt=-0\.1"):
        simulate(t, np.zeros(6), None, zero, dt=-0.1, steps=1)
    with pytest.raises(InputError, match=r"t\[2\]=0.1 <= t\[1\]=0.2"):
        TorqueProfile.of([0.0, 0.2, 0.1], np.zeros((3, 6)))
    with pytest.raises(InputError, match="kd="):
        PDController.of([0.0], np.zeros((1, 6)), kp=1.0, kd=-1.0)


def _track_csv(path, table, seconds=0.3):
    c = tracking(table, table.dof, seconds)
    header = "t," + ",".join(f"q_{n}" for n in table.joint_names)
    np.savetxt(path, np.column_stack([c.t, c.q_ref]), delimiter=",", header=header, comments="")
    return c


def test_simulate_cli_writes_a_plottable_mcap_and_a_png(puma_table, tmp_path):
    t = open_table(puma_table)
    _track_csv(tmp_path / "ref.csv", t)
    out, png = tmp_path / "sim.mcap", tmp_path / "sim.png"
    r = run_cli(
        "client",
        "simulate",
        "--table",
        puma_table,
        "--duration",
        "0.3",
        "--dt",
        "0.002",
        "--track-csv",
        tmp_path / "ref.csv",
        "--gravity-compensation",
        "--mcap",
        out,
        "--png",
        png,
        "--json",
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["steps_done"] == 150 and summary["topics"] == ["/csm/puma560/simulation"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out, "rb") as f:
        reader = make_reader(f)
        docs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/csm/puma560/simulation"])]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(docs) == 151 and meta["csm.simulation"]["method"] == "rk4"
    assert all(
        len(d[k]) == 6 and not isinstance(d[k][0], list) for d in docs for k in ("q", "qd", "qdd", "tau")
    )
    # the same as the library's trajectory
    c = PDController.of(
        *(np.loadtxt(tmp_path / "ref.csv", delimiter=",", skiprows=1)[:, :1].T),
        np.loadtxt(tmp_path / "ref.csv", delimiter=",", skiprows=1)[:, 1:],
        kp=100,
        kd=20,
        gravity=lambda q: t.gravity(q),
    )
    want = simulate(t, np.zeros(6), None, c, dt=0.002, steps=150)
    np.testing.assert_array_equal(np.array([d["q"] for d in docs]), want.q)
    assert summary["final_q"] == want.q[-1].tolist()


def test_simulate_cli_reports_leaving_the_range_and_keeps_what_ran(puma_table, tmp_path):
    prof = tmp_path / "push.csv"
    prof.write_text("t,tau_shoulder,tau_slide\n0,0,40\n")
    out = tmp_path / "sim.mcap"
    tiny = TEST_DATA / "tiny.csm"
    r = run_cli(
        "client",
        "simulate",
        "--table",
        tiny,
        "--duration",
        "2",
        "--q0",
        "0",
        "0.1",
        "--torque-csv",
        prof,
        "--mcap",
        out,
    )
    assert r.returncode == 1 and "FAIL: simulation stopped at t=" in r.stdout and "'slide'" in r.stdout
    with open(out, "rb") as f:
        assert 1 < sum(1 for _ in make_reader(f).iter_messages()) < 2001
    bad = tmp_path / "bad.csv"
    bad.write_text("t,tau_joint_1\n0,1\n")
    r = run_cli("client", "simulate", "--table", puma_table, "--torque-csv", bad)
    assert r.returncode != 0 and "no column 'tau_joint_2'" in r.stderr


def test_a_batch_of_initial_states_simulated_against_a_server(server_factory, puma_table, tmp_path):
    t = open_table(puma_table)
    server = server_factory([puma_table], record=tmp_path / "rec")
    c = _track_csv(tmp_path / "ref.csv", t)
    q0 = np.stack([start(t, s)[0] for s in range(3)])
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as client:
        remote = simulate(client, q0, None, c, dt=0.002, steps=40)
    local = simulate(t, q0, None, c, dt=0.002, steps=40)
    assert remote.q.shape == (41, 3, 6)
    np.testing.assert_array_equal(remote.q, local.q)  # the same table, the same bits
    init = tmp_path / "init.csv"
    np.savetxt(init, q0, delimiter=",", header=",".join(f"q_{n}" for n in t.joint_names), comments="")
    out = tmp_path / "sim.mcap"
    r = run_cli(
        "client",
        "simulate",
        "--robot",
        "puma560",
        "-e",
        server.endpoint,
        "--no-multicast-scouting",
        "--initial",
        init,
        "--track-csv",
        tmp_path / "ref.csv",
        "--duration",
        "0.08",
        "--dt",
        "0.002",
        "--mcap",
        out,
        "--json",
        "--timeout",
        "10",
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["batch"] == 3 and summary["evaluated"] == "server"
    assert summary["topics"] == [f"/csm/puma560/simulation/{b}" for b in range(3)]
    cli_gains = PDController.of(c.t, c.q_ref, kp=100.0, kd=20.0)  # the CLI's default gains
    np.testing.assert_array_equal(
        summary["final_q"], simulate(t, q0, None, cli_gains, dt=0.002, steps=40).q[-1]
    )


def test_the_foxglove_layout_plots_fields_that_records_have(puma_table, tmp_path, server_factory):
    layout = json.loads((DATA / "puma560.foxglove.json").read_text())
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg["paths"]]
    assert len(paths) == 18
    # a real recording and a real simulation hold every path the layout plots
    server = server_factory([puma_table], record=tmp_path / "rec")
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as client:
        client.torque(np.zeros(6), np.zeros(6), np.zeros(6))
    assert server.stop() == 0
    _track_csv(tmp_path / "ref.csv", open_table(puma_table))
    r = run_cli(
        "client",
        "simulate",
        "--table",
        puma_table,
        "--duration",
        "0.01",
        "--track-csv",
        tmp_path / "ref.csv",
        "--mcap",
        tmp_path / "rec" / "sim.mcap",
    )
    assert r.returncode == 0, r.stderr
    messages = {}
    for f in sorted((tmp_path / "rec").glob("*.mcap")):
        with open(f, "rb") as fh:
            for _, channel, m in make_reader(fh).iter_messages():
                messages.setdefault(channel.topic, json.loads(m.data))
    for path in paths:
        topic, _, field = path.partition(".")
        value = messages[topic]
        for part in field.split("."):
            name, _, index = part.partition("[")
            value = value[name]
            if index:
                value = value[int(index.rstrip("]"))]
        assert isinstance(value, float), path
