"""Segmented tables as straight-line C: a prototype timing the pass over segments compiled (bench.segments).

``generate(table)`` writes one C function ``csm_seg_torque(q, qd, qdd, g, tau)`` for a
``client._segments.Segmented``: the coefficients as constants, each joint's basis (one ``sin``/``cos`` pair,
the second harmonic by the double angle), each group's basis products and, for a derived mass matrix, their
derivatives along each of the group's joints; then the Newton-Euler pass over segments of
``client/_segments.py`` as small fixed-size loops. ``csm_seg_bench`` times it in thread CPU time. This is not
the table kernel and reads no table file: it answers what one state of the pass costs when compiled.
"""

from __future__ import annotations

import ctypes
import hashlib
import shutil
import subprocess
from pathlib import Path

import numpy as np

_HEADER = r"""
#include <math.h>
#include <string.h>
#include <time.h>

static inline void mcross(const double *v, const double *m, double *o) {
  /* o = v x m, motions linear part first */
  o[0] = v[4]*m[2] - v[5]*m[1] + v[1]*m[5] - v[2]*m[4];
  o[1] = v[5]*m[0] - v[3]*m[2] + v[2]*m[3] - v[0]*m[5];
  o[2] = v[3]*m[1] - v[4]*m[0] + v[0]*m[4] - v[1]*m[3];
  o[3] = v[4]*m[5] - v[5]*m[4];
  o[4] = v[5]*m[3] - v[3]*m[5];
  o[5] = v[3]*m[4] - v[4]*m[3];
}

static inline void fcross(const double *v, const double *f, double *o) {
  /* o = v x* f */
  o[0] = v[4]*f[2] - v[5]*f[1];
  o[1] = v[5]*f[0] - v[3]*f[2];
  o[2] = v[3]*f[1] - v[4]*f[0];
  o[3] = v[4]*f[5] - v[5]*f[4] + v[1]*f[2] - v[2]*f[1];
  o[4] = v[5]*f[3] - v[3]*f[5] + v[2]*f[0] - v[0]*f[2];
  o[5] = v[3]*f[4] - v[4]*f[3] + v[0]*f[1] - v[1]*f[0];
}

static inline void to_child(const double *R, const double *p, const double *m, double *o) {
  double l[3] = {m[0] - (p[1]*m[5] - p[2]*m[4]), m[1] - (p[2]*m[3] - p[0]*m[5]),
                 m[2] - (p[0]*m[4] - p[1]*m[3])};
  for (int i = 0; i < 3; i++) {
    o[i] = R[i]*l[0] + R[3 + i]*l[1] + R[6 + i]*l[2];
    o[3 + i] = R[i]*m[3] + R[3 + i]*m[4] + R[6 + i]*m[5];
  }
}

static inline void to_parent(const double *R, const double *p, const double *f, double *o) {
  for (int i = 0; i < 3; i++) {
    o[i] = R[3*i]*f[0] + R[3*i + 1]*f[1] + R[3*i + 2]*f[2];
    o[3 + i] = R[3*i]*f[3] + R[3*i + 1]*f[4] + R[3*i + 2]*f[5];
  }
  o[3] += p[1]*o[2] - p[2]*o[1];
  o[4] += p[2]*o[0] - p[0]*o[2];
  o[5] += p[0]*o[1] - p[1]*o[0];
}

/* the next base's motion from this one's, the tip (R, p, K (6 x m)) and the joints */
static inline __attribute__((always_inline)) void forward(int m, const double *R, const double *p,
    const double *K, const double *qd, const double *qdd, const double *v, const double *a,
    double *vn, double *an) {
  double w[6] = {0}, pre[6] = {0}, jd[6] = {0}, t[6], col[6];
  for (int c = 0; c < m; c++) {
    for (int r = 0; r < 6; r++) col[r] = K[r*m + c]*qd[c];
    mcross(pre, col, t);
    for (int r = 0; r < 6; r++) { jd[r] += t[r]; pre[r] += col[r]; }
  }
  for (int r = 0; r < 6; r++) w[r] = pre[r];
  to_child(R, p, v, t);
  for (int r = 0; r < 6; r++) vn[r] = t[r] + w[r];
  to_child(R, p, a, t);
  mcross(vn, w, col);
  for (int r = 0; r < 6; r++) {
    double kq = 0;
    for (int c = 0; c < m; c++) kq += K[r*m + c]*qdd[c];
    an[r] = t[r] + kq + jd[r] + col[r];
  }
}

/* joint torques of one segment and its base wrench f (in: the next one's, out: this one's) */
static inline __attribute__((always_inline)) void backward(int m, const double *M, const double *dM,
    const double *C, const double *R, const double *p, const double *K, const double *qd,
    const double *qdd, const double *v, const double *a, double *f, double *tau) {
  const int w = 6 + m;
  double nu[16], nud[16], out[16];
  for (int i = 0; i < 6; i++) { nu[i] = v[i]; nud[i] = a[i]; }
  for (int c = 0; c < m; c++) { nu[6 + c] = qd[c]; nud[6 + c] = qdd[c]; }
  for (int i = 0; i < w; i++) {
    double s = 0;
    for (int k = 0; k < w; k++) s += M[i*w + k]*nud[k];
    out[i] = s;
  }
  if (C) { /* stored quadratic forms, packed triu, off-diagonal pairs doubled */
    const int tri = w*(w + 1)/2;
    double pairs[136];
    int e = 0;
    for (int i = 0; i < w; i++)
      for (int k = i; k < w; k++) pairs[e++] = (i == k ? 1.0 : 2.0)*nu[i]*nu[k];
    for (int i = 0; i < w; i++) {
      double s = 0;
      for (int t = 0; t < tri; t++) s += C[i*tri + t]*pairs[t];
      out[i] += s;
    }
  } else { /* Mdot nu - [0; 1/2 grad nu^T M nu] + [v x* (M nu)_base; 0] */
    double dnu[16 * 10];
    for (int c = 0; c < m; c++)
      for (int i = 0; i < w; i++) {
        double s = 0;
        for (int k = 0; k < w; k++) s += dM[(c*w + i)*w + k]*nu[k];
        dnu[c*w + i] = s;
      }
    for (int i = 0; i < w; i++) {
      double s = 0;
      for (int c = 0; c < m; c++) s += qd[c]*dnu[c*w + i];
      out[i] += s;
    }
    for (int c = 0; c < m; c++) {
      double s = 0;
      for (int i = 0; i < w; i++) s += nu[i]*dnu[c*w + i];
      out[6 + c] -= 0.5*s;
    }
    double mom[6], t[6];
    for (int i = 0; i < 6; i++) {
      double s = 0;
      for (int k = 0; k < w; k++) s += M[i*w + k]*nu[k];
      mom[i] = s;
    }
    fcross(nu, mom, t);
    for (int i = 0; i < 6; i++) out[i] += t[i];
  }
  if (R) {
    double t[6];
    to_parent(R, p, f, t);
    for (int i = 0; i < 6; i++) out[i] += t[i];
    for (int c = 0; c < m; c++) {
      double s = 0;
      for (int r = 0; r < 6; r++) s += K[r*m + c]*f[r];
      out[6 + c] += s;
    }
  }
  for (int c = 0; c < m; c++) tau[c] = out[6 + c];
  for (int i = 0; i < 6; i++) f[i] = out[i];
}
"""

_FOOTER = r"""
double csm_seg_bench(long reps, const double *q, const double *qd, const double *qdd, const double *g,
                     double *tau) {
  struct timespec t0, t1;
  double qq[NJ];
  volatile double sink = 0;
  memcpy(qq, q, sizeof qq);
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t0);
  for (long i = 0; i < reps; i++) {
    qq[0] = q[0] + 1e-13*(double)(i & 1);
    csm_seg_torque(qq, qd, qdd, g, tau);
    sink += tau[0];
  }
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t1);
  (void)sink;
  return ((t1.tv_sec - t0.tv_sec)*1e9 + (t1.tv_nsec - t0.tv_nsec))/(double)reps;
}

double csm_seg_batch(long count, long reps, const double *q, const double *qd, const double *qdd,
                     const double *g, double *tau) {
  /* count states of NJ each, row-major, reps times: thread CPU ns per state */
  struct timespec t0, t1;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t0);
  for (long r = 0; r < reps; r++)
    for (long s = 0; s < count; s++)
      csm_seg_torque(q + s*NJ, qd + s*NJ, qdd + s*NJ, g, tau + s*NJ);
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t1);
  return ((t1.tv_sec - t0.tv_sec)*1e9 + (t1.tv_nsec - t0.tv_nsec))/(double)(reps*count);
}
"""


def _f(x: float) -> str:
    return repr(float(x))


def _axes(table) -> dict:
    out = {}
    for seg in table.segments:
        for blk in seg.blocks:
            for _, axes, _ in blk.groups:
                for a in axes:
                    out[a.joint] = a
    return out


def _basis(j: int, a) -> list[str]:
    if a.rule == "harmonic":
        if a.points != 5:
            raise ValueError(f"harmonic axis of {a.points} points; the prototype knows 5")
        return [
            f"  const double c{j} = cos(q[{j}]), s{j} = sin(q[{j}]);",
            f"  const double b{j}[5] = {{1.0, c{j}, s{j}, c{j}*c{j} - s{j}*s{j}, 2.0*s{j}*c{j}}};",
            f"  const double db{j}[5] = {{0.0, -s{j}, c{j}, -2.0*b{j}[4], 2.0*b{j}[3]}};",
        ]
    scale = (a.points - 1) / (a.upper - a.lower)
    if a.points != 3:
        raise ValueError(f"polynomial axis of {a.points} points; the prototype knows 3")
    return [
        f"  const double t{j} = (q[{j}] - {_f(a.lower)})*{_f(scale)};",
        f"  const double b{j}[3] = {{1.0, t{j}, t{j}*t{j}}};",
        f"  const double db{j}[3] = {{0.0, {_f(scale)}, 2.0*t{j}*{_f(scale)}}};",
    ]


def _block(name: str, blk, derivatives: bool) -> tuple[list[str], dict]:
    """Code that forms ``blk``'s stored entries ``{name}_u{k}`` (and ``{name}_u{k}_d{joint}``)."""
    lines = []
    joints_of = {}
    for g, (entries, axes, coef) in enumerate(blk.groups):
        digits = np.asarray(coef.digits)
        joints = [a.joint for a in axes]
        for r, row in enumerate(digits):
            fac = [f"b{j}[{d}]" for j, d in zip(joints, row, strict=True) if d != 0]
            lines.append(f"  const double {name}_g{g}r{r} = {'*'.join(fac) or '1.0'};")
            if derivatives:
                for c, j in enumerate(joints):
                    if row[c] == 0:
                        continue
                    fac = [
                        f"db{jj}[{d}]" if cc == c else f"b{jj}[{d}]"
                        for cc, (jj, d) in enumerate(zip(joints, row, strict=True))
                        if d != 0
                    ]
                    lines.append(f"  const double {name}_g{g}r{r}d{j} = {'*'.join(fac)};")
        colptr = np.asarray(coef.colptr)
        for i, u in enumerate(entries):
            span = range(int(colptr[i]), int(colptr[i + 1]))
            rows = [int(coef.rowidx[k]) for k in span]
            vals = [float(coef.vals[k]) for k in span]
            terms = " + ".join(f"{_f(v)}*{name}_g{g}r{r}" for v, r in zip(vals, rows, strict=True))
            lines.append(f"  const double {name}_u{u} = {terms or '0.0'};")
            joints_of[int(u)] = joints
            if derivatives:
                for c, j in enumerate(joints):
                    parts = [
                        f"{_f(v)}*{name}_g{g}r{r}d{j}"
                        for v, r in zip(vals, rows, strict=True)
                        if digits[r][c] != 0
                    ]
                    lines.append(f"  const double {name}_u{u}_d{j} = {' + '.join(parts) or '0.0'};")
    return lines, joints_of


def _entry(name: str, blk, e: int, suffix: str = "") -> str:
    s = blk.sign[e]
    if s == 0:
        return "0.0"
    ref = f"{name}_u{int(blk.source[e])}{suffix}"
    return ref if s > 0 else f"-{ref}"


def generate(table) -> str:
    """The C source of ``csm_seg_torque`` and ``csm_seg_bench`` for the segmented tables ``table``."""
    n = table.n
    derived = table.velocity_terms == "derived"
    out = [f"#define NJ {n}", _HEADER]
    out.append(
        "__attribute__((noinline)) void csm_seg_torque(const double *q, const double *qd, const double *qdd, "
        "const double *g, double *tau) {"
    )
    for j, a in sorted(_axes(table).items()):
        out += _basis(j, a)
    r0 = table.base_rotation
    out.append("  double v0[6] = {0}, a0[6] = {0};")
    for i in range(3):
        out.append(f"  a0[{i}] = -({_f(r0[0, i])}*g[0] + {_f(r0[1, i])}*g[1] + {_f(r0[2, i])}*g[2]);")
    for s, seg in enumerate(table.segments):
        m = len(seg.joints)
        w = 6 + m
        j0 = seg.joints[0]
        iu = np.triu_indices(w)
        lines, joints_of = _block(f"m{s}", seg.mass, derived)
        out += lines
        out.append(f"  double M{s}[{w * w}];")
        for e, (i, k) in enumerate(zip(*iu, strict=True)):
            val = _entry(f"m{s}", seg.mass, e)
            out.append(f"  M{s}[{i * w + k}] = M{s}[{k * w + i}] = {val};")
        if derived:
            out.append(f"  double dM{s}[{m * w * w}];")
            out.append(f"  memset(dM{s}, 0, sizeof dM{s});")
            for e, (i, k) in enumerate(zip(*iu, strict=True)):
                if seg.mass.sign[e] == 0:
                    continue
                for j in joints_of[int(seg.mass.source[e])]:
                    c = j - j0
                    val = _entry(f"m{s}", seg.mass, e, f"_d{j}")
                    out.append(f"  dM{s}[{(c * w + i) * w + k}] = dM{s}[{(c * w + k) * w + i}] = {val};")
        if seg.coupling is not None:
            lines, _ = _block(f"k{s}", seg.coupling, False)
            out += lines
            for r in range(m):
                for c in range(3):
                    val = _entry(f"k{s}", seg.coupling, 3 * r + c)
                    out.append(f"  M{s}[{(6 + r) * w + c}] = M{s}[{c * w + 6 + r}] = {val};")
        if seg.bias is not None:
            lines, _ = _block(f"c{s}", seg.bias, False)
            out += lines
            out.append(f"  double C{s}[{seg.bias.width}];")
            for e in range(seg.bias.width):
                out.append(f"  C{s}[{e}] = {_entry(f'c{s}', seg.bias, e)};")
        if seg.tip is not None:
            lines, _ = _block(f"t{s}", seg.tip, False)
            out += lines
            out.append(f"  double T{s}[{seg.tip.width}];")
            for e in range(seg.tip.width):
                out.append(f"  T{s}[{e}] = {_entry(f't{s}', seg.tip, e)};")
            out.append(f"  double v{s + 1}[6], a{s + 1}[6];")
            tip = f"T{s}, T{s} + 9, T{s} + 12"
            out.append(f"  forward({m}, {tip}, qd + {j0}, qdd + {j0}, v{s}, a{s}, v{s + 1}, a{s + 1});")
    out.append("  double f[6] = {0};")
    for s in reversed(range(len(table.segments))):
        seg = table.segments[s]
        m = len(seg.joints)
        j0 = seg.joints[0]
        dm = f"dM{s}" if derived else "0"
        c = f"C{s}" if seg.bias is not None else "0"
        tip = f"T{s}, T{s} + 9, T{s} + 12" if seg.tip is not None else "0, 0, 0"
        out.append(
            f"  backward({m}, M{s}, {dm}, {c}, {tip}, qd + {j0}, qdd + {j0}, v{s}, a{s}, f, tau + {j0});"
        )
    out.append("}")
    out.append(_FOOTER)
    return "\n".join(out) + "\n"


def _cpu_flags() -> str:
    """The CPU's feature flags (``/proc/cpuinfo``), which ``-march=native`` builds for."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith("flags")), "")
    except OSError:
        return ""


class Compiled:
    """A generated segmented evaluator, compiled and loaded (``gcc -O2 -march=native``)."""

    def __init__(self, table, work: Path):
        src = generate(table)
        # -march=native: a --work directory shared between machines must not hand one CPU's build to another
        key = hashlib.sha256((src + _cpu_flags()).encode()).hexdigest()[:16]
        work.mkdir(parents=True, exist_ok=True)
        c, so = work / f"seg_{key}.c", work / f"seg_{key}.so"
        self.cached = so.exists()
        if not self.cached:
            c.write_text(src)
            tmp = so.with_suffix(".tmp.so")
            cmd = ["gcc", "-O2", "-march=native", "-fPIC", "-shared", "-o", str(tmp), str(c), "-lm"]
            subprocess.run(cmd, check=True, capture_output=True)
            tmp.replace(so)
        self.source_bytes = len(src)
        self.n = table.n
        self._lib = ctypes.CDLL(str(so))
        vec = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
        self._lib.csm_seg_torque.argtypes = [vec] * 5
        self._lib.csm_seg_torque.restype = None
        self._lib.csm_seg_bench.argtypes = [ctypes.c_long] + [vec] * 5
        self._lib.csm_seg_bench.restype = ctypes.c_double
        self._lib.csm_seg_batch.argtypes = [ctypes.c_long, ctypes.c_long] + [vec] * 5
        self._lib.csm_seg_batch.restype = ctypes.c_double

    def torque(self, q, qd, qdd, gravity) -> np.ndarray:
        """One state's joint torques [N m or N]."""
        tau = np.zeros(self.n)
        args = [np.ascontiguousarray(x, dtype=np.float64) for x in (q, qd, qdd, gravity)]
        self._lib.csm_seg_torque(*args, tau)
        return tau

    def time_ns(self, q, qd, qdd, gravity, reps: int = 20000) -> float:
        """Thread CPU time of one call, averaged over ``reps`` calls in C [ns]."""
        tau = np.zeros(self.n)
        args = [np.ascontiguousarray(x, dtype=np.float64) for x in (q, qd, qdd, gravity)]
        return float(self._lib.csm_seg_bench(reps, *args, tau))

    def batch_ns(self, q, qd, qdd, gravity, reps: int = 20) -> float:
        """Thread CPU time per state of the states ``(B, n)`` evaluated one after another in C [ns]."""
        tau = np.zeros(np.shape(q))
        args = [np.ascontiguousarray(x, dtype=np.float64) for x in (q, qd, qdd, gravity)]
        return float(self._lib.csm_seg_batch(len(tau), reps, *args, tau))


RNEA_CPP = r"""
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/model.hpp>
#include <pinocchio/parsers/urdf.hpp>
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <string>
#include <vector>
// Usage: rnea_time URDF ROUNDS [JOINT=VALUE ...]: median ns of one rnea call in thread CPU time.
static double now() {
  timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return t.tv_sec * 1e9 + t.tv_nsec;
}
int main(int argc, char **argv) {
  pinocchio::Model full;
  pinocchio::urdf::buildModel(argv[1], full);
  const int rounds = std::atoi(argv[2]);
  std::vector<pinocchio::JointIndex> lock;
  Eigen::VectorXd q0 = pinocchio::neutral(full);
  for (int i = 3; i < argc; i++) {
    std::string a = argv[i];
    auto eq = a.find('=');
    auto id = full.getJointId(a.substr(0, eq));
    lock.push_back(id);
    q0[full.joints[id].idx_q()] = std::atof(a.substr(eq + 1).c_str());
  }
  pinocchio::Model model = lock.empty() ? full : pinocchio::buildReducedModel(full, lock, q0);
  pinocchio::Data data(model);
  const int S = 1000;
  std::vector<Eigen::VectorXd> q(S), v(S), a(S);
  for (int s = 0; s < S; s++) {
    Eigen::VectorXd one = Eigen::VectorXd::Ones(model.nq);
    q[s] = pinocchio::randomConfiguration(model, -one, one);
    v[s] = Eigen::VectorXd::Random(model.nv); a[s] = Eigen::VectorXd::Random(model.nv);
  }
  std::vector<double> per;
  double sink = 0;
  for (int r = 0; r < rounds; r++) {
    double t0 = now();
    for (int k = 0; k < 20; k++)
      for (int s = 0; s < S; s++) sink += pinocchio::rnea(model, data, q[s], v[s], a[s])[0];
    per.push_back((now() - t0) / (20.0 * S));
  }
  std::sort(per.begin(), per.end());
  std::printf("{\"nv\": %d, \"rnea_ns\": %.1f, \"sink\": %g}\n", (int)model.nv, per[per.size() / 2],
              sink * 0);
}
"""

_PIN_FLAGS = [
    "-std=c++17",
    "-O3",
    "-DNDEBUG",
    "-DBOOST_MPL_LIMIT_LIST_SIZE=30",
    "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
    "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
    "-DBOOST_FUSION_INVOKE_MAX_ARITY=12",
    "-DPINOCCHIO_WITH_URDFDOM",
]


def rnea_timer(work: Path) -> Path | None:
    """Pinocchio's C++ ``rnea`` timer (:data:`RNEA_CPP`) built against the pin wheel, or ``None`` without
    ``g++`` or Eigen's headers; cached in ``work`` by its source's hash (the first build takes minutes)."""
    import cmeel

    prefix = Path(cmeel.__file__).resolve().parents[1] / "cmeel.prefix"
    if shutil.which("g++") is None or not (prefix / "include" / "eigen3").exists():
        return None
    key = hashlib.sha256(RNEA_CPP.encode()).hexdigest()[:16]
    exe = work / f"rnea_time_{key}"
    if exe.exists():
        return exe
    work.mkdir(parents=True, exist_ok=True)
    cpp = work / f"rnea_time_{key}.cpp"
    cpp.write_text(RNEA_CPP)
    inc = [f"-isystem{prefix / d}" for d in ("include", "include/eigen3", "include/urdfdom_headers")]
    libs = ["-lpinocchio_parsers", "-lpinocchio_default", "-lurdfdom_model", "-lboost_filesystem"]
    libs += ["-lboost_serialization", f"-L{prefix / 'lib'}", f"-Wl,-rpath,{prefix / 'lib'}"]
    subprocess.run(
        ["g++", *_PIN_FLAGS, *inc, str(cpp), "-o", str(exe), *libs], check=True, capture_output=True
    )
    return exe


def rnea_ns(exe: Path, urdf: Path, lock: dict | None, rounds: int = 7) -> float:
    """Median thread CPU time of one C++ ``rnea`` call on ``urdf`` with ``lock``'s joints fixed [ns]."""
    args = [str(exe), str(urdf), str(rounds), *(f"{k}={v}" for k, v in (lock or {}).items())]
    import json

    return float(
        json.loads(subprocess.run(args, check=True, capture_output=True, text=True).stdout)["rnea_ns"]
    )


def available() -> bool:
    """Whether ``gcc`` is on the path."""
    return shutil.which("gcc") is not None
