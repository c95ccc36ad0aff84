"""The generated kernel (``client/codegen.py``) compiled, cached per user, checked and loaded.

A table's plan is generated as C, compiled once with the system's C compiler into a per-user cache keyed by
the plan's digest, the compiler and its flags, and loaded from there on every later open. Nothing that comes
with a table is ever loaded: a table is data, and the code is made here from its validated plan.

On a CPU with AVX2 and FMA (or not x86-64) the library is the vector build, which picks AVX-512, AVX2 or one
state at a time when it loads (``CSM_GEN_ISA``, :func:`isa_request`, chooses a lower one; ``csm_gen_isa()``
names it; all give the same bits); on an x86-64 CPU without them, the portable C (:func:`vector_cpu`), which
the cache key tells apart. A vector build that its own ``csm_gen_usable`` refuses on this CPU (its flags
could not be read) gives the portable C too, built or loaded from the cache under its own key.

The cache directory (``$XDG_CACHE_HOME/csm/kernels``, else ``~/.cache/csm/kernels``, or ``CSM_CACHE_DIR``)
is created mode 0700 and must be a directory owned by this user with no access for others, below directories
that are root's or this user's and writable by no one else (or sticky); it is opened once and used only
through that descriptor, and the compiler writes into a private directory inside it. Each library is
stored with a record of its sha256; before loading, the library and its record must be regular files owned
by this user, with no access for others, and the library's bytes must have the recorded sha256. The bytes so
checked are the bytes loaded (from an anonymous memory file), so a file swapped after the check is never
loaded. Anything else -- no compiler, a failed or timed-out compile, a full disk, a cache that fails a check
-- gives the interpreter and one log line, never an error.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import functools
import hashlib
import json
import logging
import os
import pwd
import secrets
import shlex
import shutil
import stat
import subprocess
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import codegen
from .errors import ConfigError

__all__ = [
    "FLAGS",
    "ISAS",
    "MAX_COEFFICIENTS",
    "GeneratedPlan",
    "attach",
    "cache_dir",
    "isa_request",
    "load",
    "mode",
]

log = logging.getLogger("csm.generated")

#: The compiler's flags. -ffp-contract=off: no fused multiply-adds, so that the vector and scalar code give
#: the same bits; no -march=native (the vector code is built for each ISA and chosen at load).
FLAGS = (
    "-O2",
    "-ffp-contract=off",
    "-fno-math-errno",
    "-fPIC",
    "-shared",
    "-Wno-psabi",
    "-Werror=implicit-function-declaration",
)
#: Tables with more coefficients than this stay with the interpreter unless ``CSM_KERNEL=generated``: the
#: UR5's 1,800 compile in about 30 s here and run at a fraction of the interpreter's time; the xArm7's
#: 101,661 make megabytes of code that compile for minutes and run slower than the interpreter.
MAX_COEFFICIENTS = 20_000
#: Seconds a compile may take before the interpreter serves instead.
COMPILE_TIMEOUT = 600.0
#: The values of ``CSM_GEN_ISA`` (:func:`isa_request`), from the highest.
ISAS = ("avx512", "avx2", "scalar")

_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_INT = ctypes.c_int


class CacheError(OSError):
    """The cache directory or one of its files fails a check."""


class Unusable(OSError):
    """A vector build that this CPU cannot run (its ``csm_gen_usable`` says 0)."""


def isa_request() -> str | None:
    """``CSM_GEN_ISA``: the highest ISA the vector build may use (one of :data:`ISAS`); None: unset or empty.

    ``avx512``: AVX-512 where the CPU has it (the default); ``avx2``: AVX2 and FMA, no AVX-512 instruction
    in the kernel's code; ``scalar``: one state at a time (``codegen``'s module documentation says exactly
    what each runs). Never one the CPU lacks. The same bits whichever serves.

    Raises:
        ConfigError: any other value (spelt exactly so: no other case, no spaces).
    """
    value = os.environ.get("CSM_GEN_ISA")
    if not value:
        return None
    if value not in ISAS:
        raise ConfigError(f"CSM_GEN_ISA={value!r} is not one of {', '.join(ISAS)} (or unset)")
    return value


def cache_dir() -> Path:
    """Where this user's compiled kernels are kept (libcsm's ``cache_dir`` names the same directory)."""
    explicit = os.environ.get("CSM_CACHE_DIR")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "csm" / "kernels"
    home = os.environ.get("HOME")
    if not (home and os.path.isabs(home)):  # as libcsm: an empty or relative HOME is not a home
        try:
            home = pwd.getpwuid(os.geteuid()).pw_dir
        except KeyError:
            raise CacheError(
                f"no cache directory: HOME is {home!r} and uid {os.geteuid()} has no home"
            ) from None
    return Path(home) / ".cache" / "csm" / "kernels"


def _open_cache(path: Path) -> tuple[Path, int]:
    """The cache directory, opened (created 0700 where missing): its resolved path and a descriptor.

    Raises CacheError unless the directory is this user's with no access for others, and every directory
    above it is owned by root or this user and writable by no one else (or sticky, where only the owner of
    an entry may rename it): a directory someone else can rename entries of is a cache they can swap.
    Each component is opened without following a link, below the one checked before it, so the directory
    the descriptor holds is the one checked; every later operation goes through that descriptor.
    """
    euid = os.geteuid()
    real = Path(os.path.realpath(path))
    flags_ = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
    fd = os.open("/", flags_)
    try:
        parts = real.parts
        for i in range(len(parts)):
            here = Path(*parts[: i + 1])
            if i:
                name = parts[i]
                try:
                    nfd = os.open(name, flags_, dir_fd=fd)
                except FileNotFoundError:
                    try:
                        os.mkdir(name, 0o700, dir_fd=fd)
                    except FileExistsError:
                        pass
                    nfd = os.open(name, flags_, dir_fd=fd)
                os.close(fd)
                fd = nfd
            st = os.fstat(fd)
            last = i == len(parts) - 1
            if st.st_uid != euid and (last or st.st_uid != 0):
                whose = "this user" if last else "root or this user"
                raise CacheError(f"cache directory {here} is owned by uid {st.st_uid}, not {whose} ({euid})")
            if last and st.st_mode & 0o077:
                raise CacheError(
                    f"cache directory {here} has mode {stat.S_IMODE(st.st_mode):04o}, expected 0700"
                )
            if not last and st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
                raise CacheError(
                    f"cache directory {real}: {here} has mode {stat.S_IMODE(st.st_mode):04o}: others may "
                    "write it, and it is not sticky"
                )
        return real, fd
    except OSError as e:
        os.close(fd)
        if isinstance(e, CacheError):
            raise
        if e.errno in (errno.ELOOP, errno.ENOTDIR):
            raise CacheError(f"cache directory {real} is not a directory (a symbolic link or a file)") from e
        raise CacheError(f"cache directory {real}: {e.strerror or e}") from e


@contextlib.contextmanager
def _cache():
    """``(path, descriptor)`` of this user's checked cache directory (:func:`_open_cache`), closed after."""
    root, fd = _open_cache(cache_dir())
    try:
        yield root, fd
    finally:
        os.close(fd)


def _exists(name: str, dir_fd: int) -> bool:
    try:
        os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
    except FileNotFoundError:
        return False
    return True


def _private_file(root: Path, name: str, dir_fd: int, chmod: bool = False) -> bytes:
    """A cache file's bytes, read once; raises CacheError unless it is a regular file of this user's, 0600.

    ``chmod``: the compiler's output, which is made 0600 here once it is known to be this user's and
    writable by no one else.
    """
    path = root / name
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK, dir_fd=dir_fd)
    except OSError as e:
        raise CacheError(f"{path}: {e.strerror or e}") from e
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CacheError(f"{path} is not a regular file")
        if st.st_uid != os.geteuid():
            raise CacheError(f"{path} is owned by uid {st.st_uid}, not this user ({os.geteuid()})")
        if chmod and not st.st_mode & 0o022:
            os.fchmod(fd, 0o600)
        elif st.st_mode & 0o077:
            raise CacheError(f"{path} has mode {stat.S_IMODE(st.st_mode):04o}, expected 0600")
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        return b"".join(chunks)
    finally:
        os.close(fd)


def _write_private(name: str, dir_fd: int, data: bytes) -> None:
    """A new file ``name`` (never an existing one, nor through a link), 0600, holding ``data``."""
    fd = os.open(
        name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600, dir_fd=dir_fd
    )
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _tmp_name(prefix: str) -> str:
    return f"{prefix}{secrets.token_hex(8)}"


@functools.cache
def _compiler_identity(cc: str) -> str | None:
    """The compiler's resolved path, size and modification time: part of every cache key."""
    path = shutil.which(cc)
    if path is None:
        return None
    real = os.path.realpath(path)
    st = os.stat(real)
    return f"{real}:{st.st_size}:{st.st_mtime_ns}"


def _compiler() -> str:
    return os.environ.get("CC") or "cc"


def _check_elf(data: bytes, path: Path) -> None:
    """Raise CacheError unless ``data`` is an ELF shared object whose loadable segments are all within it.

    64-bit, little-endian, its program headers and every PT_LOAD segment within its bytes: the loader maps a
    segment past the end of a truncated file, and touching that page is SIGBUS.
    """
    n = len(data)
    if n < 64 or data[:7] != b"\x7fELF\x02\x01\x01" or int.from_bytes(data[16:18], "little") != 3:
        raise CacheError(f"{path} is not a 64-bit little-endian ELF shared object ({n} bytes)")
    phoff = int.from_bytes(data[32:40], "little")
    phentsize = int.from_bytes(data[54:56], "little")
    phnum = int.from_bytes(data[56:58], "little")
    if phentsize != 56 or phnum == 0 or phoff > n or phnum * 56 > n - phoff:
        raise CacheError(f"{path}: its program headers are not within its {n} bytes")
    for k in range(phnum):
        h = data[phoff + 56 * k : phoff + 56 * (k + 1)]
        if int.from_bytes(h[0:4], "little") != 1:  # PT_LOAD
            continue
        offset, filesz = int.from_bytes(h[8:16], "little"), int.from_bytes(h[32:40], "little")
        if offset > n or filesz > n - offset:
            raise CacheError(f"{path}: a segment of {filesz} bytes at {offset} is past its end ({n} bytes)")


def _load_bytes(data: bytes, fallback: Path) -> ctypes.CDLL:
    """Load exactly these bytes as a shared library (from an anonymous memory file where there is one).

    The memory file stays open while the process runs: the loader knows a library by its path, and a
    descriptor number used again would give the library loaded before under the same /proc path.
    """
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("csm-kernel", os.MFD_CLOEXEC)
        os.write(fd, data)
        try:
            return ctypes.CDLL(f"/proc/self/fd/{fd}")
        except OSError:
            os.close(fd)
            raise
    return ctypes.CDLL(str(fallback))  # pragma: no cover - Linux has memfd_create


# Kernels this process has loaded, by cache file: a table opened again uses the library checked before.
_LOADED: dict[str, Loaded] = {}


class Loaded:
    """A compiled table kernel: ``lib``, ``digest``, ``seconds``, ``cached``, ``path``, ``plan_sha256``.

    ``seconds``: to compile or load it; ``plan_sha256``: the stored plan's sha256 it was generated for (hex;
    empty for none).
    """

    def __init__(
        self, lib: ctypes.CDLL, digest: str, seconds: float, cached: bool, path: Path, plan_sha256: str = ""
    ):
        self.lib, self.digest, self.seconds, self.cached, self.path = lib, digest, seconds, cached, path
        self.plan_sha256 = plan_sha256


@functools.lru_cache(maxsize=1)
def vector_cpu() -> bool:
    """Whether this CPU runs the vector build: x86-64 with AVX2 and FMA, or not x86-64 at all.

    Otherwise the cache builds the portable C (``codegen.generate(vector=False)``), one state at a time.
    """
    if os.uname().machine not in ("x86_64", "amd64"):
        return True
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return {"avx2", "fma"} <= have
    except OSError:
        pass
    return True  # unknown: the library's csm_gen_usable decides at load, and load() falls back


# Set once this process's CPU has refused a vector build (Unusable): every later kernel is the portable C.
_VECTOR_UNUSABLE = False


def _vector_build() -> bool:
    """Whether this process builds (and loads) the vector build rather than the portable C."""
    return vector_cpu() and not _VECTOR_UNUSABLE


def _key(digest: str, cc: str, identity: str, plan_sha256: str, vector: bool) -> str:
    build = "vector" if vector else "portable"
    text = f"{digest}\n{cc}\n{identity}\n{' '.join(flags())}\n{plan_sha256}\n{build}\n"
    return hashlib.sha256(text.encode()).hexdigest()[:40]


def flags() -> tuple[str, ...]:
    """:data:`FLAGS`, then ``CSM_KERNEL_CFLAGS`` (split as a shell would; the sanitizer run's): in the key."""
    return FLAGS + tuple(shlex.split(os.environ.get("CSM_KERNEL_CFLAGS", "")))


class _Entry(NamedTuple):
    """A plan's cache entry: its key's parts, and the names of its library and record in the cache."""

    digest: str
    cc: str
    identity: str
    lib: str
    record: str


def _entry(plan, plan_sha256: str, vector: bool) -> _Entry:
    """The plan's cache entry (for a table whose stored plan has ``plan_sha256``), of either build.

    ``vector``: the vector build, else the portable C. Raises OSError: no compiler.
    """
    digest = codegen.plan_digest(plan)
    cc = _compiler()
    identity = _compiler_identity(cc)
    if identity is None:
        raise FileNotFoundError(f"no C compiler {cc!r} on PATH")
    key = _key(digest, cc, identity, plan_sha256, vector)
    return _Entry(digest, cc, identity, f"{key}.so", f"{key}.json")


def is_cached(plan, plan_sha256: str = "") -> bool:
    """Whether the plan's kernel is in this user's cache (or loaded), so that :func:`load` takes milliseconds.

    Raises:
        OSError: no compiler, or the cache directory fails a check.
    """
    e = _entry(plan, plan_sha256, _vector_build())
    with _cache() as (root, fd):
        return str(root / e.lib) in _LOADED or _exists(e.record, fd)


def load(plan, plan_sha256: str = "") -> Loaded:
    """The plan's compiled kernel, from the cache or compiled into it now.

    ``plan_sha256``: the sha256 (hex) the table's stored plan states, or empty: the kernel returns it from
    ``csm_gen_plan_sha256``, so that libcsm can tell a kernel made for its table's plan from another's.

    The vector build where :func:`vector_cpu` says so; if its ``csm_gen_usable`` then refuses this CPU, the
    portable C (for this and every later load in the process), with one log line.

    Raises:
        codegen.Unsupported: the plan has no straight-line form.
        ConfigError: ``CSM_GEN_ISA`` names no ISA (:func:`isa_request`).
        CacheError: the cache or a file in it fails a check.
        OSError, subprocess.SubprocessError: no compiler, a failed compile, a full disk.
    """
    global _VECTOR_UNUSABLE
    isa_request()
    with _COMPILING_LOCK:  # one compile per kernel in a process: tables of one plan wait for the first
        lock = _COMPILING.setdefault(codegen.plan_digest(plan), threading.Lock())
    with lock, _cache() as (root, fd):
        vector = _vector_build()
        if vector:
            try:
                return _load(plan, plan_sha256, root, fd, True)
            except Unusable as e:
                log.warning("csm: %s: the portable C serves instead", e)
                _VECTOR_UNUSABLE = True
        return _load(plan, plan_sha256, root, fd, False)


_COMPILING_LOCK = threading.Lock()
_COMPILING: dict[str, threading.Lock] = {}


def _load(plan, plan_sha256: str, root: Path, dfd: int, vector: bool) -> Loaded:
    t0 = time.perf_counter()
    digest, cc, identity, lib_name, rec_name = _entry(plan, plan_sha256, vector)
    lib_path = root / lib_name
    done = _LOADED.get(str(lib_path))
    if done is not None:
        return Loaded(done.lib, digest, time.perf_counter() - t0, True, lib_path, plan_sha256)
    if _exists(lib_name, dfd) or _exists(rec_name, dfd):
        record = json.loads(_private_file(root, rec_name, dfd))
        data = _private_file(root, lib_name, dfd)
        got = hashlib.sha256(data).hexdigest()
        if got != record.get("sha256") or record.get("digest") != digest:
            raise CacheError(f"{lib_path}: sha256 {got} is not the recorded {record.get('sha256')}")
        _check_elf(data, lib_path)
        lib = _load_bytes(data, lib_path)
        _check_digest(lib, plan, digest, plan_sha256, lib_path)
        seconds = time.perf_counter() - t0
        _LOADED[str(lib_path)] = out = Loaded(lib, digest, seconds, True, lib_path, plan_sha256)
        return out
    source = codegen.generate(plan, "csm_gen", vector=vector, plan_sha256=plan_sha256)
    # The compiler writes into a directory of its own inside the checked cache: only this user can reach it
    # (the cache is 0700 and nothing above it can be renamed by others), and its output is read back through
    # one descriptor, checked, before a byte of it is loaded.
    tmp = _tmp_name("tmp-")
    os.mkdir(tmp, 0o700, dir_fd=dfd)
    tfd = os.open(tmp, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=dfd)
    try:
        st = os.fstat(tfd)
        if st.st_uid != os.geteuid() or st.st_mode & 0o077:
            raise CacheError(f"{root / tmp}: not this user's private directory")
        # From standard input: a source file's (random) name would be in the library's symbols, and two
        # processes compiling one plan at once could leave one's library beside the other's record, which
        # no later open would load. The same source and compiler give the same bytes.
        res = subprocess.run(
            [cc, *flags(), "-o", str(root / tmp / "kernel.so"), "-x", "c", "-", "-x", "none", "-lm"],
            input=source,
            capture_output=True,
            text=True,
            timeout=COMPILE_TIMEOUT,
        )
        if res.returncode:
            raise subprocess.SubprocessError(
                f"{cc} exited with {res.returncode}: {(res.stderr or res.stdout).strip()[-500:]}"
            )
        data = _private_file(root / tmp, "kernel.so", tfd, chmod=True)
        seconds = time.perf_counter() - t0
        record = {
            "sha256": hashlib.sha256(data).hexdigest(),
            "digest": digest,
            "plan_sha256": plan_sha256,
            "compiler": identity,
            "flags": list(flags()),
            "source_bytes": len(source),
            "coefficients": codegen.estimate(plan),
            "compile_seconds": round(seconds, 3),
        }
        _write_private("kernel.json", tfd, json.dumps(record).encode())
        os.replace("kernel.so", lib_name, src_dir_fd=tfd, dst_dir_fd=dfd)
        # the record last: a library without one is never loaded
        os.replace("kernel.json", rec_name, src_dir_fd=tfd, dst_dir_fd=dfd)
    finally:
        for name in os.listdir(tfd):
            try:
                os.unlink(name, dir_fd=tfd)
            except OSError:
                pass
        os.close(tfd)
        try:
            os.rmdir(tmp, dir_fd=dfd)
        except OSError as e:
            log.warning("csm: cannot remove %s: %s", root / tmp, e)
    _check_elf(data, lib_path)
    lib = _load_bytes(data, lib_path)
    _check_digest(lib, plan, digest, plan_sha256, lib_path)
    seconds = time.perf_counter() - t0
    _LOADED[str(lib_path)] = out = Loaded(lib, digest, seconds, False, lib_path, plan_sha256)
    return out


def _check_digest(lib: ctypes.CDLL, plan, digest: str, plan_sha256: str, path: Path) -> None:
    """Raise unless ``lib`` was generated from this plan, for this stored plan, with ``plan.n`` joints."""
    try:
        f, joints, sha = lib.csm_gen_digest, lib.csm_gen_joints, lib.csm_gen_plan_sha256
    except AttributeError as e:
        raise CacheError(f"{path} is not a generated kernel of this version") from e
    f.restype = sha.restype = ctypes.c_char_p
    joints.restype = ctypes.c_int64
    if f().decode() != digest:
        raise CacheError(f"{path} was generated from another plan")
    if joints() != plan.n or sha().decode() != plan_sha256:
        raise CacheError(
            f"{path} was generated for {joints()} joints and stored plan {sha().decode() or 'none'}, not "
            f"{plan.n} and {plan_sha256 or 'none'}"
        )
    if not _usable(lib):
        raise Unusable(f"{path}: this CPU has no AVX2 and FMA, which this generated kernel is built for")


def _usable(lib: ctypes.CDLL) -> bool:
    """The library's own ``csm_gen_usable``: whether this CPU runs its code."""
    usable = lib.csm_gen_usable
    usable.restype = ctypes.c_int
    return bool(usable())


def _bind(lib: ctypes.CDLL) -> dict:
    sig = {
        "torque": [_I64, _I64, _P, _P, _P, _INT, _P, _P],
        "packed": [_I64, _P, _P, _P],
        "inertia": [_I64, _P, _P, _P],
        "gravity": [_I64, _P, _P, _P],
        "coriolis": [_I64, _P, _P, _P, _P],
        "accel": [_I64, _P, _P, _P, _INT, _P, _P],
    }
    out = {}
    for name, args in sig.items():
        f = getattr(lib, f"csm_gen_{name}")
        f.argtypes, f.restype = args, _INT
        out[name] = f
    return out


def _f64(a) -> np.ndarray:
    # aligned as well as contiguous: the generated code loads doubles, and a misaligned load is undefined
    return np.require(a, dtype=np.float64, requirements=["C_CONTIGUOUS", "ALIGNED"])


class GeneratedPlan:
    """A table's plan evaluated by its generated kernel; anything not generated goes to the interpreter's.

    It has the interface of :class:`client._compiled.Plan` (``Table`` uses either), with the same results to
    round-off and the same errors.
    """

    kind = "generated"

    def __init__(self, base, loaded: Loaded):
        self.base = base
        self.loaded_kernel = loaded
        self._fn = _bind(loaded.lib)

    def __getattr__(self, name):  # the interpreter's plan for everything else (wire paths, payloads)
        return getattr(self.base, name)

    def _raise(self, rc: int, bad, q: np.ndarray, what: str) -> None:
        self.base._raise((rc, int(bad[0]), int(bad[1])), q, what)

    def packed(self, q: np.ndarray) -> np.ndarray:
        q = _f64(q)
        out = np.empty((q.shape[0], self.base.width))
        bad = (_I64 * 2)()
        rc = self._fn["packed"](q.shape[0], q.ctypes.data, out.ctypes.data, bad)
        if rc:
            self._raise(rc, bad, q, "a model term")
        return out

    def terms(self, q: np.ndarray):
        from . import _compiled

        packed = self.packed(q)
        b, n = packed.shape[0], self.base.n
        g, j, c = np.empty((b, n)), np.empty((b, n, n)), np.empty((b, n, n, n))
        _compiled._kernel.expand(packed, g, j, c)
        return g, j, c

    def torque(self, q, qd, qdd, rigid: bool) -> np.ndarray:
        q, qd, qdd = _f64(q), _f64(qd), _f64(qdd)
        tau = np.empty(q.shape)
        b = 1 if q.ndim == 1 else q.shape[0]
        bad = (_I64 * 2)()
        rc = self._fn["torque"](
            b,
            self.base.n,
            q.ctypes.data,
            qd.ctypes.data,
            qdd.ctypes.data,
            int(bool(rigid)),
            tau.ctypes.data,
            bad,
        )
        if rc:
            self._raise(rc, bad, q, "tau")
        return tau

    def torque_rows(self, states: np.ndarray, rigid: bool) -> np.ndarray:
        states = _f64(states)
        b, n = states.shape[0], self.base.n
        tau = np.empty((b, n))
        p = states.ctypes.data
        bad = (_I64 * 2)()
        rc = self._fn["torque"](b, 3 * n, p, p + 8 * n, p + 16 * n, int(bool(rigid)), tau.ctypes.data, bad)
        if rc:
            self._raise(rc, bad, states[:, 0], "tau")
        return tau

    def accel(self, q, qd, tau, rigid: bool):
        q, qd, tau = _f64(q), _f64(qd), _f64(tau)
        qdd = np.empty(q.shape)
        bad = (_I64 * 2)()
        rc = self._fn["accel"](
            q.shape[0],
            q.ctypes.data,
            qd.ctypes.data,
            tau.ctypes.data,
            int(bool(rigid)),
            qdd.ctypes.data,
            bad,
        )
        if rc in (1, 4):
            self._raise(rc, bad, q, "tau")
        return (qdd, None) if rc == 0 else (None, (rc, int(bad[0]), int(bad[1])))

    def quantity(self, name: str, q: np.ndarray, qd: np.ndarray | None = None) -> np.ndarray:
        """J ``(B, n, n)``, G or h ``(B, n)`` at validated positions ``(B, n)`` (and velocities for h)."""
        q = _f64(q)
        b, n = q.shape[0], self.base.n
        out = np.empty((b, n, n) if name == "inertia" else (b, n))
        bad = (_I64 * 2)()
        if name == "coriolis":
            qd = _f64(qd)  # held while C reads it: a copy made in the call's arguments is freed before it
            rc = self._fn[name](b, q.ctypes.data, qd.ctypes.data, out.ctypes.data, bad)
        else:
            rc = self._fn[name](b, q.ctypes.data, out.ctypes.data, bad)
        if rc:  # the interpreter's h is its rigid torque at qdd = 0: its overflow is named as tau's
            self._raise(rc, bad, q, "tau" if name == "coriolis" else "a model term")
        return out


#: What ``CSM_KERNEL`` may say (in any case, spaces around it ignored); unset or empty is ``auto``.
KERNELS = ("auto", "generated", "interpreted", "numpy")


def mode() -> str:
    """``CSM_KERNEL``: one of :data:`KERNELS`; unset or empty: ``auto``.

    Raises:
        ConfigError: any other value (a misspelt one used to mean ``auto`` without a word).
    """
    raw = os.environ.get("CSM_KERNEL", "")
    value = raw.strip().lower() or "auto"
    if value not in KERNELS:
        raise ConfigError(f"CSM_KERNEL={raw!r} is not one of {', '.join(KERNELS)} (or unset)")
    return value


def attach(table) -> None:
    """Serve ``table`` from its generated kernel where that pays; ``evaluator_reason`` says why or why not.

    ``auto`` (the default): tables of at most :data:`MAX_COEFFICIENTS` coefficients; ``generated``: any table
    in coefficient form. A table the interpreter does not serve (numpy) is left alone. Never raises for a
    compiler or cache problem: the interpreter then serves, with one log line.

    Raises:
        ConfigError: ``CSM_GEN_ISA`` names no ISA (:func:`isa_request`), unless the interpreter is asked for.
    """
    base = table._plan
    if base is None:
        return
    how = mode()
    if how == "interpreted":
        table.evaluator_reason = "interpreter: CSM_KERNEL=interpreted"
        return
    isa_request()
    count = codegen.estimate(base)
    if how == "auto" and count > MAX_COEFFICIENTS:
        table.evaluator_reason = (
            f"interpreter: {count:,} coefficients, more than the generated kernel's bound of "
            f"{MAX_COEFFICIENTS:,} (CSM_KERNEL=generated compiles it anyway)"
        )
        return
    try:
        codegen.check_supported(base)
        cached = is_cached(base, stored_plan_sha256(table.path) or "")
    except Exception as e:  # whatever fails here, the interpreter serves
        _fall_back(table, e)
        return
    if how == "auto" and not cached:
        # A first compile takes seconds to a minute: opening a table (a server's start, a one-shot command)
        # must not wait for it. The interpreter serves until the kernel is in the cache, then the table
        # switches; the two agree to round-off.
        table.evaluator_reason = (
            "interpreter, while the generated kernel compiles in the background (first open)"
        )
        threading.Thread(
            target=_switch, args=(table, base, count), name="csm-kernel-compile", daemon=True
        ).start()
        return
    _switch(table, base, count)


def stored_plan_sha256(path) -> str | None:
    """The sha256 a table file's stored plan states for itself (hex), as libcsm reads it; None without one."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                return None
            f.seek(8 + int.from_bytes(head, "little"))
            plan = f.read(48)
    except (OSError, ValueError, OverflowError, TypeError):
        return None
    if len(plan) < 48 or plan[:8] != b"CSMPLAN1":
        return None
    return plan[16:48].hex()


def plan_record(plan_sha256: str) -> Path:
    """Where libcsm finds the kernel of a table whose stored plan has this sha256 (in this user's cache)."""
    with _cache() as (root, _):
        return root / f"plan-{plan_sha256}.json"


def publish(table, loaded: Loaded) -> Path | None:
    """Record ``loaded`` as the kernel of ``table``'s stored plan, for libcsm (``csm_table_open``).

    Only when the table's stored plan is exactly the plan the kernel was generated from (its encoding has the
    sha256 the file states): libcsm then runs the same function as its interpreter would. The record names
    the library and its sha256, which libcsm checks, with the owner and mode of both, before it loads it.
    Returns the record's path, or None (no stored plan, another plan, a cache that fails a check, or a kernel
    built with ``CSM_KERNEL_CFLAGS``).
    """
    if os.environ.get("CSM_KERNEL_CFLAGS"):  # e.g. a sanitizer's build, which a plain process cannot load
        return None
    sha = stored_plan_sha256(table.path)
    if sha is None or loaded.plan_sha256 != sha:  # a kernel generated for another stored plan
        return None
    try:
        with _cache() as (root, fd):
            name = f"plan-{sha}.json"
            lib_record = json.loads(_private_file(root, loaded.path.with_suffix(".json").name, fd))
            record = {
                "plan_sha256": sha,
                "library": loaded.path.name,
                "sha256": lib_record["sha256"],
                "digest": loaded.digest,
            }
            text = json.dumps(record, sort_keys=True)
            try:
                if (
                    _private_file(root, name, fd).decode() == text
                ):  # written before, once the plans were compared
                    return root / name
            except CacheError:
                pass
            enc = table.compiled_plan()  # about 40 ms for the UR5: only when the record is written
            if enc is None or hashlib.sha256(bytes(enc)[48:]).hexdigest() != sha:
                return None
            tmp = _tmp_name(".plan-")
            _write_private(tmp, fd, text.encode())
            try:
                os.replace(tmp, name, src_dir_fd=fd, dst_dir_fd=fd)
            except OSError:
                os.unlink(tmp, dir_fd=fd)
                raise
            return root / name
    except (OSError, ValueError, KeyError) as e:
        log.warning("csm: %s: the kernel is not recorded for libcsm: %s", table.path, e)
        return None


def _fall_back(table, e: Exception) -> None:
    """The interpreter serves ``table``, and ``evaluator_reason`` says why; a failure is logged."""
    if isinstance(e, codegen.Unsupported):
        table.evaluator_reason = f"interpreter: no generated kernel for this table ({e})"
        return
    table.evaluator_reason = f"interpreter: the generated kernel is unavailable ({e})"
    log.warning("csm: %s: %s", table.path, table.evaluator_reason)


def _switch(table, base, count: int) -> None:
    """Load (or compile) ``base``'s kernel and serve ``table`` from it; on failure the interpreter stays."""
    try:
        loaded = load(base, stored_plan_sha256(table.path) or "")
    except Exception as e:  # whatever fails here, the interpreter serves
        _fall_back(table, e)
        return
    if table._plan is not base:  # the table was given another plan meanwhile: leave it
        return
    table._plan = GeneratedPlan(base, loaded)
    publish(table, loaded)
    how_long = f"{loaded.seconds * 1e3:.0f} ms" if loaded.seconds < 1 else f"{loaded.seconds:.1f} s"
    table.evaluator_reason = (
        f"generated kernel, {count:,} coefficients, "
        + (f"loaded from the cache in {how_long}" if loaded.cached else f"compiled in {how_long}")
        + " (one state from Python: the interpreter)"
    )
