"""A hand-written C ceiling beside the bench: the bench's forward workload (``auvjax bench``: the
paper scenario as ``bench.paper_system`` builds it, the passive law, the high-pass filter, the two
spheres, RK4 at ``bench.DT``, N = 1024 members from ``bench.start_poses``, 2000 steps,
summaries only) as one C kernel (``benchmarks/c_ceiling/rollout.c``), against the JAX forward
rollout in the same process.

The kernel does per step what the rollout does with ``store=False``: the four stages, the force
and V at the step's start, the running max of |tau| and of V(k+1) - V(k), and the divergence check
(freezing a bad member). Structure of arrays, members innermost under ``#pragma omp simd`` (so
GCC vectorises across members and calls glibc's libmvec for sin, cos, tanh, expm1, log1p),
tiles of members shared by OpenMP threads (one per available core), float32 and float64 builds
(macro ``REAL``), ``-O3 -march=native -ffast-math -fopenmp``. It is compiled here at run time
with the system's C compiler (``cc`` or ``gcc``) into a shared library in a cache folder (keyed by
the source, the flags and the compiler) and called through ``ctypes`` on NumPy arrays. Without a
C compiler the script says so in one line and exits 0, writing nothing.

Method:

- agreement: the C kernel and the JAX rollout from the same starts; the final state (eta, nu,
  eps), the final force and V, the peak |tau| and the largest increase of V, and the divergence
  flags. The bound on the state (``bound``):
  ``|x_C - x_JAX| <= ULPS_PER_STEP * eps * steps * G * max|x|``: each step of either program
  commits at most ULPS_PER_STEP ulps of max|x| (a few hundred operations per component whose
  sums ``-ffast-math`` reorders, libm's and libmvec's functions within 4 ulp, the rollout's
  polynomial sines), and a step's error is carried to the end amplified by at most G, measured
  as the largest amplification of a small perturbation of the starts over the horizon (by the
  JAX rollout in float64; at least 1). The same formula in float32 (eps 2^-23) is the looser
  float32 bound. The final force, V, the peak |tau| and V's largest increase are bounded alike,
  with their own largest magnitude (V's for its increase) in place of max|x|.
- timing: the JAX program compiled ahead of time as ``auvjax bench`` compiles it
  (``bench._forward_fn``, host devices as ``auvjax`` configures them: one per core), then one
  warm-up call of each, then PAIRS interleaved pairs (C, JAX, C, JAX, ...), per dtype; vehicle-
  steps per second = N * steps / wall time of one call (median over the pairs), and the median of
  the per-pair ratios JAX time / C time.

    python benchmarks/c_ceiling.py   # writes results/c_ceiling/<date>-<machine>-<N>dev.json
    python benchmarks/c_ceiling.py --check-only   # agreement only, small N
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import hashlib
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from auvjax import sharding

if __name__ == "__main__":
    sharding.configure_host_devices()  # one host device per core, before JAX starts its backend
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")  # idle OpenMP threads do not spin

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from auvjax import dynamics, regions  # noqa: E402
from auvjax.experiments import bench  # noqa: E402
from auvjax.io.results import run_metadata  # noqa: E402
from auvjax.kinematics import PITCH_LIMIT  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "benchmarks" / "c_ceiling" / "rollout.c"
OUT = ROOT / "benchmarks" / "results" / "c_ceiling"
FLAGS = ("-O3", "-march=native", "-ffast-math", "-fopenmp")
LIB_FLAGS = ("-fPIC", "-shared")
N, PAIRS = 1024, 7
CHECK_N, CHECK_STEPS = 64, 200
DTYPES = ("float32", "float64")
#: Round-off one step may commit, in ulps of max|x| (module docstring: the state bound).
ULPS_PER_STEP = 100
#: Relative size of the start perturbation that measures the growth G.
GROWTH_PERTURBATION = 1e-7
#: The parameter vector's layout (rollout.c's enum P_*).
P_MINV, P_M, P_DLIN, P_DQUAD, P_W, P_B, P_RG, P_RB = 0, 36, 72, 78, 84, 85, 86, 89
P_KD, P_KV, P_LAM, P_DELTA, P_KF, P_ALPHA, P_ETAD = 92, 98, 104, 110, 116, 122, 123
P_NSPH, P_SPH, P_PITCH, P_LEN = 129, 130, 154, 155
MAX_SPHERES = 4


# ---- the compiler and the kernel --------------------------------------------------------------


def compiler() -> str | None:
    """The system's C compiler (``cc``, else ``gcc``), or None."""
    return shutil.which("cc") or shutil.which("gcc")


def compiler_version(cc: str) -> str:
    """The first line of ``cc --version``."""
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, check=True).stdout
    return out.splitlines()[0].strip()


def cache_dir() -> Path:
    """Where the built kernels are kept: a folder of the system's temporary directory."""
    return Path(tempfile.gettempdir()) / "auvjax-c-ceiling"


def build(real: str, n_spheres: int, cc: str) -> Path:
    """The shared library of the kernel for ``real`` ("float" or "double") and ``n_spheres``,
    compiled unless an identical build (same source, flags and compiler) is cached."""
    defines = (f"-DREAL={real}", f"-DNSPH={n_spheres}")
    args = (*FLAGS, *LIB_FLAGS, *defines)
    key = hashlib.sha256(
        SOURCE.read_bytes() + " ".join(args).encode() + compiler_version(cc).encode()
    ).hexdigest()[:16]
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    lib = folder / f"rollout-{real}-{n_spheres}-{key}.so"
    if not lib.exists():
        tmp = folder / f".{lib.name}.{os.getpid()}.tmp"
        subprocess.run([cc, *args, str(SOURCE), "-o", str(tmp), "-lm"], check=True)
        os.replace(tmp, lib)
    return lib


class Kernel:
    """The C rollout of one build, called on NumPy arrays."""

    def __init__(self, dtype: str, n_spheres: int, cc: str):
        self.dtype = np.dtype(dtype)
        real = "float" if self.dtype == np.float32 else "double"
        self.path = build(real, n_spheres, cc)
        lib = ctypes.CDLL(str(self.path))
        fn = lib.auv_ceiling_rollout
        arr = np.ctypeslib.ndpointer(self.dtype, flags="C_CONTIGUOUS")
        ints = np.ctypeslib.ndpointer(np.int32, flags="C_CONTIGUOUS")
        f64 = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_double, f64]
        fn.argtypes += [arr] * 5 + [ints, ctypes.c_int]
        fn.restype = ctypes.c_int
        self._fn, self._lib = fn, lib

    def rollout(self, params: np.ndarray, x0: np.ndarray, n_steps: int, dt: float, threads: int):
        """Final state (N, 18) and summaries of the rollouts from x0 (N, 18): a dict of
        N-first arrays (tau (N, 6) at the final state, peak_tau (N, 6), v (N,) final V,
        v_max_increase (N,), diverged_step (N,) int, -1 if none)."""
        n = x0.shape[0]
        x = np.ascontiguousarray(np.asarray(x0, self.dtype).T)
        tau, peak = np.empty((6, n), self.dtype), np.empty((6, n), self.dtype)
        v, vinc = np.empty(n, self.dtype), np.empty(n, self.dtype)
        div = np.empty(n, np.int32)
        rc = self._fn(n, n_steps, dt, params, x, tau, peak, v, vinc, div, threads)
        if rc != 0:
            raise ValueError(f"the C kernel refused its arguments (code {rc})")
        return {
            "x": x.T,
            "tau": tau.T,
            "peak_tau": peak.T,
            "v": v,
            "v_max_increase": vinc,
            "diverged_step": div,
        }


def threads() -> int:
    """OpenMP threads: one per available core."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def params_of(system) -> np.ndarray:
    """The kernel's parameter vector (P_LEN float64, rollout.c's layout) of a closed loop the
    kernel implements: the ideal loop (no actuator, sensor, current or compensation), Euler
    attitude, the passive law, the controller's model equal to the plant, spheres only."""
    ctrl, plant = system.ctrl, system.plant
    extras = (system.actuator, system.sensor, system.current, ctrl.comp)
    if any(e is not None for e in extras) or system.attitude != "euler":
        raise ValueError("the C kernel implements the ideal closed loop in Euler attitude only")
    if ctrl.law != "passive":
        raise ValueError(f"the C kernel implements the passive law only, got {ctrl.law!r}")
    if not all(isinstance(r, regions.Sphere) for r in ctrl.regions):
        raise ValueError("the C kernel implements spherical regions only")
    if len(ctrl.regions) > MAX_SPHERES:
        raise ValueError(f"the C kernel takes at most {MAX_SPHERES} spheres")
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), system.model, plant)
    if not all(jax.tree.leaves(same)):
        raise ValueError("the C kernel assumes the controller's model is the plant")

    def f64(a):
        return np.asarray(a, np.float64).ravel()

    terms = dynamics.inertia_terms(plant)
    q = np.zeros(P_LEN)
    q[P_MINV : P_MINV + 36] = f64(terms.m_inv)
    q[P_M : P_M + 36] = f64(terms.m_rb + plant.m_a)
    q[P_DLIN : P_DLIN + 6], q[P_DQUAD : P_DQUAD + 6] = f64(plant.d_lin), f64(plant.d_quad)
    q[P_W], q[P_B] = f64(plant.weight)[0], f64(plant.buoyancy)[0]
    q[P_RG : P_RG + 3], q[P_RB : P_RB + 3] = f64(plant.r_g), f64(plant.r_b)
    g = ctrl.gains
    for off, val in ((P_KD, g.k_d), (P_KV, g.k_v), (P_LAM, g.lam), (P_DELTA, g.delta)):
        q[off : off + 6] = f64(val)
    q[P_KF : P_KF + 6], q[P_ALPHA] = f64(g.k_filt), f64(g.alpha)[0]
    q[P_ETAD : P_ETAD + 6] = f64(ctrl.eta_d)
    q[P_NSPH] = len(ctrl.regions)
    for s, r in enumerate(ctrl.regions):
        sign = 1.0 if r.mode == "attract" else -1.0
        q[P_SPH + 6 * s : P_SPH + 6 * s + 6] = [*f64(r.center), f64(r.radius)[0], f64(r.k)[0], sign]
    q[P_PITCH] = PITCH_LIMIT
    return q


# ---- the two rollouts -------------------------------------------------------------------------


def setup(dtype: str, n: int, gains: dict | None = None):
    """(system, JAX initial batch, the same starts as (n, 18) float64) of the bench; ``gains``:
    controller gains set instead of the paper's (``k_d``, ``lam``, ... as arrays or scalars)."""
    system = bench.paper_system(jnp.dtype(dtype))
    if gains:
        g = system.ctrl.gains
        new = {
            k: jnp.broadcast_to(jnp.asarray(v, g.k_d.dtype), jnp.shape(getattr(g, k)))
            for k, v in gains.items()
        }
        ctrl = dataclasses.replace(system.ctrl, gains=dataclasses.replace(g, **new))
        system = dataclasses.replace(system, ctrl=ctrl)
    x0 = bench.initial_batch(system, n)
    flat = np.concatenate([np.asarray(a, np.float64) for a in (x0.eta, x0.nu, x0.zf)], axis=1)
    return system, x0, flat


def jax_program(system, x0, n_steps: int):
    """The bench's forward rollout, compiled ahead of time as ``bench.measure`` compiles it."""
    return jax.jit(bench._forward_fn(n_steps)).lower(system, x0).compile()


def jax_summary(program, system, x0) -> dict:
    """The JAX rollout's final state and summaries, as float64 NumPy arrays (N first)."""
    _, s = jax.block_until_ready(program(system, x0))
    f = s.final
    return {
        "eta": f.eta,
        "nu": f.nu,
        "eps": f.eps,
        "tau": f.tau,
        "v": f.v,
        "peak_tau": s.peak_tau,
        "v_max_increase": s.v_max_increase,
        "diverged_step": s.diverged_step,
    }


def c_summary(out: dict, params: np.ndarray) -> dict:
    """The C kernel's outputs in the keys of :func:`jax_summary` (eps = zf + K eb)."""
    x = np.asarray(out["x"], np.float64)
    eta, nu, zf = x[:, :6], x[:, 6:12], x[:, 12:]
    eps = zf + params[P_KF : P_KF + 6] * (eta - params[P_ETAD : P_ETAD + 6])
    res = {"eta": eta, "nu": nu, "eps": eps}
    res.update({k: out[k] for k in ("tau", "v", "peak_tau", "v_max_increase", "diverged_step")})
    return res


def growth(program, system, x0) -> float:
    """G: the largest amplification, over members, of a small perturbation of the start state
    (max norm, GROWTH_PERTURBATION relative to max|x0|) at the end of the horizon, measured
    with the JAX rollout (so that it does not depend on the kernel under test); at least 1."""
    leaves = [np.asarray(a, np.float64) for a in (x0.eta, x0.nu, x0.zf)]
    h = GROWTH_PERTURBATION * max(float(np.max(np.abs(a))) for a in leaves)
    rng = np.random.default_rng(1)
    moved = x0._replace(
        **{
            k: jnp.asarray(a + h * rng.choice([-1.0, 1.0], a.shape), system.ctrl.eta_d.dtype)
            for k, a in zip(("eta", "nu", "zf"), leaves, strict=True)
        }
    )
    a, b = (jax_summary(program, system, x) for x in (x0, moved))
    diff = max(float(np.max(np.abs(np.asarray(b[k]) - np.asarray(a[k])))) for k in STATE)
    return max(1.0, diff / h)


def bound(dtype: str, n_steps: int, g: float, scale: float) -> float:
    """ULPS_PER_STEP * eps * steps * G * scale (module docstring)."""
    return ULPS_PER_STEP * float(np.finfo(dtype).eps) * n_steps * g * scale


STATE = ("eta", "nu", "eps")
#: The summaries compared, each bounded as the state is, relative to its own largest magnitude
#: (V's for its largest increase).
SUMMARIES = {"tau": "tau", "peak_tau": "peak_tau", "v": "v", "v_max_increase": "v"}


def agreement(
    dtype: str,
    n: int,
    n_steps: int,
    cc: str,
    g: float | None = None,
    reference: np.ndarray | None = None,
    gains: dict | None = None,
) -> tuple[dict, np.ndarray]:
    """The C kernel against the JAX rollout in ``dtype`` from the bench's first ``n`` starts:
    (the largest differences, their bounds and whether all hold; the JAX final state (n, 18):
    eta, nu, eps, float64). ``g``: the growth G (measured here, with this dtype's JAX rollout,
    when None: pass float64's). ``reference``: a float64 JAX final state from the same starts,
    against which both float32 results' errors are reported. ``gains``: as :func:`setup`'s."""
    system, x0, flat = setup(dtype, n, gains)
    params = params_of(system)
    kernel = Kernel(dtype, len(system.ctrl.regions), cc)
    c = c_summary(kernel.rollout(params, flat, n_steps, bench.DT, threads()), params)
    program = jax_program(system, x0, n_steps)
    if g is None:
        g = growth(program, system, x0)
    j = {k: np.asarray(v, np.float64) for k, v in jax_summary(program, system, x0).items()}
    state_c = np.concatenate([c[k] for k in STATE], axis=1)
    state_j = np.concatenate([j[k] for k in STATE], axis=1)
    scale = float(max(np.max(np.abs(flat)), np.max(np.abs(state_j))))
    res = {"dtype": dtype, "n": n, "n_steps": n_steps, "growth": g, "state_scale": scale}
    res["state_bound"] = bound(dtype, n_steps, g, scale)
    for k in STATE:
        res[f"max_abs_diff_{k}"] = float(np.max(np.abs(c[k] - j[k])))
    res["max_abs_diff_state"] = float(np.max(np.abs(state_c - state_j)))
    holds = [res["max_abs_diff_state"] <= res["state_bound"]]
    for k, like in SUMMARIES.items():
        diff = float(np.max(np.abs(c[k] - j[k])))
        res[f"max_abs_diff_{k}"] = diff
        res[f"bound_{k}"] = bound(dtype, n_steps, g, float(np.max(np.abs(j[like]))))
        holds.append(diff <= res[f"bound_{k}"])
    res["diverged_c"] = int(np.sum(c["diverged_step"] >= 0))
    res["diverged_jax"] = int(np.sum(j["diverged_step"] >= 0))
    res["diverged_same"] = bool(np.array_equal(c["diverged_step"], j["diverged_step"]))
    if reference is not None:
        res["max_abs_err_state_c_vs_jax_f64"] = float(np.max(np.abs(state_c - reference)))
        res["max_abs_err_state_jax_vs_jax_f64"] = float(np.max(np.abs(state_j - reference)))
    res["ok"] = bool(all(holds) and res["diverged_same"])
    return res, state_j


# ---- timing -----------------------------------------------------------------------------------


def timing(dtype: str, n: int, n_steps: int, pairs: int, cc: str) -> dict:
    """Interleaved pairs (C, JAX) after one warm-up call each, JAX compiled first."""
    system, x0, flat = setup(dtype, n)
    params = params_of(system)
    kernel = Kernel(dtype, len(system.ctrl.regions), cc)
    t0 = time.perf_counter()
    program = jax_program(system, x0, n_steps)
    compile_s = time.perf_counter() - t0
    nt = threads()

    def run_c():
        kernel.rollout(params, flat, n_steps, bench.DT, nt)

    def run_jax():
        jax.block_until_ready(program(system, x0))

    run_c()
    run_jax()
    t_c, t_j = [], []
    for _ in range(pairs):
        for fn, acc in ((run_c, t_c), (run_jax, t_j)):
            t0 = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t0)
    work = n * n_steps
    tag = "f32" if dtype == "float32" else "f64"
    return {
        f"c_vsps_{tag}": work / statistics.median(t_c),
        f"jax_vsps_{tag}": work / statistics.median(t_j),
        f"ratio_jax_over_c_{tag}": statistics.median(j / c for j, c in zip(t_j, t_c, strict=True)),
        f"c_s_{tag}": t_c,
        f"jax_s_{tag}": t_j,
        f"jax_compile_s_{tag}": compile_s,
    }


# ---- the machine ------------------------------------------------------------------------------


def vector_width() -> str | None:
    """The CPU's widest vector unit, "AVX-512" or "AVX2", from its flags in /proc/cpuinfo (None
    where neither or not known)."""
    try:
        found = re.search(r"^flags\s*:(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
    except OSError:
        return None
    flags = set(found.group(1).split()) if found else set()
    if "avx512f" in flags:
        return "AVX-512"
    return "AVX2" if "avx2" in flags else None


def machine(meta: dict) -> str:
    """The machine word of a result file's name (benchmarks/README.md), as numpy_baseline.py
    forms it: the processor's family or the accelerator's kind, lowercase."""
    text = meta.get("device_kind") or meta.get("cpu") or "host"
    skip = {"intel", "r", "tm", "amd", "nvidia", "processor", "cpu"}
    return next((w for w in re.findall(r"[a-z0-9]+", text.lower()) if w not in skip), "host")


def libmvec_calls(lib: Path) -> list[str]:
    """The libmvec functions the built kernel calls (``nm -D``; empty where nm is missing)."""
    nm = shutil.which("nm")
    if nm is None:
        return []
    out = subprocess.run([nm, "-D", str(lib)], capture_output=True, text=True).stdout
    return sorted({m.group(1) for m in re.finditer(r"U (_ZGV\w+)", out)})


def _print_agreement(a: dict) -> None:
    print(
        f"{a['dtype']} N = {a['n']} x {a['n_steps']} steps: state differs by "
        f"{a['max_abs_diff_state']:.3g} (bound {a['state_bound']:.3g}, G = {a['growth']:.3g}, "
        f"max|x| = {a['state_scale']:.3g}); "
        + ", ".join(f"{k} {a[f'max_abs_diff_{k}']:.3g} ({a[f'bound_{k}']:.3g})" for k in SUMMARIES)
        + f"; diverged {a['diverged_c']} / {a['diverged_jax']}: {'ok' if a['ok'] else 'FAILED'}"
    )
    if "max_abs_err_state_c_vs_jax_f64" in a:
        print(
            f"  against JAX float64: C {a['max_abs_err_state_c_vs_jax_f64']:.3g}, "
            f"JAX {a['max_abs_err_state_jax_vs_jax_f64']:.3g}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, help=f"members (default {N}; --check-only {CHECK_N})")
    ap.add_argument(
        "--steps",
        type=int,
        help=f"RK4 steps (default {bench.N_STEPS}; --check-only {CHECK_STEPS})",
    )
    ap.add_argument("--pairs", type=int, default=PAIRS, help="timed pairs (default %(default)s)")
    ap.add_argument("--check-only", action="store_true", help="agreement only, small N")
    args = ap.parse_args(argv)
    cc = compiler()
    if cc is None:
        print("c_ceiling: no C compiler (cc or gcc) found; nothing measured, nothing written")
        return 0
    jax.config.update("jax_enable_x64", True)
    n = args.n or (CHECK_N if args.check_only else N)
    steps = args.steps or (CHECK_STEPS if args.check_only else bench.N_STEPS)
    checks = {}
    checks["float64"], ref = agreement("float64", n, steps, cc)
    checks["float32"], _ = agreement("float32", n, steps, cc, checks["float64"]["growth"], ref)
    for a in checks.values():
        _print_agreement(a)
    ok = all(a["ok"] for a in checks.values())
    if args.check_only:
        return 0 if ok else 1
    load_before = [round(x, 2) for x in os.getloadavg()]
    rec: dict = {"n": n, "n_steps": steps, "dt": bench.DT, "method": bench.METHOD}
    rec["pairs"] = args.pairs
    for dtype in DTYPES:
        rec.update(timing(dtype, n, steps, args.pairs, cc))
    rec["load_average"] = {"before": load_before, "after": [round(x, 2) for x in os.getloadavg()]}
    rec["agreement"] = checks
    rec["agreement_ok"] = ok
    lib = build("float", len(bench.paper_system(jnp.float32).ctrl.regions), cc)
    rec["c"] = {
        "compiler": compiler_version(cc),
        "flags": " ".join(FLAGS),
        "threads": threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "libmvec_calls_f32": libmvec_calls(lib),
    }
    dev = sharding.describe_devices()
    rec["devices"] = f"{dev['count']} x {dev['kind']}"
    rec["vector_width"] = vector_width()
    rec["metadata"] = run_metadata(None, bench.SEED, None)
    for tag in ("f32", "f64"):
        print(
            f"{tag}: C {rec[f'c_vsps_{tag}'] / 1e6:.2f} M vehicle-steps/s, JAX "
            f"{rec[f'jax_vsps_{tag}'] / 1e6:.2f} M/s, JAX/C time ratio (median of "
            f"{args.pairs} pairs) {rec[f'ratio_jax_over_c_{tag}']:.2f}"
        )
    print(f"load average {rec['load_average']}")
    OUT.mkdir(parents=True, exist_ok=True)
    meta = rec["metadata"]
    path = OUT / f"{meta['created_utc'][:10]}-{machine(meta)}-{meta['device_count']}dev.json"
    path.write_text(json.dumps(rec, indent=1) + "\n")
    print(f"wrote {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
