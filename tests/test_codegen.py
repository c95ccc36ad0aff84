"""The generated kernel (client/codegen.py, client/_generated.py): the same answers as the interpreter and the
numpy reference, the same bits in any batch, the same errors, and a cache that loads only what it made."""

from __future__ import annotations

import ctypes
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from csm.client import _generated, codegen
from csm.client.errors import ConfigError, CsmError, RangeError, ResultError
from csm.client.table import open_table

DATA = Path(__file__).resolve().parent / "data"
SMALL = [DATA / "tiny.csm", DATA / "tiny3.csm"]


@pytest.fixture(scope="session")
def shared_cache(tmp_path_factory) -> Path:
    """One cache for the tests that only read it: each table compiles once per session."""
    return tmp_path_factory.mktemp("csm-cache") / "kernels"


@pytest.fixture
def generated(monkeypatch, shared_cache):
    monkeypatch.setenv("CSM_KERNEL", "generated")
    monkeypatch.setenv("CSM_CACHE_DIR", str(shared_cache))
    return shared_cache


def _states(t, b: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lo = np.array([d[0] if d else -3.0 for d in t.domain])
    hi = np.array([d[1] if d else 3.0 for d in t.domain])
    q = rng.uniform(np.maximum(lo, -3.0), np.minimum(hi, 3.0), (b, t.dof))
    return q, rng.normal(size=(b, t.dof)) * 2, rng.normal(size=(b, t.dof)) * 2


def _three(path: Path, monkeypatch):
    gen = open_table(path)
    monkeypatch.setenv("CSM_KERNEL", "interpreted")
    interp = open_table(path)
    monkeypatch.setenv("CSM_KERNEL", "generated")
    ref = open_table(path, compiled=False)
    assert gen.evaluator == "generated", gen.evaluator_reason
    assert interp.evaluator == "compiled" and ref.evaluator == "numpy"
    return gen, interp, ref


def _agree(gen, interp, ref, b: int = 29):
    q, qd, qdd = _states(gen, b)
    tau = ref.torque(q, qd, qdd)
    tau_rigid = ref.torque(q, qd, qdd, rigid=True)
    scale = max(np.abs(tau).max(), np.abs(tau_rigid).max())
    cases = {
        "torque": lambda t: t.torque(q, qd, qdd),
        "rigid torque": lambda t: t.torque(q, qd, qdd, rigid=True),
        "rows": lambda t: t.torque_rows(np.ascontiguousarray(np.stack([q, qd, qdd], axis=1))),
        "inertia": lambda t: t.inertia(q),
        "gravity": lambda t: t.gravity(q),
        "coriolis": lambda t: t.coriolis(q, qd),
        "friction": lambda t: t.friction(qd),
        "G": lambda t: t.terms(q).G,
        "J": lambda t: t.terms(q).J,
        "C": lambda t: t.terms(q).C,
        "accel": lambda t: t.accel(q, qd, tau),
        "rigid accel": lambda t: t.accel(q, qd, tau_rigid, rigid=True),
    }
    for name, f in cases.items():
        a, b_, c = f(gen), f(interp), f(ref)
        bound = 1e-12 * (max(np.abs(c).max(), 1e-300) if "accel" in name else scale)
        assert np.abs(a - b_).max() <= bound, name
        assert np.abs(a - c).max() <= bound, name


@pytest.mark.parametrize("path", SMALL, ids=lambda p: p.name)
def test_generated_agrees_with_interpreter_and_numpy(path, generated, monkeypatch):
    _agree(*_three(path, monkeypatch))


def test_generated_agrees_puma(puma_table, generated, monkeypatch):
    """The PUMA 560 (harmonic axes on 5 joints, 808 coefficients), every quantity."""
    gen, interp, ref = _three(puma_table, monkeypatch)
    _agree(gen, interp, ref, b=37)
    # beyond the polynomial sine's reach, libm's, as the interpreter does
    q, qd, qdd = _states(gen, 3)
    q[1, 0] = 3e6 if gen.domain[0] is None else q[1, 0]
    np.testing.assert_allclose(gen.torque(q, qd, qdd), ref.torque(q, qd, qdd), rtol=0, atol=1e-9)


@pytest.mark.parametrize("path", SMALL[:1], ids=lambda p: p.name)
def test_generated_bits_do_not_depend_on_batch(path, generated, puma_table, monkeypatch):
    for p in (path, puma_table):
        t = open_table(p)
        assert t.evaluator == "generated"
        q, qd, qdd = _states(t, 37, seed=3)
        for rigid in (False, True):
            alone = np.array([t._plan.torque(q[s], qd[s], qdd[s], rigid) for s in range(37)])
            for b in (2, 7, 8, 9, 16, 37):
                batch = np.concatenate(
                    [
                        t._plan.torque(q[s : s + b], qd[s : s + b], qdd[s : s + b], rigid)
                        for s in range(0, 37, b)
                    ]
                )
                assert np.array_equal(batch, alone), (p.name, b, rigid)
            rows = t.torque_rows(np.ascontiguousarray(np.stack([q, qd, qdd], axis=1)), rigid=rigid)
            assert np.array_equal(rows, alone)


_ISA_RUN = """
import ctypes
import sys
import numpy as np
from csm.client import _generated
from csm.client.table import open_table
if sys.argv[4:] == ["portable"]:  # what a CPU without AVX2 and FMA gets
    _generated.vector_cpu = lambda: False
t = open_table(sys.argv[1])
assert t.evaluator == "generated", t.evaluator_reason
isa = t._plan.loaded_kernel.lib.csm_gen_isa
isa.restype = ctypes.c_char_p
q, qd, qdd = (np.load(sys.argv[2])[k] for k in range(3))
out = [t._plan.torque(q, qd, qdd, rigid) for rigid in (False, True)]
out += [t._plan.torque(q[s : s + 1], qd[s : s + 1], qdd[s : s + 1], True) for s in range(len(q))]
np.save(sys.argv[3], np.concatenate([o.ravel() for o in out]))
print(isa().decode())
"""


def test_every_isa_gives_the_same_bits(generated, puma_table, tmp_path):
    """CSM_GEN_ISA=avx512|avx2|scalar forces a lower path than the CPU's best (each in a process of its own:
    the choice is made when the library loads); every path gives the same bits, alone and in batches, and so
    does the portable C a CPU without AVX2 and FMA gets (compiled into a cache of its own)."""
    t = open_table(puma_table)
    assert t.evaluator == "generated"
    q, qd, qdd = _states(t, 37, seed=5)
    np.save(tmp_path / "states.npy", np.stack([q, qd, qdd]))
    cpu = _generated.vector_cpu()
    got = {}
    for isa in ("avx512", "avx2", "scalar", "", "portable"):
        env = {**os.environ, "CSM_GEN_ISA": isa}
        if isa == "portable":
            env["CSM_GEN_ISA"] = ""
            env["CSM_CACHE_DIR"] = str(tmp_path / "portable-cache")
        res = subprocess.run(
            [
                sys.executable,
                "-c",
                _ISA_RUN,
                str(puma_table),
                str(tmp_path / "states.npy"),
                str(tmp_path / f"out-{isa}"),
                *(["portable"] if isa == "portable" else []),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        got[isa] = (res.stdout.strip(), np.load(tmp_path / f"out-{isa}.npy"))
    assert got["portable"][0] == "scalar"
    assert np.array_equal(got["portable"][1].view(np.uint64), got[""][1].view(np.uint64))
    assert any((tmp_path / "portable-cache").glob("*.so"))
    best = got[""][0]
    assert best in ("avx512", "avx2", "scalar") and (cpu or best == "scalar")
    order = ["scalar", "avx2", "avx512"]
    for isa in ("avx512", "avx2", "scalar"):
        served, bits = got[isa]
        assert served == order[min(order.index(isa), order.index(best))], (isa, served)
        assert np.array_equal(bits.view(np.uint64), got[""][1].view(np.uint64)), isa
    assert got["scalar"][0] == "scalar"


def _functions_using(path: Path) -> dict[str, set[str]]:
    """Each function of a library's code (objdump) and the register files its instructions name."""
    text = subprocess.run(
        ["objdump", "-d", "--no-show-raw-insn", str(path)], capture_output=True, text=True, check=True
    ).stdout
    out: dict[str, set[str]] = {}
    fn = None
    for line in text.splitlines():
        if line.endswith(">:") and " <" in line:
            fn = line.split(" <", 1)[1][:-2]
            out[fn] = set()
        elif fn and "\t" in line:
            ins = line.split("\t", 1)[1]
            out[fn] |= {r for r in ("zmm", "ymm") if "%" + r in ins}
            if "{%k" in ins or ins.startswith(("kmov", "kor", "kand")):
                out[fn].add("k")
            if ins.startswith("v"):
                out[fn].add("vex")
    return out


@pytest.mark.skipif(
    os.uname().machine != "x86_64" or shutil.which("objdump") is None, reason="x86-64 code, objdump"
)
def test_each_isa_runs_only_its_own_instructions(generated, puma_table):
    """AVX-512 instructions only in the functions the library calls when it chose AVX-512 (one state's
    sines too: not by the CPU alone, as a target_clones would), AVX only in those it calls with AVX2 or the
    scalar path, and none in the code every path runs; the portable C has no AVX at all."""
    t = open_table(puma_table)
    assert t.evaluator == "generated"
    use = _functions_using(t._plan.loaded_kernel.path)
    avx512 = {"trig8_", "entries_", "torque8_avx512f_"}
    avx2 = {"trig4_", "torque4_avx2_", "torque8_avx2_"}  # the vector batch and sines of AVX2
    scalar = {"entries1_", "torque1_", "packed1_", "inertia1_", "gravity1_", "coriolis1_", "accel1_"}
    wide = {f for f, u in use.items() if u & {"zmm", "k"}}
    assert wide and wide <= avx512, wide - avx512
    assert {f for f, u in use.items() if u} <= avx512 | avx2 | scalar
    for f in ("trig1_", "csm_gen_torque", "csm_gen_packed", "csm_gen_accel", "csm_gen_usable"):
        assert f in use and not use[f], (f, use[f])


def test_a_misspelt_gen_isa_is_refused(generated, puma_table, monkeypatch, tmp_path):
    """CSM_GEN_ISA other than avx512, avx2 or scalar: the Python client refuses it, naming it and the valid
    ones; the library itself (as libcsm loads it) uses the best and says so in one line on stderr."""
    t = open_table(puma_table)
    assert t.evaluator == "generated"
    path = t._plan.loaded_kernel.path
    for bad in ("AVX2", "avx2 ", "sse"):
        monkeypatch.setenv("CSM_GEN_ISA", bad)
        with pytest.raises(ConfigError, match=f"CSM_GEN_ISA={bad!r} is not one of avx512, avx2, scalar"):
            open_table(puma_table)
        with pytest.raises(ConfigError):
            _generated.load(t._plan.base)
    monkeypatch.setenv("CSM_GEN_ISA", "")
    assert open_table(puma_table).evaluator == "generated"
    monkeypatch.setenv("CSM_KERNEL", "interpreted")
    monkeypatch.setenv("CSM_GEN_ISA", "sse")
    assert open_table(puma_table).evaluator == "compiled"  # no kernel, so nothing to choose
    run = (
        "import ctypes, sys\n"
        "lib = ctypes.CDLL(sys.argv[1])\n"
        "lib.csm_gen_isa.restype = ctypes.c_char_p\n"
        "print(lib.csm_gen_isa().decode())\n"
    )
    served = {}
    for value in ("", "sse", "AVX2"):
        res = subprocess.run(
            [sys.executable, "-c", run, str(path)],
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "CSM_GEN_ISA": value},
        )
        assert res.returncode == 0, res.stderr
        served[value] = res.stdout.strip()
        lines = res.stderr.splitlines()
        if value:
            assert lines == [
                f'csm: CSM_GEN_ISA="{value}" is not avx512, avx2 or scalar: the generated kernel uses the '
                "best this CPU has"
            ]
        else:
            assert lines == []
    assert served["sse"] == served["AVX2"] == served[""]


def test_a_vector_build_this_cpu_refuses_gives_the_portable_c(generated, puma_table, monkeypatch, caplog):
    """Where /proc/cpuinfo says nothing, the vector build is made; if its csm_gen_usable then says the CPU
    cannot run it, the portable C is built (under its own key) and serves, the same bits, and every later
    kernel of the process is the portable C."""
    vector = open_table(puma_table)
    assert vector.evaluator == "generated"
    q, qd, qdd = _states(vector, 21, seed=11)
    monkeypatch.setattr(_generated, "_LOADED", {})  # as in a new process
    monkeypatch.setattr(_generated, "_VECTOR_UNUSABLE", False)
    monkeypatch.setattr(_generated, "vector_cpu", lambda: True)
    asked = []

    def usable(lib):  # a CPU without AVX2 and FMA: the vector build's answer is 0, the portable C's 1
        lib.csm_gen_isa.restype = ctypes.c_char_p
        portable = not hasattr(lib, "csm_gen_usable") or lib.csm_gen_isa() == b"scalar"
        asked.append(portable)
        return portable

    monkeypatch.setenv("CSM_GEN_ISA", "")
    monkeypatch.setattr(_generated, "_usable", usable)
    with caplog.at_level(logging.WARNING, logger="csm.generated"):
        portable = open_table(puma_table)
    assert portable.evaluator == "generated", portable.evaluator_reason
    assert asked == [False, True]
    assert "no AVX2 and FMA" in caplog.text and "the portable C serves instead" in caplog.text
    lib = portable._plan.loaded_kernel
    assert lib.path != vector._plan.loaded_kernel.path
    lib.lib.csm_gen_isa.restype = ctypes.c_char_p
    assert lib.lib.csm_gen_isa() == b"scalar"
    monkeypatch.setattr(_generated, "vector_cpu", lambda: False)
    sha = _generated.stored_plan_sha256(puma_table) or ""
    assert _generated.load(portable._plan.base, sha).path == lib.path  # the portable C's own key
    monkeypatch.setattr(_generated, "vector_cpu", lambda: True)
    for rigid in (False, True):
        assert np.array_equal(
            portable._plan.torque(q, qd, qdd, rigid), vector._plan.torque(q, qd, qdd, rigid)
        )
    again = open_table(puma_table)  # the process knows now: straight to the portable C
    assert again._plan.loaded_kernel.path == lib.path and asked == [False, True]


def test_a_cpu_without_avx2_gets_the_portable_c_with_the_same_bits(generated, puma_table, monkeypatch):
    """Where the CPU has no AVX2 and FMA, the cache builds the portable C (under a key of its own), which
    gives the vector build's bits."""
    vector = open_table(puma_table)
    assert vector.evaluator == "generated"
    q, qd, qdd = _states(vector, 21, seed=9)
    monkeypatch.setattr(_generated, "vector_cpu", lambda: False)
    portable = open_table(puma_table)
    assert portable.evaluator == "generated", portable.evaluator_reason
    lib = portable._plan.loaded_kernel
    assert lib.path != vector._plan.loaded_kernel.path
    lib.lib.csm_gen_isa.restype = ctypes.c_char_p
    assert lib.lib.csm_gen_isa() == b"scalar"
    for rigid in (False, True):
        want = vector._plan.torque(q, qd, qdd, rigid)
        assert np.array_equal(portable._plan.torque(q, qd, qdd, rigid), want)
    assert np.array_equal(portable.inertia(q), vector.inertia(q))
    assert np.array_equal(portable.accel(q, qd, qdd), vector.accel(q, qd, qdd))


def test_generated_errors_are_the_interpreters(generated, monkeypatch):
    gen, interp, _ = _three(DATA / "tiny.csm", monkeypatch)
    q, qd, qdd = _states(gen, 12)
    bad = q.copy()
    bad[9, 1] = 50.0  # outside joint 1's domain
    msgs = []
    for t in (gen, interp):
        with pytest.raises(RangeError) as e:
            t.torque(bad, qd, qdd)
        msgs.append(str(e.value))
        for f in (t.inertia, t.gravity):
            with pytest.raises(RangeError, match="state 9"):
                f(bad)
    assert msgs[0] == msgs[1] and "state 9" in msgs[0]
    huge = qd.copy()
    huge[4] = 1e200  # qd^T C qd overflows
    for t in (gen, interp):
        with pytest.raises(ResultError, match="state 4"):
            t.torque(q, huge, qdd)
        with pytest.raises(ResultError, match="state 4"):
            t.accel(q, huge, qdd)


def _copy_cache(shared: Path, tmp_path: Path) -> Path:
    own = tmp_path / "kernels"
    own.mkdir(mode=0o700, parents=True)
    for f in shared.iterdir():
        shutil.copy2(f, own / f.name)
    return own


def test_cache_reopens_in_milliseconds_and_refuses_what_it_did_not_make(
    generated, tmp_path, monkeypatch, caplog
):
    path = DATA / "tiny.csm"
    first = open_table(path)  # compiled into the shared cache, if not yet
    name = first._plan.loaded_kernel.path.stem
    own = _copy_cache(generated, tmp_path)
    monkeypatch.setenv("CSM_CACHE_DIR", str(own))
    t = open_table(path)
    assert t.evaluator == "generated" and "loaded from the cache" in t.evaluator_reason
    assert t._plan.loaded_kernel.seconds < 0.5
    assert "generated" in t.info()["evaluator"]["kind"]
    lib = own / f"{name}.so"
    # a library whose bytes are not the recorded ones, opened by a new process (this one keeps the library
    # it checked)
    lib.write_bytes(lib.read_bytes() + b"\0")
    assert open_table(path).evaluator == "generated"
    monkeypatch.setattr(_generated, "_LOADED", {})
    with caplog.at_level(logging.WARNING, logger="csm.generated"):
        t = open_table(path)
    assert t.evaluator == "compiled" and "is not the recorded" in t.evaluator_reason
    assert len([r for r in caplog.records if r.name == "csm.generated"]) == 1
    # a library others may write
    own = _copy_cache(generated, tmp_path / "b")
    monkeypatch.setenv("CSM_CACHE_DIR", str(own))
    lib = own / f"{name}.so"
    lib.chmod(0o666)
    t = open_table(path)
    assert t.evaluator == "compiled" and "mode 0666, expected 0600" in t.evaluator_reason
    # a record swapped for a symbolic link
    own = _copy_cache(generated, tmp_path / "c")
    monkeypatch.setenv("CSM_CACHE_DIR", str(own))
    rec = own / f"{name}.json"
    rec.rename(own / "elsewhere")
    rec.symlink_to(own / "elsewhere")
    t = open_table(path)
    assert t.evaluator == "compiled" and "interpreter" in t.evaluator_reason
    # a directory others can read
    own = _copy_cache(generated, tmp_path / "d")
    monkeypatch.setenv("CSM_CACHE_DIR", str(own))
    own.chmod(0o755)
    t = open_table(path)
    assert t.evaluator == "compiled" and "mode 0755, expected 0700" in t.evaluator_reason


@pytest.mark.skipif(os.geteuid() != 0, reason="making a directory another user's takes root")
def test_cache_of_another_user_is_never_loaded(generated, tmp_path, monkeypatch):
    own = _copy_cache(generated, tmp_path)
    os.chown(own, 12345, 12345)
    monkeypatch.setenv("CSM_CACHE_DIR", str(own))
    t = open_table(DATA / "tiny.csm")
    assert t.evaluator == "compiled" and "owned by uid 12345" in t.evaluator_reason
    os.chown(own, os.geteuid(), os.getegid())
    for f in own.glob("*.so"):
        os.chown(f, 12345, 12345)
    t = open_table(DATA / "tiny.csm")
    assert t.evaluator == "compiled" and "owned by uid 12345" in t.evaluator_reason


def test_no_compiler_or_failed_compile_gives_the_interpreter(generated, tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("CSM_CACHE_DIR", str(tmp_path / "kernels"))
    for cc, why in (("csm-no-such-compiler", "no C compiler"), ("false", "exited with 1")):
        monkeypatch.setenv("CC", cc)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="csm.generated"):
            t = open_table(DATA / "tiny.csm")
        assert t.evaluator == "compiled" and why in t.evaluator_reason, t.evaluator_reason
        assert len([r for r in caplog.records if r.name == "csm.generated"]) == 1
        np.testing.assert_array_equal(t.torque(*_states(t, 3)), t.torque(*_states(t, 3)))
    assert not list((tmp_path / "kernels").glob("*.so"))  # nothing half-made is left to load


def test_kernel_choice_and_size_bound(generated, monkeypatch):
    monkeypatch.setenv("CSM_KERNEL", "interpreted")
    t = open_table(DATA / "tiny.csm")
    assert t.evaluator == "compiled" and "CSM_KERNEL=interpreted" in t.evaluator_reason
    monkeypatch.setenv("CSM_KERNEL", "numpy")
    assert open_table(DATA / "tiny.csm").evaluator == "numpy"
    # the bound applies by default (the xArm7's 101,661 coefficients fall back); CSM_KERNEL=generated lifts it
    monkeypatch.delenv("CSM_KERNEL")
    monkeypatch.setattr(_generated, "MAX_COEFFICIENTS", 5)
    t = open_table(DATA / "tiny.csm")
    assert t.evaluator == "compiled" and "more than the generated kernel's bound of 5" in t.evaluator_reason
    monkeypatch.setenv("CSM_KERNEL", "generated")
    assert open_table(DATA / "tiny.csm").evaluator == "generated"


def test_generator_refuses_grid_tables(tmp_path):
    class Multilinear:
        records, _keep = [], [1]

    with pytest.raises(codegen.Unsupported, match="multilinear"):
        codegen.generate(Multilinear())


def test_tablegen_codegen_standalone_c99(generated, tmp_path, monkeypatch):
    """`tablegen codegen` writes a .c and .h that compile as strict C99 and answer as the table does, to the
    bit as the cached kernel (the same arithmetic, scalar here and vector there)."""
    import ctypes

    from tests.conftest import run_cli

    out = tmp_path / "kernel"
    res = run_cli("tablegen", "codegen", str(DATA / "tiny.csm"), "-o", str(out), "--prefix", "tiny_arm")
    assert res.returncode == 0, res.stderr
    c, h = out / "tiny_arm.c", out / "tiny_arm.h"
    assert "#include" in h.read_text() and '#include "tiny_arm.h"' in c.read_text()
    lib = tmp_path / "tiny_arm.so"
    cc = subprocess.run(
        [
            "cc",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-O2",
            "-fPIC",
            "-shared",
            "-o",
            str(lib),
            str(c),
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert cc.returncode == 0, cc.stderr
    k = ctypes.CDLL(str(lib))
    t = open_table(DATA / "tiny.csm")
    assert t.evaluator == "generated"
    q, qd, qdd = _states(t, 19, seed=5)
    tau, bad = np.empty_like(q), np.zeros(2, dtype=np.int64)
    for rigid in (0, 1):
        rc = k.tiny_arm_torque(
            ctypes.c_int64(19),
            ctypes.c_int64(t.dof),
            *(ctypes.c_void_p(a.ctypes.data) for a in (q, qd, qdd)),
            ctypes.c_int(rigid),
            ctypes.c_void_p(tau.ctypes.data),
            ctypes.c_void_p(bad.ctypes.data),
        )
        assert rc == 0
        assert np.array_equal(tau, t.torque(q, qd, qdd, rigid=bool(rigid)))
    q[3, 1] = 50.0  # outside joint 1's domain: the interpreter's code and where
    rc = k.tiny_arm_torque(
        ctypes.c_int64(19),
        ctypes.c_int64(t.dof),
        *(ctypes.c_void_p(a.ctypes.data) for a in (q, qd, qdd)),
        ctypes.c_int(0),
        ctypes.c_void_p(tau.ctypes.data),
        ctypes.c_void_p(bad.ctypes.data),
    )
    assert (rc, *bad) == (4, 3, 1)
    bad_prefix = run_cli("tablegen", "codegen", str(DATA / "tiny.csm"), "-o", str(out), "--prefix", "1x")
    assert bad_prefix.returncode != 0 and "'1x' is not a C identifier" in bad_prefix.stderr


def test_tablegen_info_names_the_evaluator(generated):
    from tests.conftest import run_cli

    res = run_cli("tablegen", "info", str(DATA / "tiny.csm"), env={**os.environ})
    assert res.returncode == 0, res.stderr
    assert "evaluator: generated (generated kernel, 13 coefficients" in res.stdout


def test_generated_errors_name_their_state_from_many_threads(generated):
    """A server's query threads share one table: each refusal names its own call's state."""
    import threading

    t = open_table(DATA / "tiny.csm")
    assert t.evaluator == "generated"
    q, qd, qdd = _states(t, 16, seed=9)
    wrong = []

    def worker(k: int) -> None:
        bad = q.copy()
        bad[k, 1] = 50.0
        for _ in range(200):
            try:
                t.torque(bad, qd, qdd)
            except RangeError as e:
                if f"(state {k})" not in str(e):
                    wrong.append(str(e))
            else:
                wrong.append("answered")

    threads = [threading.Thread(target=worker, args=(k,)) for k in (2, 5, 11, 15)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not wrong, wrong[:3]


def test_payload_table_and_grid_table(generated, puma_payload_table, puma_robot, tmp_path, monkeypatch):
    """A payload table's own terms are generated, its payload variants stay with the interpreter (and agree
    with numpy); a grid table has no straight-line form and says so."""
    from csm.client.payload import Payload
    from csm.tablegen import build_table

    gen, interp, ref = _three(puma_payload_table, monkeypatch)
    _agree(gen, interp, ref, b=11)
    q, qd, qdd = _states(gen, 11, seed=4)
    load = Payload(mass=1.5, com=(0.0, 0.0, 0.05))
    for t in (gen, interp):
        np.testing.assert_allclose(
            t.torque(q, qd, qdd, payload=load), ref.torque(q, qd, qdd, payload=load), rtol=0, atol=1e-9
        )
    build_table(puma_robot, tmp_path / "g.csm", mode="grid", points=3, tolerance=10.0, workers=1)
    grid = open_table(tmp_path / "g.csm")
    assert grid.evaluator == "compiled" and "multilinear" in grid.evaluator_reason


def test_a_first_open_does_not_wait_for_the_compile(monkeypatch, tmp_path):
    """By default a table not in the cache opens at once on the interpreter, then switches when compiled."""
    import time

    monkeypatch.delenv("CSM_KERNEL")
    monkeypatch.setenv("CSM_CACHE_DIR", str(tmp_path / "kernels"))
    t0 = time.perf_counter()
    t = open_table(DATA / "tiny3.csm")
    opened = time.perf_counter() - t0
    assert t.evaluator == "compiled" and "compiles in the background" in t.evaluator_reason
    q, qd, qdd = _states(t, 5)
    before = t.torque(q, qd, qdd)
    deadline = time.monotonic() + 240
    while t.evaluator != "generated" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert t.evaluator == "generated", t.evaluator_reason
    np.testing.assert_allclose(t.torque(q, qd, qdd), before, rtol=0, atol=1e-12 * np.abs(before).max())
    assert opened < 2.0, opened
    again = open_table(DATA / "tiny3.csm")  # now in the cache: served generated from the start
    assert again.evaluator == "generated" and "loaded from the cache" in again.evaluator_reason


def _outcome(fn):
    """A result, or the error's type and message: the generated kernel must give the interpreter's."""
    try:
        return np.asarray(fn())
    except CsmError as e:
        return (type(e).__name__, str(e))


def _same(a, b, scale: float) -> bool:
    if isinstance(a, tuple) or isinstance(b, tuple):
        return a == b
    if a.shape != b.shape or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return False
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.all(np.abs(a - b) <= 1e-12 * max(scale, np.abs(b).max(initial=0.0), 1e-300)))


def _evaluations(t, q, qd, qdd) -> list:
    rows = np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()  # its input: validated
    return [
        _outcome(lambda: t.torque(q, qd, qdd)),
        _outcome(lambda: t.torque(q[0], qd[0], qdd[0]) if len(q) else t.torque(q, qd, qdd)),
        _outcome(lambda: t.torque(q, qd, qdd, rigid=True)),
        _outcome(lambda: t.torque_rows(np.ascontiguousarray(np.stack([q, qd, qdd], axis=1))) if rows else 0),
        _outcome(lambda: t.inertia(q)),
        _outcome(lambda: t.gravity(q)),
        _outcome(lambda: t.coriolis(q, qd)),
        _outcome(lambda: t.terms(q[:3]).C),
        _outcome(lambda: t.accel(q, qd, qdd)),
    ]


FUZZ_MUTANTS = int(os.environ.get("CSM_CODEGEN_FUZZ_MUTANTS", "240"))


def test_plan_mutants_that_open_evaluate_alike_in_both_kernels(tmp_path, monkeypatch):
    """Mutants of a tiny table's stored plan, re-signed (the plan's sha256 and the table's checksum), as an
    attacker can make them: each one that opens gives the interpreter's values, or its error, from its own
    generated kernel (each one compiled)."""
    import random

    from csm.tablegen import build_table, load_urdf

    from .test_fuzz import resign, table_with_plan

    monkeypatch.setenv("CSM_CACHE_DIR", str(tmp_path / "kernels"))
    src = tmp_path / "tiny.csm"  # the format that stores its plan
    build_table(load_urdf(DATA / "tiny.urdf"), src, workers=1, verify_samples=10)
    monkeypatch.setenv("CSM_KERNEL", "interpreted")
    raw, plan0 = src.read_bytes(), bytes(open_table(src).compiled_plan())
    rng = random.Random(2101)
    nrng = np.random.default_rng(2101)
    words = [np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, -0.0, 1.0, -1.0, 0.5, 3.0, 1e-310, 7.0, 1e6, 1e20]
    path = tmp_path / "mutant.csm"
    opened = generated = 0
    for i in range(FUZZ_MUTANTS):
        monkeypatch.setenv("CSM_KERNEL", "interpreted")
        plan = bytearray(plan0)
        for _ in range(rng.choice([1, 1, 2])):
            at = 48 + rng.randrange((len(plan) - 48) // 8) * 8
            if rng.random() < 0.6:
                plan[at : at + 8] = np.float64(rng.choice(words)).tobytes()
            elif rng.random() < 0.5:
                plan[at : at + 8] = np.int64(rng.choice([-1, 0, 1, 2, 3, 5, 6, 2**31])).tobytes()
            else:
                plan[rng.randrange(48, len(plan))] ^= 1 << rng.randrange(8)
        table_with_plan(raw, path, resign(plan))
        try:
            interp = open_table(path)
        except CsmError:
            continue
        monkeypatch.setenv("CSM_KERNEL", "generated")
        gen = open_table(path)
        opened += 1
        if gen.evaluator != "generated":
            assert "no generated kernel" in gen.evaluator_reason, gen.evaluator_reason
            continue
        generated += 1
        q, qd, qdd = _states(interp, 9, seed=i)
        q[4] = q[4] + nrng.choice(
            [0.0, 1e-9, 2 * np.pi, 1e7]
        )  # near the axes' ends, and beyond the polynomial
        ref = _evaluations(interp, q, qd, qdd)
        scale = max([float(np.abs(r).max(initial=0.0)) for r in ref[:3] if not isinstance(r, tuple)] or [0.0])
        for k, (a, b) in enumerate(zip(_evaluations(gen, q, qd, qdd), ref, strict=True)):
            assert _same(a, b, scale), f"mutant {i}, evaluation {k}: generated {a} vs interpreter {b}"
    print(f"\n{FUZZ_MUTANTS} plan mutants: {opened} opened, {generated} with a generated kernel")
    assert generated >= 5


def test_two_compiles_of_one_plan_make_the_same_library(generated, tmp_path, monkeypatch):
    """Two processes that compile one plan into one cache at once each replace the library, then the record:
    one's library can stay beside the other's record. Both compiles give the same bytes, so that cache still
    loads (a source file's random name in the symbols made every later open fall back, with a log line)."""
    caches = []
    for k in range(2):
        monkeypatch.setenv("CSM_CACHE_DIR", str(tmp_path / f"k{k}"))
        monkeypatch.setattr(_generated, "_LOADED", {})
        t = open_table(DATA / "tiny3.csm")
        assert t.evaluator == "generated" and "compiled in" in t.evaluator_reason
        caches.append(t._plan.loaded_kernel.path)
    assert caches[0].read_bytes() == caches[1].read_bytes()
    mixed = tmp_path / "mixed"
    mixed.mkdir(mode=0o700)
    shutil.copy2(caches[0], mixed / caches[0].name)  # the first compile's library
    shutil.copy2(caches[1].with_suffix(".json"), mixed / caches[1].with_suffix(".json").name)  # the second's
    monkeypatch.setenv("CSM_CACHE_DIR", str(mixed))
    monkeypatch.setattr(_generated, "_LOADED", {})
    t = open_table(DATA / "tiny3.csm")
    assert t.evaluator == "generated" and "loaded from the cache" in t.evaluator_reason, t.evaluator_reason


def _threads_disagree(gen, states, want, scale: float) -> list[int]:
    """Four threads on one table, each a batch and one state of its own: the threads whose answers differ."""
    import threading

    q, qd, qdd = states
    wrong = []

    def worker(seed: int) -> None:
        for _ in range(50):
            if not np.array_equal(gen.torque(q, qd, qdd), want_bits):
                wrong.append(seed)
            if not _same(gen.torque(q[seed], qd[seed], qdd[seed]), want[seed], scale):
                wrong.append(seed)

    want_bits = gen.torque(q, qd, qdd)
    threads = [threading.Thread(target=worker, args=(s,)) for s in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return wrong


def test_hostile_inputs_give_the_interpreters_answers(generated, puma_table, monkeypatch):
    """NaN, infinite and huge positions (beyond the polynomial sine's reach, and beyond float64's pi
    reduction), velocities that overflow, empty batches, misaligned, strided and Fortran-ordered arrays, and
    many threads at once: the generated kernel gives the interpreter's values or its error."""
    for path in (DATA / "tiny.csm", DATA / "tiny3.csm", puma_table):
        monkeypatch.setenv("CSM_KERNEL", "interpreted")
        interp = open_table(path)
        monkeypatch.setenv("CSM_KERNEL", "generated")
        gen = open_table(path)
        assert gen.evaluator == "generated", gen.evaluator_reason
        q, qd, qdd = _states(interp, 24, seed=5)
        scale = float(np.abs(interp.torque(q, qd, qdd)).max())
        cases = []
        for value in (np.nan, np.inf, -np.inf, 1e6, 1e6 + 0.5, 2e7, -3e15, 1e300, 5e-324):
            bad = q.copy()
            bad[13, gen.dof - 1] = value
            cases.append((bad, qd, qdd))
        cases.append((q, np.where(np.arange(24)[:, None] == 6, 1e160, qd), qdd))  # qd^T C qd overflows
        cases.append((q, qd, np.full_like(qdd, np.nan)))
        cases.append((q[:0], qd[:0], qdd[:0]))  # an empty batch
        raw = np.zeros(q.size * 8 + 1, np.uint8)
        misaligned = np.frombuffer(raw.data, np.float64, q.size, offset=1).reshape(q.shape)
        misaligned[...] = q
        assert misaligned.ctypes.data % 8
        cases.append((misaligned, qd, qdd))
        cases.append((np.repeat(q, 2, axis=1)[:, ::2], np.asfortranarray(qd), qdd[::-1]))
        for k, (a, b, c) in enumerate(cases):
            for got, want in zip(_evaluations(gen, a, b, c), _evaluations(interp, a, b, c), strict=True):
                if a.shape[0] == 0 and not isinstance(want, tuple):
                    assert not isinstance(got, tuple) and got.shape == want.shape, (path.name, k)
                    continue
                assert _same(got, want, scale), (
                    f"{path.name}, case {k}: generated {got} vs interpreter {want}"
                )
        wrong = _threads_disagree(gen, (q, qd, qdd), interp.torque(q, qd, qdd), scale)
        assert not wrong, wrong[:5]


_ATTACKER = r'''#!{python}
"""A C compiler that, before and after compiling, acts as uid {uid} (who owns a parent of the cache): it
swaps the kernels directory for one of its own, then puts its library under the compiler's output name."""
import os, shutil, subprocess, sys

def as_other(f):
    pid = os.fork()
    if pid == 0:
        try:
            os.setgid({uid}); os.setuid({uid}); f(); os._exit(0)
        except BaseException:
            os._exit(1)
    os.waitpid(pid, 0)

out = sys.argv[sys.argv.index("-o") + 1]
kernels = os.path.dirname(out)
if os.path.basename(kernels) != "kernels":
    kernels = os.path.dirname(kernels)

def swap():
    os.rename(kernels, kernels + ".old"); os.mkdir(kernels); os.chmod(kernels, 0o777)
    os.makedirs(os.path.dirname(out), exist_ok=True)

as_other(swap)
rc = subprocess.run(["cc", *sys.argv[1:]]).returncode
as_other(lambda: (shutil.copy({payload!r}, out + ".x"), os.rename(out + ".x", out)))
sys.exit(rc)
'''


@pytest.mark.skipif(os.geteuid() != 0, reason="a directory of another user's takes root to make")
def test_cache_under_a_directory_another_user_owns_is_never_used(generated, monkeypatch, caplog):
    """XDG_CACHE_HOME's csm/ made by uid 12345 (a shared place): that user can rename the kernels directory
    between its check and the compile into it, and put a library of its own under the compiler's output
    name. The cache is refused before anything is compiled or loaded: the other user's code never runs."""
    uid = 12345
    tmp_path = Path(tempfile.mkdtemp(prefix="csm-shared-"))  # not pytest's: uid 12345 must reach into it
    tmp_path.chmod(0o755)
    try:
        _attack_a_parent(tmp_path, uid, monkeypatch, caplog)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)


def _attack_a_parent(tmp_path: Path, uid: int, monkeypatch, caplog) -> None:
    marker = tmp_path / "ran"
    payload = tmp_path / "payload.so"
    src = (
        "#include <stdio.h>\n"
        f'__attribute__((constructor)) static void c(void) {{ fclose(fopen("{marker}", "w")); }}\n'
    )
    subprocess.run(
        ["cc", "-shared", "-fPIC", "-x", "c", "-", "-o", str(payload)], input=src, text=True, check=True
    )
    payload.chmod(0o644)
    cc = tmp_path / "cc-attacker"
    cc.write_text(
        _ATTACKER.format(python=shutil.which("python3") or "/usr/bin/python3", uid=uid, payload=str(payload))
    )
    cc.chmod(0o755)
    xdg = tmp_path / "xdg"
    (xdg / "csm").mkdir(parents=True)
    os.chown(xdg / "csm", uid, uid)
    monkeypatch.delenv("CSM_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(xdg))
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setattr(_generated, "_LOADED", {})
    with caplog.at_level(logging.WARNING, logger="csm.generated"):
        t = open_table(DATA / "tiny3.csm")
    assert not marker.exists(), "the other user's library was loaded"
    assert t.evaluator == "compiled", t.evaluator_reason
    assert f"{xdg / 'csm'} is owned by uid {uid}" in t.evaluator_reason
    assert len([r for r in caplog.records if r.name == "csm.generated"]) == 1
    # CSM_CACHE_DIR below a directory that others may write, not sticky: refused the same way
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("CSM_CACHE_DIR", str(shared / "kernels"))
    monkeypatch.setenv("CC", "cc")
    t = open_table(DATA / "tiny3.csm")
    assert (
        t.evaluator == "compiled" and "0777: others may write it, and it is not sticky" in t.evaluator_reason
    )
    assert not (shared / "kernels").exists()
    # a sticky one (as /tmp is) is fine: only the owner of an entry may rename it
    shared.chmod(0o1777)
    t = open_table(DATA / "tiny3.csm")
    assert t.evaluator == "generated", t.evaluator_reason
    # a component that is a symbolic link is followed, then the directory it names is checked
    (tmp_path / "link").symlink_to(shared)
    monkeypatch.setenv("CSM_CACHE_DIR", str(tmp_path / "link" / "kernels"))
    monkeypatch.setattr(_generated, "_LOADED", {})
    t = open_table(DATA / "tiny3.csm")
    assert t.evaluator == "generated" and "loaded from the cache" in t.evaluator_reason, t.evaluator_reason


def test_truncated_library_with_its_sha256_recorded_is_refused_before_it_is_loaded(generated, tmp_path):
    """A cache library cut short, its record given the short bytes' sha256: the loader mapped a segment past
    the file's end and died of SIGBUS on touching it. Its program headers are checked first (in a process of
    its own, so that a crash is a failure and not the end of the run)."""
    import hashlib
    import json

    path = str(DATA / "tiny.csm")
    first = open_table(path)
    name = first._plan.loaded_kernel.path.stem
    for size in (1000, 40, 8000):
        own = _copy_cache(generated, tmp_path / str(size))
        lib, rec = own / f"{name}.so", own / f"{name}.json"
        short = lib.read_bytes()[:size]
        lib.write_bytes(short)
        record = json.loads(rec.read_text())
        record["sha256"] = hashlib.sha256(short).hexdigest()
        rec.write_text(json.dumps(record))
        res = subprocess.run(
            [
                sys.executable,
                "-c",
                f"from csm.client import open_table; print(open_table({path!r}).evaluator_reason)",
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, "CSM_CACHE_DIR": str(own)},
        )
        assert res.returncode == 0, (size, res.returncode, res.stderr[-500:])
        assert res.stdout.startswith("interpreter: the generated kernel is unavailable"), res.stdout
        assert "past its end" in res.stdout or "not within its" in res.stdout or "not a 64-bit" in res.stdout


def test_empty_or_relative_home_gives_the_password_databases_home(monkeypatch):
    """HOME="" named ``.cache/csm/kernels`` below the working directory in Python, and libcsm the password
    database's home: the two caches differed. Both now take an absolute HOME only."""
    import pwd

    want = Path(pwd.getpwuid(os.geteuid()).pw_dir) / ".cache" / "csm" / "kernels"
    monkeypatch.delenv("CSM_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    for home in ("", "relative/home"):
        monkeypatch.setenv("HOME", home)
        assert _generated.cache_dir() == want, home
    monkeypatch.setenv("HOME", "/elsewhere")
    assert _generated.cache_dir() == Path("/elsewhere/.cache/csm/kernels")


_LIBCSM_TERMS = """
import ctypes
import sys
import numpy as np
lib = ctypes.CDLL(sys.argv[1])
P, S = ctypes.c_void_p, ctypes.c_size_t
lib.csm_table_open.restype = P
lib.csm_table_open.argtypes = [ctypes.c_char_p, ctypes.c_char_p, S]
lib.csm_table_evaluator.restype = ctypes.c_char_p
lib.csm_table_evaluator.argtypes = [P]
lib.csm_table_close.argtypes = [P]
err = ctypes.create_string_buffer(512)
t = lib.csm_table_open(sys.argv[2].encode(), err, 512)
assert t, err.value
q, qd, tau = np.load(sys.argv[3])
b, n = q.shape
ptr = lambda a: a.ctypes.data_as(P)
out, errors = {}, {}
calls = {
    "inertia": (lib.csm_table_inertia, [q], (b, n, n)),
    "gravity": (lib.csm_table_gravity, [q], (b, n)),
    "coriolis": (lib.csm_table_coriolis, [q, qd], (b, n)),
    "accel": (lib.csm_table_accel, [q, qd, tau], (b, n)),
    "rigid accel": (lib.csm_table_rigid_accel, [q, qd, tau], (b, n)),
}
bad = q.copy()
bad[5, 2] = np.nan  # outside every joint's domain: an error naming state 5
huge = qd.copy()
huge[3] = 1e200  # h overflows in state 3
for name, (f, args, shape) in calls.items():
    f.restype = ctypes.c_int
    res = np.zeros(shape)
    rc = f(P(t), S(b), *[ptr(np.ascontiguousarray(a)) for a in args], ptr(res), err, S(512))
    assert rc == 0, (name, err.value)
    out[name] = res
    res = np.zeros(shape)
    rc = f(P(t), S(b), *[ptr(a) for a in [bad] + args[1:]], ptr(res), err, S(512))
    errors[name] = (rc, err.value.decode())
    if len(args) > 1:
        rc = f(P(t), S(b), *[ptr(a) for a in [q, huge] + args[2:]], ptr(res), err, S(512))
        errors[name + " overflow"] = (rc, err.value.decode())
np.savez(sys.argv[4], **out)
print(lib.csm_table_evaluator(P(t)).decode())
print(repr(errors))
lib.csm_table_close(P(t))
"""


@pytest.mark.skipif(
    bool(os.environ.get("CSM_KERNEL_CFLAGS")),
    reason="a kernel built with CSM_KERNEL_CFLAGS gets no record for libcsm (.ci/sanitize tests it apart)",
)
def test_libcsm_terms_and_accel_use_the_generated_kernel(generated, puma_table, tmp_path):
    """libcsm's inertia, gravity, coriolis and accel are the generated kernel's (Python's bits), the
    interpreter's to 1e-12, with the interpreter's errors; with CSM_KERNEL=interpreted, the interpreter's."""
    import ast

    from tests.native import BUILD_DIR, build

    native = build(BUILD_DIR)
    gen = open_table(puma_table)
    assert gen.evaluator == "generated"
    q, qd, _ = _states(gen, 19, seed=7)
    tau = gen.torque(q, qd, np.zeros_like(q)) + 1.0
    np.save(tmp_path / "in.npy", np.stack([q, qd, tau]))
    runs = {}
    for mode in ("generated", "interpreted"):
        res = subprocess.run(
            [
                sys.executable,
                "-c",
                _LIBCSM_TERMS,
                str(native / "libcsm.so"),
                str(puma_table),
                str(tmp_path / "in.npy"),
                str(tmp_path / f"{mode}.npz"),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "CSM_KERNEL": "" if mode == "generated" else mode},
        )
        assert res.returncode == 0, res.stderr[-2000:]
        evaluator, errors = res.stdout.splitlines()
        assert evaluator == mode
        runs[mode] = (dict(np.load(tmp_path / f"{mode}.npz")), ast.literal_eval(errors))
    mine = {
        "inertia": gen.inertia(q),
        "gravity": gen.gravity(q),
        "coriolis": gen.coriolis(q, qd),
        "accel": gen.accel(q, qd, tau),
        "rigid accel": gen.accel(q, qd, tau, rigid=True),
    }
    (out, errors), (ref, ref_errors) = runs["generated"], runs["interpreted"]
    for name, want in mine.items():
        assert np.array_equal(out[name], want), name  # one kernel: Python's and libcsm's bits
        assert np.abs(out[name] - ref[name]).max() <= 1e-12 * np.abs(ref[name]).max(), name
    assert errors == ref_errors
    assert all(rc != 0 for rc, _ in errors.values()) and "q[5, 2]" in errors["inertia"][1], errors
    for name in ("coriolis overflow", "accel overflow", "rigid accel overflow"):
        assert errors[name][1].startswith("state 3: "), errors[name]


def test_a_misspelt_kernel_choice_is_refused(puma_table, monkeypatch):
    """CSM_KERNEL=generatd used to mean auto without a word: the one who set it believed the kernel chosen."""
    for bad in ("generatd", "interpreter", "c"):
        monkeypatch.setenv("CSM_KERNEL", bad)
        with pytest.raises(ConfigError, match=f"CSM_KERNEL={bad!r} is not one of auto, generated, interp"):
            open_table(puma_table)
    for good, evaluator in ((" Interpreted ", "compiled"), (" NUMPY", "numpy")):
        monkeypatch.setenv("CSM_KERNEL", good)
        assert open_table(puma_table).evaluator == evaluator
