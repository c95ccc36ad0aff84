"""Packaging: every command line says its version; the wheel carries the compiled kernel, installs under
``csm`` alone, and runs the quickstart from a fresh virtual environment."""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import time
import zipfile
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import tomllib

from .conftest import ROOT, free_port

COMMANDS = {"csm": "client", "csm-server": "server", "csm-tablegen": "tablegen"}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_line_says_its_version(command):
    """``--version`` was an unknown argument (exit 2) on all three."""
    scripts = Path(sysconfig.get_path("scripts"))
    for argv in ([str(scripts / command)], [sys.executable, "-m", f"csm.{COMMANDS[command]}"]):
        r = subprocess.run([*argv, "--version"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        assert r.stdout == f"{command} {version('csm')}\n", r.stdout


#: What a build of the wheel reads: the project file, the README (its long description) and the packages.
SOURCES = ("pyproject.toml", "README.md", "client", "server", "tablegen")
QUICKSTART = {"q": [0, 0.7854, -3.1416, 0, 0.7854, 0], "qd": [0.5, 0, 0, 0, 0, 0], "qdd": [0, 1, 0, 0, 0, 0]}


def _run(argv, timeout=900, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=timeout, **kw)
    assert r.returncode == 0, f"{argv}: {r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


@pytest.mark.slow
def test_the_wheel_has_the_kernel_installs_under_csm_alone_and_serves_from_a_fresh_venv(tmp_path, puma_table):
    """``pip wheel .``, then the wheel alone in a fresh virtual environment (no system site packages, so a
    missing dependency shows; pip takes numpy, eclipse-zenoh and mcap from the registry, as CI does) runs
    the quickstart: csm-server serves a table built here, csm torque queries it. Installing used to put
    top-level packages ``client``, ``server`` and ``tablegen`` into site-packages. About 3 minutes on a
    loaded 2-core machine (the kernel's compile, and numpy's install)."""

    from csm.client import open_table

    src = tmp_path / "src"  # a copy: a build writes build/ and *.egg-info beside the sources
    src.mkdir()
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "*.egg-info", "build", "target")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=skip)
        else:
            shutil.copy2(ROOT / name, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", tmp_path / "dist", src], env=env)
    (wheel,) = (tmp_path / "dist").glob("csm-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert [n for n in names if re.fullmatch(r"csm/client/_kernel\..+\.so", n)], names
    assert {n.split("/")[0] for n in names} == {"csm", f"csm-{version('csm')}.dist-info"}
    assert {"csm/client/kernel/csm_kernel.h", "csm/client/kernel/csm_plan.h"} <= set(names)

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], env=env)
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", wheel], env=env)
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    (record,) = site.glob("csm-*.dist-info/RECORD")
    tops = {line.split("/")[0] for line in record.read_text().splitlines() if not line.startswith("..")}
    assert tops == {"csm", record.parent.name}, tops
    assert not [n for n in ("client", "server", "tablegen") if (site / n).exists()]
    probe = "from csm.client import _compiled; assert _compiled.available(), 'no compiled kernel'"
    _run([python, "-c", probe], env=env, cwd=tmp_path)
    bins = venv / "bin"
    for command in COMMANDS:
        r = _run([bins / command, "--version"], env=env, cwd=tmp_path)
        assert r.stdout == f"{command} {version('csm')}\n"
    # without the tablegen extra: no table can be built, and the command says what to install
    r = subprocess.run(
        [bins / "csm-tablegen", "build", ROOT / "data" / "puma560.urdf", "-o", tmp_path / "x.csm"],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 2 and "pip install 'csm[tablegen]'" in r.stderr and "Traceback" not in r.stderr

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = subprocess.Popen(
        [bins / "csm-server", puma_table, "--listen", endpoint, "--no-multicast-scouting"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        for line in server.stdout:
            if line.startswith("ready:") or time.monotonic() > deadline:
                break
        assert server.poll() is None, server.stderr.read()
        args = [x for k, v in QUICKSTART.items() for x in (f"--{k}", *map(str, v))]
        r = _run(
            [bins / "csm", "torque", "--connect", endpoint, "--no-multicast-scouting", "--robot", "puma560",
             "--timeout", "20", "--retries", "3", *args, "--json"],
            env=env, cwd=tmp_path, timeout=120,
        )  # fmt: skip
        doc = json.loads(r.stdout)
        table = open_table(puma_table)
        assert doc["checksum"] == table.checksum
        np.testing.assert_array_equal(doc["tau"], table.torque(*QUICKSTART.values()))
    finally:
        server.terminate()
        server.communicate(timeout=30)


def test_the_package_ships_every_header_the_kernel_includes():
    """An sdist carried the kernel's .c files but not its headers, so its build could not compile the
    extension, which is optional: the install would then quietly serve from the numpy reference."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    (ext,) = config["ext-modules"]
    package = ext["name"].rsplit(".", 1)[0]
    base = ROOT / config["package-dir"][package]
    patterns = config.get("package-data", {}).get(package, [])
    todo, seen = [ROOT / s for s in ext["sources"]], set()
    while todo:
        source = todo.pop()
        for name in re.findall(r'^#include "([^"]+)"', source.read_text(), re.M):
            header = (source.parent / name).resolve()
            assert header.is_file(), f"{source.name} includes {name}, which is not there"
            if header not in seen:
                seen.add(header)
                todo.append(header)
    assert seen, "the kernel's sources include no header of their own"
    for header in sorted(seen):
        rel = header.relative_to(base).as_posix()
        assert any(fnmatch.fnmatch(rel, p) for p in patterns), f"{rel} is not in {package}'s package-data"
