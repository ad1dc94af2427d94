"""``auvjax bench``: throughput, compile time, gradient cost and memory of a fixed workload.

Workload (fixed, so numbers compare across machines and versions): the paper scenario
(docs/paper.md: ODIN preset, paper gains and regions, passive law), RK4, ``dt = 0.01`` s,
2000 steps (20 s), batches of N = 1, 64, 1024, 8192 members from random poses about the paper's
start pose, in float32 and float64, summaries only (``store=False``). Every number is the median
of repeated runs in one process, after a separate first call.

- forward: vehicle-steps per second = N * steps / wall time of one batch rollout.
- compile: ahead-of-time ``lower(...).compile()`` of the jitted program (tracing included).
- gradient: d/d(K_d, K_v, alpha, lambda, delta) of a Monte-Carlo cost, the mean over members of
  the time integral of ``|eta - eta_d|^2 + TORQUE_WEIGHT |tau|^2`` (a rollout monitor), divided by
  the horizon. Reverse mode checkpoints every step (``SEGMENT`` = 1: the forward pass keeps each
  step's carry, the backward pass recomputes one step at a time, so memory grows with the steps
  times the state, not with their intermediates); forward mode is
  ``jax.jacfwd`` over the five parameters. Both differentiate the rollout's form for gradients
  (``for_gradient=True``: RK4 stages written out, fences by value); the cost without
  derivatives runs the evaluation form (stage loop), the faster one to evaluate.
  Reported as time / the time of the same cost evaluated without derivatives.
- memory: XLA's own account of the compiled program (arguments + outputs + temporaries - aliased,
  summed over devices): what the program needs at its peak, independent of other processes.
  The process's peak resident set (``ru_maxrss``) is reported as well.

The plain-NumPy baseline on the same model is ``benchmarks/numpy_baseline.py`` (the NumPy
reference is the tests' oracle and lives with them).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import batch, config, sharding
from auvjax.controller import PAPER_TARGET
from auvjax.io import results
from auvjax.layout import sum_rows
from auvjax.rollouts import GRAD_MODES, Monitor, Sim

DT = 0.01
N_STEPS = 2000
METHOD = "rk4"
SIZES = (1, 64, 1024, 8192)
DTYPES = ("float32", "float64")
GRAD_N = 1024
GRAD_MEM_N = 4096
#: Steps per checkpointed segment of the reverse-mode gradient. 1: every step is checkpointed
#: and the carries of all steps are kept, which spares the recomputation of each segment that
#: longer segments need, at more memory (docs/performance.md#reverse-mode-checkpoints-every-step).
SEGMENT = 1
#: Weight of the torque term of the bench cost, 1/N^2: tau ~ 1e2 N, so the term is ~1 % of the
#: pose term.
TORQUE_WEIGHT = 1e-6
#: The paper's start pose; members are drawn uniformly within +-POSE_SPREAD of it.
START = np.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0])
POSE_SPREAD = np.array([1.0, 1.0, 1.0, 0.2, 0.2, 0.2])
SEED = 0
GAIN_NAMES = ("k_d", "k_v", "alpha", "lam", "delta")
#: ``--quick`` keeps N = 1024 and both dtypes of the forward rollout (float64 only to give its
#: headline key), the gradient in float32.
QUICK_DTYPES = DTYPES
#: ``--quick`` times forward mode only: its program compiles faster than reverse mode's (which
#: would also be compiled a second time for the memory at N = 4096), so ``--quick`` stays short;
#: its ``grad_ratio_f32_n1024`` is forward mode's (docs/performance.md).
QUICK_GRAD_MODES = ("forward",)


def _cost_update(acc, s, w):
    eb = s.eta - jnp.asarray(PAPER_TARGET, s.eta.dtype)
    return acc + w * (sum_rows(eb * eb) + TORQUE_WEIGHT * sum_rows(s.tau * s.tau))


#: Running time integral of the bench cost's integrand (module level: a static argument of the
#: jitted rollout must keep its identity between calls, or every call recompiles).
COST_MONITOR = Monitor(lambda s: jnp.zeros((), s.eta.dtype), _cost_update)


def paper_system(dtype):
    """The paper scenario's closed loop (the built-in default config)."""
    return config.build_system(config.load_config(), dtype)


def start_poses(n: int, seed: int = SEED) -> np.ndarray:
    """(n, 6) poses uniform within +-POSE_SPREAD of the paper's start pose."""
    rng = np.random.default_rng(seed)
    return START + POSE_SPREAD * rng.uniform(-1.0, 1.0, (n, 6))


def initial_batch(system, n: int):
    """Batched initial states (n, ...) at rest from the bench's fixed start poses (n, 6)."""
    return batch.initial_states(system, jnp.asarray(start_poses(n), system.ctrl.eta_d.dtype))


def with_gains(system, log_gains):
    """The system with scalar K_d, K_v, alpha, lambda, delta = exp(log_gains) (5,) on all axes
    (positive by construction)."""
    kd, kv, alpha, lam, delta = jnp.exp(log_gains)
    g = system.ctrl.gains
    gains = dataclasses.replace(
        g,
        k_d=jnp.full_like(g.k_d, kd),
        k_v=jnp.full_like(g.k_v, kv),
        alpha=jnp.asarray(alpha, g.alpha.dtype),
        lam=jnp.full_like(g.lam, lam),
        delta=jnp.full_like(g.delta, delta),
    )
    return dataclasses.replace(system, ctrl=dataclasses.replace(system.ctrl, gains=gains))


def paper_log_gains(system) -> jax.Array:
    """log of the system's scalar K_d, K_v, alpha, lambda, delta, (5,): the gradient's point."""
    g = system.ctrl.gains
    return jnp.log(jnp.stack([g.k_d[0], g.k_v[0], g.alpha, g.lam[0], g.delta[0]]))


def make_cost(
    n_steps: int, checkpoint: bool, segment: int, for_gradient: bool | None = None
) -> Callable:
    """cost(log_gains (5,), system, x0) -> () Monte-Carlo mean of the integrated cost / horizon.

    for_gradient: the rollout's program form (``auvjax.rollouts.rollout``; None: as
    ``checkpoint``)."""
    sim = Sim(
        method=METHOD,
        save_every=segment if checkpoint else 1,
        checkpoint=checkpoint,
        for_gradient=for_gradient,
    )

    def cost(log_gains, system, x0):
        _, summ = batch.rollout_batch(
            with_gains(system, log_gains),
            x0,
            DT,
            n_steps,
            sim=sim,
            store=False,
            monitors=(COST_MONITOR,),
        )
        return jnp.mean(summ.monitors[0]) / (n_steps * DT)

    return cost


def _forward_fn(n_steps: int):
    def fwd(system, x0):
        return batch.rollout_batch(system, x0, DT, n_steps, sim=Sim(method=METHOD), store=False)

    return fwd


def _mem_bytes(compiled, n_devices: int) -> int | None:
    """Peak bytes of a compiled program per XLA (per device, times the device count)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None
    if m is None:
        return None
    per = (
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )
    return int(per) * n_devices


def _block(out):
    return jax.block_until_ready(out)


@dataclasses.dataclass
class Timing:
    """One timed workload: compile, first call and median of repeated calls (s); program memory
    (bytes, XLA's account) or None where the backend does not report it; the last output."""

    compile_s: float
    first_s: float
    median_s: float
    runs: list
    mem_bytes: int | None
    output: object = None


def measure(fn: Callable, args: tuple, repeats: int, n_devices: int) -> Timing:
    """AOT-compile ``jit(fn)`` for ``args``, one first call, then the median of ``repeats``."""
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    _block(compiled(*args))
    t_first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _block(compiled(*args))
        runs.append(time.perf_counter() - t0)
    mem = _mem_bytes(compiled, n_devices)
    return Timing(t_compile, t_first, statistics.median(runs), runs, mem, out)


def compile_only(fn: Callable, args: tuple, n_devices: int) -> tuple[float, int | None]:
    """(seconds to lower and compile ``jit(fn)`` ahead of time, program memory in bytes)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0, _mem_bytes(compiled, n_devices)


def run_bench(
    quick: bool = False,
    *,
    n_steps: int = N_STEPS,
    sizes: tuple[int, ...] | None = None,
    dtypes: tuple[str, ...] | None = None,
    grad_n: int = GRAD_N,
    grad_mem_n: int = GRAD_MEM_N,
    segment: int = SEGMENT,
    repeats: int | None = None,
    grad_modes: tuple[str, ...] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Run the workload and return the flat dict of results (keys as in the JSON file).

    ``quick``: N = 1024 only, forward-mode gradient only. The keyword arguments shrink the
    workload (tests); the documented numbers use the defaults.
    """
    log = log or (lambda msg: None)
    if sizes is None:
        sizes = (GRAD_N,) if quick else SIZES
    if dtypes is None:
        dtypes = QUICK_DTYPES if quick else DTYPES
    if grad_modes is None:
        grad_modes = QUICK_GRAD_MODES if quick else GRAD_MODES
    for mode in grad_modes:
        if mode not in GRAD_MODES:
            raise ValueError(f"grad_modes: unknown {mode!r} (expected one of {GRAD_MODES})")
    for name in dtypes:
        if name not in DTYPES:
            raise ValueError(f"dtype: unknown {name!r} (expected one of {DTYPES})")
    if n_steps % segment:
        raise ValueError(f"segment: n_steps ({n_steps}) must be a multiple of {segment}")
    if "float64" in dtypes and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    reps = repeats if repeats is not None else (3 if quick else 5)
    dev = sharding.describe_devices()
    n_dev = dev["count"]
    res: dict = {
        "devices": f"{n_dev} x {dev['kind']}",
        "device_count": n_dev,
        "device_kind": dev["kind"],
        "platform": dev["platform"],
        "process_count": dev["processes"],
        "n_steps": n_steps,
        "dt": DT,
        "method": METHOD,
        "segment_steps": segment,
        "quick": bool(quick),
        "memory_measure": "XLA memory_analysis: arguments + outputs + temporaries - aliased, "
        "summed over devices",
    }

    compile_fwd = []
    for name in dtypes:
        dtype = jnp.dtype(name)
        tag = "f32" if name == "float32" else "f64"
        system = paper_system(dtype)
        for n in sizes:
            x0 = initial_batch(system, n)
            t = measure(_forward_fn(n_steps), (system, x0), reps if n <= 1024 else 3, n_dev)
            vsps = n * n_steps / t.median_s
            res[f"forward_vsps_{tag}_n{n}"] = vsps
            res[f"forward_s_{tag}_n{n}"] = t.median_s
            res[f"compile_s_forward_{tag}_n{n}"] = t.compile_s
            res[f"forward_peak_mem_gb_{tag}_n{n}"] = (t.mem_bytes or 0) / 1e9
            compile_fwd.append(t.compile_s)
            log(
                f"forward {name} N={n:5d}: {vsps / 1e6:8.3f} M vehicle-steps/s "
                f"({t.median_s:.3f} s), compile {t.compile_s:.2f} s"
            )
    res["compile_s_forward"] = max(compile_fwd)

    # Gradient of the Monte-Carlo cost, float32, N = grad_n; then the peak memory of the same
    # programs at N = grad_mem_n (compiled, not run).
    system = paper_system(jnp.float32)
    p0 = paper_log_gains(system)
    x0 = initial_batch(system, grad_n)
    x0m = initial_batch(system, grad_mem_n)
    cost_plain = make_cost(n_steps, checkpoint=False, segment=segment)
    programs = {
        "reverse": jax.grad(make_cost(n_steps, checkpoint=True, segment=segment)),
        "forward": jax.jacfwd(make_cost(n_steps, False, segment, for_gradient=True)),
    }
    tag, tag_m = f"f32_n{grad_n}", f"f32_n{grad_mem_n}"
    t_cost = measure(cost_plain, (p0, system, x0), reps, n_dev)
    res[f"cost_s_{tag}"] = t_cost.median_s
    res[f"cost_peak_mem_gb_{tag}"] = (t_cost.mem_bytes or 0) / 1e9
    grads = {}
    for mode in grad_modes:
        t = measure(programs[mode], (p0, system, x0), max(2, reps - 2), n_dev)
        grads[mode] = np.asarray(t.output, float)
        _, mem = compile_only(programs[mode], (p0, system, x0m), n_dev)
        res[f"grad_{mode}_s_{tag}"] = t.median_s
        res[f"grad_ratio_{mode}_{tag}"] = t.median_s / t_cost.median_s
        res[f"grad_{mode}_peak_mem_gb_{tag}"] = (t.mem_bytes or 0) / 1e9
        res[f"grad_{mode}_peak_mem_gb_{tag_m}"] = (mem or 0) / 1e9
        res[f"compile_s_grad_{mode}"] = t.compile_s
        log(
            f"gradient ({mode} mode) f32 N={grad_n}: {t.median_s:.3f} s = "
            f"{res[f'grad_ratio_{mode}_{tag}']:.2f} x the cost ({t_cost.median_s:.3f} s), "
            f"compile {t.compile_s:.2f} s, peak memory N={grad_mem_n}: "
            f"{res[f'grad_{mode}_peak_mem_gb_{tag_m}']:.3f} GB"
        )
    faster = min(grad_modes, key=lambda m: res[f"grad_{m}_s_{tag}"])
    res["grad_modes"] = ",".join(grad_modes)
    res[f"grad_faster_mode_{tag}"] = faster
    res[f"grad_ratio_{tag}"] = res[f"grad_ratio_{faster}_{tag}"]
    res[f"grad_peak_mem_gb_{tag_m}"] = res[f"grad_{faster}_peak_mem_gb_{tag_m}"]
    res["compile_s_grad"] = res[f"compile_s_grad_{faster}"]
    if len(grads) == 2:
        g_rev, g_fwd = grads["reverse"], grads["forward"]
        scale = np.maximum(np.abs(g_fwd), 1e-12 * np.max(np.abs(g_fwd)))
        res[f"grad_modes_max_rel_diff_{tag}"] = float(np.max(np.abs(g_rev - g_fwd) / scale))
    for name, val in zip(GAIN_NAMES, grads[faster], strict=True):
        res[f"grad_dcost_dlog_{name}"] = float(val)

    rss = results.peak_rss_mb()
    res["peak_rss_gb"] = None if rss is None else rss / 1024.0
    return res


def format_table(res: dict) -> str:
    """Markdown table of the forward rows and the gradient summary."""
    lines = [
        f"devices: {res['devices']} ({res['platform']}), {res['n_steps']} RK4 steps of "
        f"{res['dt']} s",
        "",
        "| dtype | N | forward M vehicle-steps/s | wall s | compile s | peak mem GB |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for tag, name in (("f32", "float32"), ("f64", "float64")):
        for n in SIZES + tuple(
            sorted({int(k.rsplit("_n", 1)[1]) for k in res if k.startswith("forward_vsps")})
        ):
            key = f"forward_vsps_{tag}_n{n}"
            if key not in res or f"| {name} | {n} |" in "\n".join(lines):
                continue
            lines.append(
                f"| {name} | {n} | {res[key] / 1e6:.3f} | {res[f'forward_s_{tag}_n{n}']:.3f} | "
                f"{res[f'compile_s_forward_{tag}_n{n}']:.2f} | "
                f"{res[f'forward_peak_mem_gb_{tag}_n{n}']:.3f} |"
            )
    modes = [m for m in res.get("grad_modes", "").split(",") if m]
    tag = next((k[len("grad_ratio_") :] for k in res if k.startswith("grad_ratio_f32_")), None)
    mem_key = "grad_peak_mem_gb_"
    tag_m = next((k[len(mem_key) :] for k in res if k.startswith(mem_key + "f32_")), None)
    if modes and tag and tag_m:
        n_t, n_m = tag.split("_n")[1], tag_m.split("_n")[1]
        lines += [
            "",
            f"| gradient (float32, N={n_t}) | time / cost | time s | compile s | "
            f"peak mem GB (N={n_t}) | peak mem GB (N={n_m}) |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for mode in modes:
            lines.append(
                f"| {mode} | {res[f'grad_ratio_{mode}_{tag}']:.2f} | "
                f"{res[f'grad_{mode}_s_{tag}']:.3f} | {res[f'compile_s_grad_{mode}']:.2f} | "
                f"{res[f'grad_{mode}_peak_mem_gb_{tag}']:.3f} | "
                f"{res[f'grad_{mode}_peak_mem_gb_{tag_m}']:.3f} |"
            )
    if "numpy_baseline_vsps" in res:  # runs stored before the NumPy leg moved to benchmarks/
        lines += [
            "",
            f"NumPy reference (float64): {res['numpy_baseline_vsps'] / 1e6:.3f} M "
            f"vehicle-steps/s; {res['numpy_baseline_ratio_of']} = "
            f"{res['numpy_baseline_ratio']:.1f}x",
        ]
    return "\n".join(lines)


def save(res: dict, path) -> None:
    """Write a bench result as one flat JSON object with the run's metadata (its dtype is None: a
    run mixes float32 and float64, named in every key)."""
    results.write_json(path, {**res, "metadata": results.run_metadata(None, SEED, None)})
