"""Simulation: the table's forward dynamics integrated, against the same integrator stepping Pinocchio."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from csm.client import Client, InputError, open_table
from csm.client.simulation import PDController, SimulationError, TorqueProfile, simulate
from hypothesis import HealthCheck, given, settings
from mcap.reader import make_reader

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
    # tracking, the run starts where the reference does
    want = simulate(t, c.q_ref[0], c.qd_ref[0], c, dt=0.002, steps=150)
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


def test_simulate_cli_names_bad_steps_and_refuses_runaway_runs(capsys, tmp_path):
    """--dt nan, --dt 0 and --duration inf used to end in tracebacks, and --duration 1e12 ran until memory
    ran out (12.7 MB/s). In process through the command line's main(), then once as a process."""
    from csm.client.cli import main

    tiny = str(TEST_DATA / "tiny.csm")
    hold = tmp_path / "hold.csv"
    hold.write_text("t,q_shoulder,q_slide\n0,0.2,0.1\n")
    hold = str(hold)
    cases = [
        (("--dt", "nan"), "--dt nan: expected a finite step > 0 [s]"),
        (("--dt", "0"), "--dt 0.0: expected a finite step > 0 [s]"),
        (("--dt", "-0.001"), "--dt -0.001: expected a finite step > 0 [s]"),
        (("--duration", "inf"), "--duration inf: expected a finite time >= 0 [s]"),
        (("--duration", "nan"), "--duration nan: expected a finite time >= 0 [s]"),
        (("--duration", "-1"), "--duration -1.0: expected a finite time >= 0 [s]"),
        (("--duration", "1e12"), "is 1,000,000,000,000,000 steps, over --max-steps 1,000,000"),
        (("--duration", "1e300", "--dt", "1e-300"), "is inf steps, over --max-steps 1,000,000"),
        (("--duration", "2", "--max-steps", "1999"), "is 2,000 steps, over --max-steps 1,999"),
        # found by trying odd values: these were ValueError tracebacks too
        (("--q0", "1", "2", "3"), "q0 has 3 values a state, expected 2, one per joint"),
        (
            ("--kp", "1", "2", "3", "--track-csv", hold),
            "kp=[1.0, 2.0, 3.0]: expected one gain, or one per joint (2)",
        ),
    ]
    for args, message in cases:
        assert main(["simulate", "--table", tiny, *args]) == 2, args
        assert message in capsys.readouterr().err, args
    for args, message in (
        (("--max-steps", "-1"), "argument --max-steps: '-1': expected 0 or more"),
        (("--timeout", "nan"), "argument --timeout: 'nan': expected a finite number of seconds > 0"),
        (("--timeout", "0"), "argument --timeout: '0': expected a finite number of seconds > 0"),
    ):
        with pytest.raises(SystemExit) as e:
            main(["simulate", "--table", tiny, *args])
        assert e.value.code == 2 and message in capsys.readouterr().err, args
    # the bound is the step count: 2,000 steps with --max-steps 2000 run
    assert (
        main(
            [
                "simulate",
                "--table",
                tiny,
                "--q0",
                "0",
                "0.1",
                "--duration",
                "0.2",
                "--dt",
                "0.0001",
                "--max-steps",
                "2000",
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["steps_done"] == 2000
    r = run_cli("client", "simulate", "--table", tiny, "--duration", "1e12", timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("error: --duration 1e+12 s at --dt 0.001 s is 1,000,000")


def test_simulate_keeps_a_long_run_out_of_memory():
    """simulate holds its trajectory, and refuses one over its bound before it starts; iter_simulation holds
    none, so a run of 10^12 steps starts at once and costs only the nodes taken."""
    import itertools

    from csm.client.simulation import iter_simulation

    t = open_table(TEST_DATA / "tiny.csm")
    hold = PDController.of([0.0], [[0.2, 0.1]], kp=100.0, kd=20.0, gravity=t.gravity)
    with pytest.raises(
        InputError, match=r"steps=1000000000000 of 1 state\(s\) of 2 joints.*over max_history_mb=1024"
    ):
        simulate(t, [0.2, 0.1], None, hold, dt=0.001, steps=10**12)
    with pytest.raises(InputError, match=r"over max_history_mb=0\.01"):
        simulate(t, np.tile([0.2, 0.1], (10, 1)), None, hold, dt=0.001, steps=100, max_history_mb=0.01)
    with pytest.raises(InputError, match=r"dt=nan"):
        iter_simulation(t, [0.2, 0.1], None, hold, dt=float("nan"), steps=10)  # checked when called
    nodes = list(itertools.islice(iter_simulation(t, [0.2, 0.1], None, hold, dt=0.001, steps=10**12), 300))
    whole = simulate(t, [0.2, 0.1], None, hold, dt=0.001, steps=299)
    assert [n.k for n in nodes] == list(range(300))
    np.testing.assert_array_equal(np.stack([n.q for n in nodes]), whole.q)  # the same bits either way
    np.testing.assert_array_equal(np.stack([n.tau for n in nodes]), whole.tau)


def test_a_long_simulation_streams_to_mcap_in_bounded_memory_and_ctrl_c_finishes_the_file(tmp_path):
    """A batch of 8 held by PD control, 15 minutes of simulated time: the MCAP file fills as the run goes, the
    process's memory stays flat (it used to keep every node), and Ctrl-C leaves a complete file."""
    import signal
    import subprocess
    import sys
    import time

    from .conftest import ROOT, default_signals

    init = tmp_path / "init.csv"
    init.write_text("q_shoulder,q_slide\n" + "".join(f"{0.1 + 0.01 * b},0.1\n" for b in range(8)))
    hold = tmp_path / "hold.csv"
    hold.write_text("t,q_shoulder,q_slide\n0,0.2,0.1\n")
    out = tmp_path / "long.mcap"
    cmd = [
        sys.executable,
        "-m",
        "client",
        "simulate",
        "--table",
        TEST_DATA / "tiny.csm",
        "--duration",
        "900",
        "--dt",
        "0.001",
        "--method",
        "euler",
        "--initial",
        init,
        "--track-csv",
        hold,
        "--gravity-compensation",
        "--mcap",
        out,
    ]
    proc = subprocess.Popen(
        list(map(str, cmd)),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )

    def rss_kb() -> int:
        status = Path(f"/proc/{proc.pid}/status").read_text()
        return int(status.split("VmRSS:")[1].split()[0])

    try:
        deadline = time.monotonic() + 60
        while not (out.exists() and out.stat().st_size > 200_000):  # compressed chunks, as the run makes them
            assert proc.poll() is None and time.monotonic() < deadline, (
                proc.stderr.read() if proc.poll() else out
            )
            time.sleep(0.1)
        size, before = out.stat().st_size, rss_kb()
        time.sleep(5)
        grown = rss_kb() - before
        assert out.stat().st_size > size and grown < 3000, (grown, size)  # it kept 8 x 4 x 2 floats a step
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["csm.simulation"]
    done = int(meta["steps_done"])
    assert list(counts) == [f"/csm/tiny/simulation/{b}" for b in range(8)] and done > 1000
    assert set(counts.values()) == {done + 1} and meta["steps"] == "900000"


def test_tracking_starts_from_the_reference_warns_past_effort_limits_and_can_saturate(puma_table, tmp_path):
    """--q0 defaulted to zeros, not the reference's first row: the PD then commanded torques far past the
    joints' effort limits at t = 0 (-590 N m on joint_3, limit 90 N m, in the issue), with no warning. The
    run now starts from the reference; a torque past a limit is warned of, naming the joint, the torque and
    the limit; --saturate clips at the limits."""
    t = open_table(puma_table)
    c = _track_csv(tmp_path / "ref.csv", t, seconds=2.0)  # slow enough to follow within the limits
    effort = np.array([j.effort for j in t.joints])
    base = ["simulate", "--table", puma_table, "--duration", "0.1", "--dt", "0.002"]
    base += ["--track-csv", tmp_path / "ref.csv", "--json"]

    def run(*extra):
        out = tmp_path / f"run{len(list(tmp_path.glob('*.mcap')))}.mcap"
        r = run_cli("client", *base, "--mcap", out, *extra)
        assert r.returncode == 0, r.stderr
        with open(out, "rb") as f:
            docs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
        return r, json.loads(r.stdout), np.array([d["q"] for d in docs]), np.array([d["tau"] for d in docs])

    r, summary, q, tau = run("--gravity-compensation")
    np.testing.assert_array_equal(q[0], c.q_ref[0])  # from the reference, not from zeros
    assert summary["effort_exceeded"] == [] and "warning" not in r.stderr, r.stderr
    assert np.abs(tau).max(axis=0).max() < effort.min()
    # from zeros, as before: far from the reference, past the limits, and said so per joint
    r, summary, q, tau = run("--q0", *["0"] * 6)
    np.testing.assert_array_equal(q[0], np.zeros(6))
    over = {e["joint"]: e for e in summary["effort_exceeded"]}
    names = t.joint_names
    assert over and {n for n, x in zip(names, (np.abs(tau) > effort).any(0), strict=True) if x} <= set(over)
    for name, e in over.items():
        j = names.index(name)
        assert e["limit"] == effort[j] and abs(e["first"]) > effort[j] and abs(e["peak"]) >= abs(e["first"])
        said = f"{name}: commanded {e['first']:.4g} at t={e['first_t']:.6g} s, past its effort limit of "
        assert f"warning: {said}{effort[j]:.4g}" in r.stderr, r.stderr
    assert (np.abs(tau[0]) > effort).any()  # the torques the dynamics got: past the limits
    # saturated: the same warnings, and no torque past a limit reaches the dynamics
    r, saturated, q, tau = run("--q0", *["0"] * 6, "--saturate")
    assert [e["joint"] for e in saturated["effort_exceeded"]] == list(over)
    assert "saturated at the limit" in r.stderr and saturated["saturate"] == "true"
    assert (np.abs(tau) <= effort).all() and np.isclose(np.abs(tau[0]), effort).any()


def test_effort_limits_warn_once_per_joint_and_saturate_in_the_library(puma_table):
    from csm.client.simulation import EffortLimit, EffortLimitWarning

    t = open_table(puma_table)
    effort = np.array([j.effort for j in t.joints])
    push = TorqueProfile.of([0.0, 0.01], np.array([np.zeros(6), np.r_[0, 0, -3 * effort[2], 0, 0, 0]]))
    limited = EffortLimit(push, effort, t.joint_names)
    with pytest.warns(
        EffortLimitWarning, match=r"joint_3: commanded -\d+.* past its effort limit of 90"
    ) as w:
        simulate(t, np.full(6, 0.3), None, limited, dt=0.001, steps=20)
    assert len(w) == 1  # once per joint, however many steps
    (e,) = limited.excesses
    assert e.joint == "joint_3" and e.limit == effort[2] and e.peak == -3 * effort[2] and e.count > 10
    assert e.first_t > 0 and -effort[2] > e.first > e.peak
    clipped = EffortLimit(push, effort, t.joint_names, saturate=True, on_exceed=lambda e: None)
    traj = simulate(t, np.full(6, 0.3), None, clipped, dt=0.001, steps=20)
    assert traj.tau[:, 2].min() == -effort[2] and clipped.excesses[0].peak == -3 * effort[2]
    with pytest.raises(InputError, match="5 effort limit"):
        EffortLimit(push, effort[:5], t.joint_names)


def test_the_plot_overlays_the_reference_keeps_its_legend_off_the_curves_and_tells_states_apart(
    puma_table, tmp_path
):
    """The PNG had no reference, its legend sat on the first axes' curves, and a batch's states had the
    joints' colours, so they could not be told apart."""
    import matplotlib.pyplot as plt
    from csm.client.simulation import trajectory_figure

    t = open_table(puma_table)
    c = tracking(t, t.dof, 0.2, gravity=lambda q: t.gravity(q))
    q0 = np.stack([c.q_ref[0] + d for d in (-0.05, 0.0, 0.05)])
    traj = simulate(t, q0, None, c, dt=0.002, steps=100)
    effort = [j.effort for j in t.joints]
    fig = trajectory_figure(traj, t.joint_names, "batch", reference=(c.t, c.q_ref, c.qd_ref), limits=effort)
    try:
        fig.canvas.draw()
        axes = np.array(fig.axes).reshape(3, t.dof)
        (legend,) = fig.legends
        box = legend.get_window_extent()
        for ax in axes.flat:  # the legend covers no axes, so no curve
            assert not box.overlaps(ax.get_window_extent()), ax.get_title()
        labels = [x.get_text() for x in legend.get_texts()]
        assert labels == ["state 0", "state 1", "state 2", "reference", "effort limit"]
        for r, name in enumerate(("q", "qd")):
            for j, ax in enumerate(axes[r]):
                states = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-"]
                (ref,) = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
                assert len({tuple(ln.get_color()) for ln in states}) == 3  # a colour per state
                x, y = ref.get_data()
                want = getattr(c, f"{name}_ref")[:, j]
                np.testing.assert_allclose(y, np.interp(x, c.t, want))
                assert x[0] == 0.0 and x[-1] == traj.t[-1]
        for j, ax in enumerate(axes[2]):
            limit_lines = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
            assert sorted(ln.get_ydata()[0] for ln in limit_lines) == [-effort[j], effort[j]]
    finally:
        plt.close(fig)
    # and through the command line, for a batch
    init = tmp_path / "init.csv"
    np.savetxt(init, q0, delimiter=",", header=",".join(f"q_{n}" for n in t.joint_names), comments="")
    _track_csv(tmp_path / "ref.csv", t, 0.2)
    png = tmp_path / "batch.png"
    r = run_cli(
        "client", "simulate", "--table", puma_table, "--duration", "0.2", "--dt", "0.002",
        "--track-csv", tmp_path / "ref.csv", "--initial", init, "--png", png,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
