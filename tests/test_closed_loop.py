"""A controller's loop closed on MuJoCo, an engine that did not build the table, fed forward over Zenoh."""

import numpy as np
import pytest
from csm.client import Client, Drives, Payload, replay
from csm.tablegen import load_urdf

from bench.closed_loop import (
    PAYLOAD,
    ROBOTS,
    CoulombFriction,
    build,
    mj_inverse,
    mujoco_model,
    mujoco_urdf,
    run_loop,
    shipped_urdf,
)

STEPS = 2000  # 2 s simulated at 1 kHz


@pytest.fixture(scope="module")
def ur5(tmp_path_factory):
    return build("ur5", tmp_path_factory.mktemp("closed_loop"), verify_samples=20)


def test_computed_torque_from_a_csm_server_tracks_as_mujocos_own_inverse_dynamics(
    ur5, tmp_path, server_factory
):
    rec = tmp_path / "rec"
    server = server_factory([ur5.table_path], record=rec)
    payload = Payload(PAYLOAD["mass"], com=PAYLOAD["com"], inertia=PAYLOAD["inertia"])
    with CoulombFriction(ur5.table.drives):
        with Client(ur5.table.robot, server.endpoint, multicast_scouting=False, timeout=5) as c:
            csm = run_loop(ur5.model, ur5.ref, STEPS, c.torque, name="csm")
            loaded = run_loop(
                ur5.payload_model,
                ur5.ref,
                STEPS,
                lambda q, qd, qdd: c.torque(q, qd, qdd, payload=payload),
                name="csm, payload",
            )
        ideal = run_loop(ur5.model, ur5.ref, STEPS, mj_inverse(ur5.model), name="mj_inverse")
        ideal_loaded = run_loop(
            ur5.payload_model, ur5.ref, STEPS, mj_inverse(ur5.payload_model), name="mj_inverse, payload"
        )
        # The same table, without csm's payload option, on the robot that carries the payload.
        unloaded = run_loop(ur5.payload_model, ur5.ref, STEPS, ur5.table.torque, name="csm, no payload")
    assert server.stop() == 0
    assert np.max(np.abs(csm.error - ideal.error)) <= 1e-9
    assert np.max(np.abs(loaded.error - ideal_loaded.error)) <= 1e-9
    assert csm.summary()["max_rad"] < 1e-3  # it tracks: what is left is the 1 ms Euler step's
    assert unloaded.summary()["max_rad"] > 10 * csm.summary()["max_rad"]
    report = replay([rec], ur5.table)
    assert report.compared == 2 * STEPS, report.to_json()
    assert report.max_deviation == 0.0 and report.ok(0.0), report.to_json()


@pytest.mark.parametrize("lose", ["armature", "viscous", "coulomb"])
def test_a_mujoco_model_without_the_tables_drives_does_not_track(ur5, lose):
    # The positive control of the match above: the comparison sees each drive term the table holds.
    d = ur5.table.drives
    values = {k: getattr(d, k) for k in ("armature", "viscous", "coulomb_pos", "coulomb_neg")}
    for k in [k for k in values if k.startswith(lose)]:
        values[k] = np.zeros_like(values[k])
    drives = Drives(**values)
    names = [j.name for j in ur5.table.joints]
    model = mujoco_model(mujoco_urdf(shipped_urdf(ROBOTS["ur5"].urdf), {}), names, drives)
    with CoulombFriction(drives):
        off = run_loop(model, ur5.ref, 500, ur5.table.torque, name="csm")
        ideal = run_loop(model, ur5.ref, 500, mj_inverse(model), name="mj_inverse")
    assert np.max(np.abs(off.error - ideal.error)) > 1e-5


def test_mujoco_with_the_pandas_fingers_locked_is_the_model_tablegen_locks():
    # MuJoCo against the reduced model a table of this robot is built from (and checked against, to 1e-9 of
    # effort, by tablegen): rotor inertia, damping and friction from the URDF included.
    spec = ROBOTS["panda"]
    urdf = shipped_urdf(spec.urdf)
    robot = load_urdf(urdf, lock=spec.lock)
    names = [j.name for j in robot.joints]
    assert names == [f"panda_joint{i}" for i in range(1, 8)]
    assert np.all(robot.drives.viscous > 0)
    model = mujoco_model(mujoco_urdf(urdf, spec.lock), names, robot.drives)
    # one finger open and one closed is another robot: the lock is what MuJoCo and the table share
    other_lock = {"panda_finger_joint1": 0.04, "panda_finger_joint2": 0.0}
    other = mujoco_model(mujoco_urdf(urdf, other_lock), names, robot.drives)
    inverse, moved = mj_inverse(model), mj_inverse(other)
    rng = np.random.default_rng(4)
    lo, hi = np.array([j.lower for j in robot.joints]), np.array([j.upper for j in robot.joints])
    worst = off = 0.0
    with CoulombFriction(robot.drives):
        for _ in range(50):
            q, qd, qdd = rng.uniform(lo, hi), rng.uniform(-1, 1, 7), rng.uniform(-5, 5, 7)
            ref = robot.reference_torque(q, qd, qdd)
            worst = max(worst, float(np.max(np.abs(inverse(q, qd, qdd) - ref))))
            off = max(off, float(np.max(np.abs(moved(q, qd, qdd) - ref))))
    assert worst < 1e-10, worst
    assert off > 1e-3, off


def test_a_lock_of_a_joint_the_urdf_lacks_is_refused():
    with pytest.raises(LookupError, match=r"'nope', not a joint of ur5_robot\.urdf"):
        mujoco_urdf(shipped_urdf("ur5_robot.urdf"), {"nope": 0.0})


def test_the_runs_mcap_has_every_field_the_foxglove_layout_plots(ur5, tmp_path):
    import json

    from mcap.reader import make_reader

    from bench.closed_loop import DATA, write_runs

    with CoulombFriction(ur5.table.drives):
        run = run_loop(ur5.model, ur5.ref, 50, ur5.table.torque, name="csm")
    path = tmp_path / "loop.mcap"
    assert write_runs(path, "ur5", {"csm": run}) == ["/csm/ur5/closed_loop/csm"]
    with open(path, "rb") as f:
        read = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages()]
    msgs = [(topic, doc) for topic, _, doc in read]
    assert len(msgs) == 50
    # each tick at its wall time, as the server's records of its queries are
    assert [stamp for _, stamp, _ in read] == run.wall_ns.tolist()
    topic, last = msgs[-1]
    np.testing.assert_array_equal(last["q"], run.q[-1])
    np.testing.assert_array_equal(last["e"], run.error[-1])
    layout = json.loads((DATA / "ur5.closed_loop.foxglove.json").read_text())
    for panel in layout["configById"].values():
        for p in panel["paths"]:
            t, _, rest = p["value"].partition(".")
            name, _, index = rest.partition("[")
            value = last[name]
            assert t == topic and (not index or int(index.rstrip("]")) < len(value)), p["value"]


def test_a_payload_without_its_link_is_refused_and_the_friction_callback_is_restored(ur5):
    import mujoco

    with pytest.raises(ValueError, match="a payload needs the link it is fixed to"):
        mujoco_urdf(shipped_urdf("ur5_robot.urdf"), {}, None, PAYLOAD)
    outer, inner = CoulombFriction(ur5.table.drives), CoulombFriction(ur5.table.drives)
    with outer:
        with inner:
            assert mujoco.get_mjcb_passive() is inner
        assert mujoco.get_mjcb_passive() is outer
    assert mujoco.get_mjcb_passive() is None


def test_a_baseline_measured_between_the_blocks_of_a_paced_run_leaves_its_simulation_as_it_is(ur5, tmp_path):
    # bench.closed_loop measures the bare echo in blocks between a paced run's own, under the same load: the
    # run's simulation does not see the wall time, so it is the same run with the blocks or without.
    from bench.closed_loop import PacedEcho, latency
    from bench.run import Proc, _port

    ep = f"tcp/127.0.0.1:{_port()}"
    echo_server = Proc(["bench.echo", "--listen", ep, "--reply-bytes", "64"])
    try:
        with PacedEcho(ep, b"\x00" * 32) as echo, CoulombFriction(ur5.table.drives):
            calls = []

            def between():
                calls.append(len(echo.rtt))
                echo.block(20)

            with_blocks = run_loop(
                ur5.model, ur5.ref, 300, ur5.table.torque, name="csm", paced=True, between=between, every=100
            )
            rtt = echo.take()
            without = run_loop(ur5.model, ur5.ref, 300, ur5.table.torque, name="csm")
    finally:
        echo_server.stop()
    assert calls == [0, 20]  # after ticks 100 and 200, not after the last
    assert len(rtt) == 40 and np.all(rtt > 0) and echo.rtt == []
    np.testing.assert_array_equal(with_blocks.q, without.q)
    np.testing.assert_array_equal(with_blocks.tau, without.tau)
    assert latency(rtt)["n"] == 40


@pytest.mark.timeout(
    1500
)  # a first build of libcsm's Zenoh client takes minutes (tests/test_native.py's too)
def test_the_cpp_controller_under_a_tilted_gravity_tracks_as_the_python_one(ur5, tmp_path, server_factory):
    # libcsm's client sends no gravity vector: the C++ twin corrects the server's torque (the table's gravity)
    # by G(q; g) - G(q; g_table) from the table in process. Python sends the vector with each query.
    import copy
    import subprocess
    import sys
    from pathlib import Path

    import mujoco

    from bench.closed_loop import Reference, Setup, cpp_controller
    from tests.native import BUILD_DIR, SOURCE, build, cargo_dir, cmake_available

    if not cmake_available():
        pytest.skip("needs cmake and a C/C++ compiler")
    native = build(BUILD_DIR, progress=sys.stderr)
    client = cargo_dir() / "release" / "libcsm_client.so"
    if not client.exists():
        pytest.skip("libcsm was built without its Zenoh client (no cargo)")
    mj = Path(mujoco.__file__).parent
    exe = tmp_path / "closed_loop"
    source = SOURCE / "examples" / "closed_loop.cpp"
    includes = [f"-I{SOURCE / 'include'}", f"-I{mj / 'include'}"]
    libs = [f"-L{native}", "-lcsm", str(client), str(sorted(mj.glob("libmujoco.so*"))[0])]
    libs.append(f"-Wl,-rpath,{native}:{client.parent}:{mj}")
    subprocess.run(["c++", "-std=c++17", "-O2", str(source), "-o", str(exe), *includes, *libs], check=True)
    g = np.array([1.5, -0.8, -9.65])  # tilted, about 10 degrees, from the table's (0, 0, -9.81)
    model = copy.copy(ur5.model)  # the UR5's, tilted
    model.opt.gravity[:] = g
    tilted = Setup(ur5.spec, ur5.table_path, ur5.table, model, ur5.payload_model, Reference.of(ur5.spec))
    server = server_factory([ur5.table_path])
    with CoulombFriction(ur5.table.drives):
        with Client(ur5.table.robot, server.endpoint, multicast_scouting=False, timeout=5) as c:
            python = run_loop(
                model, ur5.ref, STEPS, lambda q, qd, qdd: c.torque(q, qd, qdd, gravity=g), name="g"
            )
        ideal = run_loop(model, ur5.ref, STEPS, mj_inverse(model), name="mj_inverse")
    cpp = cpp_controller(exe, tilted, server.endpoint, STEPS * 1e-3, tmp_path, gravity=g)
    blind = cpp_controller(exe, tilted, server.endpoint, STEPS * 1e-3, tmp_path)  # without --gravity
    assert server.stop() == 0
    assert cpp["gravity"] == g.tolist() and cpp["n"] == STEPS
    assert np.max(np.abs(python.error - ideal.error)) <= 1e-9
    py = python.summary()
    assert abs(cpp["max_rad"] - py["max_rad"]) <= 1e-9 and abs(cpp["rms_rad"] - py["rms_rad"]) <= 1e-9, (
        cpp,
        py,
    )
    assert py["max_rad"] < 1e-3
    # the positive control: the twin given the table's gravity on the tilted robot tracks far worse
    assert blind["max_rad"] > 10 * py["max_rad"], (blind, py)
