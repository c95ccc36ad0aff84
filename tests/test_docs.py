"""Every shell and Python block of README.md and docs/, run as written.

Blocks fenced as ``sh``, ``bash`` or ``python`` are run in document order, in one working directory per
session whose ``data/``, ``bench/`` and ``client/`` are the repository's and whose ``out/`` starts with the
PUMA 560 tables the docs name (built once, by the session's fixtures). Each block runs in a network
namespace of its own (``unshare -n``, loopback only) when the machine allows it, so that port 7447 and
multicast scouting are the block's alone; otherwise its port 7447 is moved to a free port.

An HTML comment on the line before a block's fence tells the test what the block needs:

- ``<!-- docs-test: server out/puma560.csm ... -->``: a ``csm-server`` of those tables on
  ``tcp/127.0.0.1:7447``, started before the block and stopped after it;
- ``<!-- docs-test: slow -->``: the block runs for many seconds (marked ``slow``);
- ``<!-- docs-test: skip (reason) -->``: the block is not run, for the reason given (another machine,
  Foxglove, the whole test suite).

The README's set-up step (a virtual environment and ``pip install``) is what ``.ci/run`` does before the
tests; here it is the environment the tests run in, so that step alone is replaced by ``true``.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from .conftest import ROOT, free_port

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
RUN = {"sh": "sh", "bash": "sh", "shell": "sh", "python": "python"}
FENCE = re.compile(r"^(\s*)```(\S*)\s*$")
MARK = re.compile(r"^\s*<!-- docs-test: (.*?) -->\s*$")
SETUP = "python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[tablegen]'"
PORT = "7447"
BLOCK_TIMEOUT = 280  # under pytest's 300 s, so that a hung block shows its output


@dataclass
class Block:
    path: Path
    line: int
    lang: str
    text: str
    marks: list[str] = field(default_factory=list)

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    def mark(self, name: str) -> str | None:
        for m in self.marks:
            if m == name or m.startswith(name + " "):
                return m[len(name) :].strip()
        return None


def doc_blocks(paths=DOCS) -> list[Block]:
    """Every fenced block of the docs, with the ``docs-test`` marks on the lines just before it."""
    out = []
    for path in paths:
        lines = path.read_text().splitlines()
        marks: list[str] = []
        i = 0
        while i < len(lines):
            m, f = MARK.match(lines[i]), FENCE.match(lines[i])
            if m:
                marks.append(m.group(1))
            elif f:
                indent, lang = f.groups()
                body = []
                i += 1
                while i < len(lines) and not re.match(rf"^{indent}```\s*$", lines[i]):
                    body.append(lines[i][len(indent) :])
                    i += 1
                out.append(Block(path, i - len(body), lang, "\n".join(body) + "\n", marks))
                marks = []
            elif lines[i].strip():
                marks = []
            i += 1
    return out


def runnable() -> list[Block]:
    return [b for b in doc_blocks() if b.lang in RUN]


def _params():
    for b in runnable():
        marks = [pytest.mark.slow] if b.mark("slow") is not None else []
        yield pytest.param(b, id=b.id, marks=marks)


def _can_isolate() -> bool:
    if os.environ.get("CSM_DOCS_NO_NAMESPACE"):  # the fallback, tried on a machine with namespaces
        return False
    if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("ip"):
        return False
    r = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True)
    return r.returncode == 0


ISOLATE = _can_isolate()


@pytest.fixture(scope="session")
def docs_work(tmp_path_factory, puma_table, puma_payload_table) -> Path:
    """The working directory the blocks run in: the repository's data/, bench/ and client/, and out/ with
    the PUMA 560 tables the docs name."""
    work = tmp_path_factory.mktemp("docs")
    for name in ("data", "client", "server", "tablegen", "tests"):
        (work / name).symlink_to(ROOT / name)
    # A copy, not a link: the benches start their processes from the checkout they are in, with paths
    # relative to it, as from the repository.
    shutil.copytree(ROOT / "bench", work / "bench", ignore=shutil.ignore_patterns("__pycache__"))
    (work / "out").mkdir()
    shutil.copy(puma_table, work / "out" / "puma560.csm")
    shutil.copy(puma_payload_table, work / "out" / "puma560_payload.csm")
    return work


def _env(work: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(work)  # python -m bench.* from the working directory, as from a checkout
    env["PIP_NO_INDEX"] = "1"  # pip install of what is installed already; nothing is fetched
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["XDG_CACHE_HOME"] = str(work / ".cache")
    # $HOME/.local, where docs/native.md installs libcsm, in the working directory; cargo keeps its own
    home = Path.home()
    env.setdefault("CARGO_HOME", str(home / ".cargo"))
    env.setdefault("RUSTUP_HOME", str(home / ".rustup"))
    env["HOME"] = str(work / "home")
    (work / "home").mkdir(exist_ok=True)
    env.pop("ZENOH_RUNTIME", None)
    return env


def _ensure_table(work: Path, rel: str) -> None:
    """A table a server mark names and no block before has built (a block run alone)."""
    path = work / rel
    if path.exists():
        return
    builders = {
        "out/panda.csm": [
            "csm-tablegen",
            "build",
            str(_erd_urdf("panda_description/urdf/panda.urdf")),
            "-o",
            rel,
            "--drives",
            "data/panda.drives.json",
            "--lock",
            "panda_finger_joint1=0.02",
            "--lock",
            "panda_finger_joint2=0.02",
            "--no-progress",
        ],
    }
    if rel not in builders:
        raise AssertionError(f"no block before builds {rel}, and the test has no recipe for it")
    subprocess.run(builders[rel], cwd=work, env=_env(work), check=True, capture_output=True, timeout=600)


def _erd_urdf(rel: str) -> Path:
    import sysconfig

    return Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix/share/example-robot-data/robots" / rel


def run_block(
    block: Block, work: Path, prelude=(), timeout: float = BLOCK_TIMEOUT, strict: bool | None = None
):
    """Run one block in ``work`` (in a network namespace of its own when possible), with the server its
    mark asks for, after the shell lines of ``prelude``; returns the completed process (stdout and stderr
    together). ``strict`` runs a shell block with ``bash -eo pipefail`` (by default, unless it reads $?)."""
    text = block.text.replace(SETUP, "true")
    isolate = ISOLATE and block.mark("network") is None
    port = PORT
    if not isolate:
        port = str(free_port())
        text = text.replace(f":{PORT}", f":{port}")
    tables = (block.mark("server") or "").split()
    for t in tables:
        _ensure_table(work, t)
    src = work / (".block.py" if RUN[block.lang] == "python" else ".block.sh")
    src.write_text(text)
    # Every command of a shell block must succeed, not only its last: a reader runs them one by one. A block
    # that reads $? handles its failures itself (the README's first), and runs as bash runs it.
    strict = "" if "$?" in text else " -eo pipefail"
    run = (
        f"{shlex.quote(sys.executable)} {src.name}"
        if RUN[block.lang] == "python"
        else f"bash{strict} {src.name}"
    )
    script = ["set -u", "rm -f .server.log"]
    if isolate:
        script.append("ip link set lo up")
    if "cmake -S client/native" in text:
        if not all(shutil.which(t) for t in ("cmake", "cc", "c++")):
            pytest.skip(f"{block.id} needs CMake and a C and C++ compiler")
        if os.environ.get("CSM_CARGO_DIR"):  # as tests/native.py: reuse a cargo target directory
            script.append('cmake -S client/native -B build -DCSM_CARGO_DIR="$CSM_CARGO_DIR" > /dev/null')
    script += [line.replace(f":{PORT}", f":{port}") for line in prelude]
    if tables:
        script += [
            f"csm-server {' '.join(tables)} --listen tcp/127.0.0.1:{port} > .server.log 2>&1 & srv=$!",
            "for i in $(seq 1200); do grep -q '^ready:' .server.log && break",
            "  kill -0 $srv 2>/dev/null || { echo 'docs test: no server'; cat .server.log; exit 97; }",
            "  sleep 0.1; done",
        ]
    script += [run, "rc=$?"]
    if tables:
        script += ['kill $srv; wait $srv || echo "docs test: the server exited $?"', "cat .server.log >&2"]
    script.append("exit $rc")
    cmd = ["bash", "-c", "\n".join(script)]
    if isolate:
        cmd = ["unshare", "-n", *cmd]
    # Output to a file, not a pipe: what a block leaves running in the background would hold a pipe open.
    log = work / ".block.log"
    with open(log, "w") as out_file:
        proc = subprocess.Popen(
            cmd, cwd=work, env=_env(work), stdout=out_file, stderr=subprocess.STDOUT, start_new_session=True
        )
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        finally:
            try:  # what the block left running
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
    out = log.read_text(errors="replace")
    if proc.returncode == -signal.SIGKILL:
        raise AssertionError(f"{block.id} ran for more than {timeout} s:\n{out[-4000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, "")


@pytest.mark.parametrize("block", list(_params()))
def test_block_runs_as_written(block: Block, docs_work: Path):
    reason = block.mark("skip")
    if reason is not None:
        pytest.skip(f"{block.id}: marked {reason or 'skip'} in the doc")
    r = run_block(block, docs_work)
    assert r.returncode == 0, (
        f"{block.id} exited {r.returncode}:\n{block.text}\n--- output ---\n{r.stdout[-6000:]}"
    )


def test_every_skip_says_why():
    """A skipped block names what it needs, and nothing else is skipped: the docs test runs the rest."""
    for b in runnable():
        reason = b.mark("skip")
        if reason is not None:
            assert re.fullmatch(r"\((needs|runs) [^)]+\)", reason), (
                f"{b.id}: skip without a reason: {reason!r}"
            )


def test_blocks_that_query_a_server_say_which():
    """A block that queries the README's endpoint either starts its server or has a server mark."""
    for b in runnable():
        if b.mark("skip") is not None:
            continue
        queries = f"127.0.0.1:{PORT}" in b.text
        starts = "csm-server" in b.text and "&" in b.text
        if queries and not starts:
            assert b.mark("server"), f"{b.id} queries a server but has no docs-test server mark"


def test_the_ci_runs_the_readme_quickstart():
    """`.ci/run` runs the README's first block, cut out by its own ``sed``: that cut is this test's block."""
    ci = (ROOT / ".ci" / "run").read_text()
    cut = re.search(r"sed -n '(/\^Set up, build the PUMA 560 table/[^']*)' README\.md \| sed '1d;\$d'", ci)
    assert cut, "the README's first command is no longer cut out by .ci/run as this test expects"
    extracted = subprocess.run(
        ["bash", "-c", f"sed -n '{cut.group(1)}' README.md | sed '1d;$d'"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert extracted == _quickstart().text
    assert SETUP in extracted, "the test replaces the README's set-up step; keep the two in step"


def test_the_ci_runs_the_readme_test_command():
    """Every step of the README's test command is a line of `.ci/run` (quiet pip aside): a README that says
    `python -m tests.native && python -m pytest` while CI runs pytest alone would be a command never run."""
    (block,) = [b for b in doc_blocks([ROOT / "README.md"]) if "-m pytest" in b.text]
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    ci = {" ".join(line.replace(" -q ", " ").split()) for line in lines}
    steps = [" ".join(step.split()) for step in block.text.replace("\\\n", " ").split("&&")]
    assert len(steps) >= 2 and steps[-1] == ".venv/bin/python -m pytest", steps
    assert " && ".join(steps[:2]) in ci, f"{steps[:2]} is not a line of .ci/run"
    assert all(step in ci for step in steps[2:]), f"{steps[2:]} are not lines of .ci/run"


def _quickstart() -> Block:
    return next(b for b in doc_blocks([ROOT / "README.md"]) if b.lang in RUN)


def test_quickstart_fails_visibly_when_its_server_cannot_serve(docs_work: Path):
    """Another process on port 7447 (here a server of another PUMA table): the quickstart's server exits 2,
    and although the client gets an answer from the other server, the command fails and says so."""
    other = [
        f"csm-server out/puma560_payload.csm --listen tcp/127.0.0.1:{PORT} > .other.log 2>&1 & other=$!",
        "for i in $(seq 600); do grep -q '^ready:' .other.log && break; sleep 0.1; done",
    ]
    r = run_block(_quickstart(), docs_work, prelude=other, strict=False)  # as .ci/run runs it
    assert r.returncode == 1, r.stdout[-4000:]
    assert "exit status 1" in r.stdout


def test_quickstart_gives_the_clients_exit_status(docs_work: Path):
    """Port 7447 taken by a server of ``puma560`` with a two-joint table: the quickstart's own server cannot
    listen, and the client's six-joint query is refused (exit 2). The quickstart exits 2, the client's status,
    where ``; kill %1; wait`` made it exit 0."""
    other = [
        "csm-tablegen build tests/data/tiny.urdf -o out/puma560_2dof.csm --name puma560 --no-progress"
        " > /dev/null",
        f"csm-server out/puma560_2dof.csm --listen tcp/127.0.0.1:{PORT} > .other.log 2>&1 &",
        "for i in $(seq 600); do grep -q '^ready:' .other.log && break; sleep 0.1; done",
    ]
    r = run_block(_quickstart(), docs_work, prelude=other, strict=False)  # as .ci/run runs it
    assert r.returncode == 2, r.stdout[-4000:]
    assert "error: " in r.stdout and "exit status 2" in r.stdout, r.stdout[-4000:]


def test_the_cli_says_what_the_quickstart_torque_includes(server_factory, puma_table):
    """The README's quickstart numbers, and the line the CLI prints beside them: joint 1's 27.2 N m is the
    drives' friction, against -0.40 N m for the rigid body."""
    from .conftest import run_cli

    server = server_factory([puma_table])
    state = ["--q", "0", "0.7854", "-3.1416", "0", "0.7854", "0", "--qd", "0.5", *"00000", "--qdd", "0", "1"]
    state += ["0"] * 4
    ask = ["torque", "--connect", server.endpoint, "--robot", "puma560", "--timeout", "20", *state]
    full, rigid = run_cli("client", *ask), run_cli("client", *ask, "--rigid")
    assert full.returncode == 0 and rigid.returncode == 0, full.stderr + rigid.stderr
    assert "joint_1           27.2279338" in full.stdout and "joint_1          -0.404361586" in rigid.stdout
    assert "plus the table's rotor inertia and drive friction (--rigid: without them)" in full.stdout
    assert "the rigid body alone" in rigid.stdout
    readme = (ROOT / "README.md").read_text()
    assert "27.2279338" in readme and "-0.40 N m" in readme


def _anchors(path: Path) -> set[str]:
    """GitHub's anchors for a page's headings."""
    out = set()
    for m in re.finditer(r"^#+ (.*)$", path.read_text(), re.M):
        out.add(re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-"))
    return out


def test_links_between_the_pages_resolve():
    """Every relative link of the README and docs/ names a file that exists, and a heading of it."""
    bad = []
    for path in DOCS:
        text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                bad.append(f"{path.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                bad.append(f"{path.relative_to(ROOT)}: {target} (no such heading)")
    assert not bad, "\n".join(bad)
