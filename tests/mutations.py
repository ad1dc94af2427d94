"""The mutation check: does the suite notice a one-line change that alters results?

Each entry of :data:`MUTATIONS` replaces one exact line fragment of the source (it must occur once
in its file) by a wrong one, and names the tests that should fail under it. The check copies the
repository's tracked files to a temporary folder, runs each mutation's tests there (the copy's
packages first on ``PYTHONPATH``, so an installed copy of the project does not hide the change),
and restores the file before the next mutation. A mutation whose tests all pass *survives*; the
check lists the survivors and exits 1 if there are any. Before the mutations it runs the union of
their tests on the unchanged copy: a test that fails there would kill every mutation and prove
nothing, so the check stops (exit 2).

    python tests/mutations.py                 # every mutation (about 15 minutes on 2 cores)
    python tests/mutations.py --list          # the list, nothing run
    python tests/mutations.py --only lam_in_tanh filter_k_filt
    python tests/mutations.py --json out.json # the results as JSON too

What each mutation changes and why it matters: docs/development.md#the-mutation-check.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]


class Mutation(NamedTuple):
    """One one-line mutation: in ``path`` (relative to the repository), ``old`` (an exact
    fragment that occurs once) becomes ``new``; ``tests`` are pytest node ids or files that must
    fail under it; ``why``: what the change breaks, in a few words."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    why: str


M = Mutation
STAGES = "tests/test_stages.py"
MUTATIONS: tuple[Mutation, ...] = (
    # ---- controller (paper eqs. (13)-(15)) ------------------------------------------------------
    M(
        "filter_k_filt",
        "auvjax/controller.py",
        "return zf + columns(ctrl.gains.k_filt, eta) * pose_error(ctrl, eta)",
        "return zf + pose_error(ctrl, eta)",
        (f"{STAGES}::test_controller_and_lyapunov_match_reference",),
        "K_filt dropped from the filter's output eps = zf + K eb",
    ),
    M(
        "lam_in_tanh",
        "auvjax/controller.py",
        "return u_r, k_d * jnp.tanh(lam * eb) + k_v * jnp.tanh(delta * eps)",
        "return u_r, k_d * jnp.tanh(eb) + k_v * jnp.tanh(delta * eps)",
        (f"{STAGES}::test_controller_and_lyapunov_match_reference",),
        "Lambda dropped from K_d tanh(Lambda eb)",
    ),
    M(
        "delta_in_tanh",
        "auvjax/controller.py",
        "return u_r, k_d * jnp.tanh(lam * eb) + k_v * jnp.tanh(delta * eps)",
        "return u_r, k_d * jnp.tanh(lam * eb) + k_v * jnp.tanh(eps)",
        (f"{STAGES}::test_controller_and_lyapunov_match_reference",),
        "Delta dropped from K_v tanh(Delta eps)",
    ),
    M(
        "k_v_for_k_d",
        "auvjax/controller.py",
        "return u_r, k_d * jnp.tanh(lam * eb) + k_v * jnp.tanh(delta * eps)",
        "return u_r, k_v * jnp.tanh(lam * eb) + k_v * jnp.tanh(delta * eps)",
        (f"{STAGES}::test_controller_and_lyapunov_match_reference",),
        "K_v where K_d belongs",
    ),
    M(
        "filter_alpha",
        "auvjax/controller.py",
        "return -g.alpha * columns(g.k_filt, eps) * eps",
        "return -columns(g.k_filt, eps) * eps",
        (f"{STAGES}::test_controller_and_lyapunov_match_reference",),
        "alpha dropped from the filter's rate zf' = -alpha K eps",
    ),
    # ---- regions (eqs. (6)-(11)) ----------------------------------------------------------------
    M(
        "region_gain",
        "auvjax/regions.py",
        "total = total + r.k * jnp.maximum(0.0, r.f(p)) * r.grad_f(p)",
        "total = total + jnp.maximum(0.0, r.f(p)) * r.grad_f(p)",
        (f"{STAGES}::test_region_force_is_gradient_of_potential",),
        "the region gain k dropped from the region force",
    ),
    # ---- Lyapunov function (eqs. (16), (19)) ----------------------------------------------------
    M(
        "v_filter_gain",
        "auvjax/lyapunov.py",
        "filt_gain = k_v / (columns(ctrl.gains.k_filt, eps) * delta)",
        "filt_gain = k_v / delta",
        (f"{STAGES}::test_controller_and_lyapunov_match_reference",),
        "K_filt dropped from V's filter term",
    ),
    M(
        "v_rate_alpha",
        "auvjax/lyapunov.py",
        "return -drag - g.alpha * filt",
        "return -drag - filt",
        ("tests/test_lyapunov.py::test_rate_formula_matches_time_derivative",),
        "alpha dropped from V' (eq. (19))",
    ),
    # ---- dynamics (eqs. (1)-(5)) ----------------------------------------------------------------
    M(
        "coriolis_sign",
        "auvjax/dynamics.py",
        "-av[0] - bw[0], -av[1] - bw[1]",
        "-av[0] + bw[0], -av[1] - bw[1]",
        (f"{STAGES}::test_stage_matches_reference",),
        "one sign of C(nu) nu",
    ),
    M(
        "quadratic_damping",
        "auvjax/dynamics.py",
        "return (columns(vehicle.d_lin, nu) + columns(vehicle.d_quad, nu) * jnp.abs(nu)) * nu",
        "return columns(vehicle.d_lin, nu) * nu",
        (f"{STAGES}::test_stage_matches_reference",),
        "the quadratic drag dropped",
    ),
    M(
        "weight_minus_buoyancy",
        "auvjax/dynamics.py",
        "wb = w - b",
        "wb = b - w",
        (f"{STAGES}::test_stage_matches_reference",),
        "W - B turned round in g(eta)",
    ),
    M(
        "relative_velocity",
        "auvjax/dynamics.py",
        "nu_r = nu if nu_c is None else nu - nu_c",
        "nu_r = nu",
        ("tests/test_currents.py::test_constant_current_steady_state_matches_hand_calculation",),
        "the current ignored: drag and added-mass Coriolis of the absolute velocity",
    ),
    # ---- kinematics (eq. (2)) -------------------------------------------------------------------
    M(
        "transfer_sign",
        "auvjax/kinematics.py",
        "(zero, cf, -sf),",
        "(zero, cf, sf),",
        (f"{STAGES}::test_stage_matches_reference",),
        "one sign of T(phi, theta)",
    ),
    # ---- integrators ----------------------------------------------------------------------------
    M(
        "rk4_weights",
        "auvjax/integrators.py",
        "_RK4_TABLE = ((0.0, 0.5, 0.5, 1.0), (1.0, 2.0, 2.0, 1.0))",
        "_RK4_TABLE = ((0.0, 0.5, 0.5, 1.0), (1.0, 1.0, 3.0, 1.0))",
        ("tests/test_closed_loop.py::test_rk4_order_on_smooth_closed_loop",),
        "RK4's weights (still consistent, no longer fourth order)",
    ),
    M(
        "rk4_unrolled_weights",
        "auvjax/integrators.py",
        "(dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)",
        "(dt / 6.0) * (a + 2.0 * b + c + 2.0 * d)",
        ("tests/test_gradient_form.py::test_gradient_form_equals_the_plain_rollout",),
        "the gradient form's RK4 weights",
    ),
    M(
        "euler_step",
        "auvjax/integrators.py",
        "x_next = _axpy(dt, k1, x)",
        "x_next = _axpy(0.5 * dt, k1, x)",
        ("tests/test_closed_loop.py::test_euler_order_on_smooth_closed_loop",),
        "explicit Euler's step halved",
    ),
    # ---- rollouts -------------------------------------------------------------------------------
    M(
        "divergence_not_frozen",
        "auvjax/rollouts.py",
        "keep = bad | div",
        "keep = div",
        ("tests/test_divergence.py::test_diverged_member_frozen_at_its_last_good_state",),
        "a member's first bad state is kept instead of its last good one",
    ),
    # ---- actuators and sensing ------------------------------------------------------------------
    M(
        "thrust_lag",
        "auvjax/actuators.py",
        "(f_cmd - thrust) / columns(thr.t_lag, thrust)",
        "(f_cmd - thrust) * columns(thr.t_lag, thrust)",
        ("tests/test_actuators.py::test_thruster_lag_first_order",),
        "the thrusters' lag multiplies by its time constant instead of dividing",
    ),
    M(
        "tanh_saturation",
        "auvjax/actuators.py",
        "return tau_max * jnp.tanh(tau / tau_max)",
        "return jnp.tanh(tau)",
        ("tests/test_actuators.py::test_saturation_bounds_and_slope",),
        "the smooth saturation loses its limit",
    ),
    M(
        "sensor_hold",
        "auvjax/sensing.py",
        "jax.lax.cond((k % sensor.period) == 0, new_sample,",
        "jax.lax.cond((k % sensor.period) >= 0, new_sample,",
        ("tests/test_sensing.py::test_zero_order_hold",),
        "a sensor slower than the step samples every step (no zero-order hold)",
    ),
    # ---- statistics, monitors and verification --------------------------------------------------
    M(
        "settle_reset",
        "auvjax/analysis/monitors.py",
        "return jnp.where(inside, jnp.minimum(t_in, t), jnp.inf)",
        "return jnp.where(inside, jnp.minimum(t_in, t), t_in)",
        ("tests/test_montecarlo.py",),
        "the settling time does not reset when the vehicle leaves the ball",
    ),
    M(
        "success_ignores_divergence",
        "auvjax/analysis/statistics.py",
        "success = settled | in_set",
        "success = settled | in_set | ~ok",
        ("tests/test_montecarlo.py",),
        "a diverged member counts as a success",
    ),
    M(
        "verification_v_rise",
        "auvjax/analysis/verification.py",
        'v_rise = (np.asarray(res["v_increase_count"]) > 0) & theorem_applies',
        'v_rise = (np.asarray(res["v_increase_count"]) > 1) & theorem_applies',
        ("tests/test_adaptive.py::test_flag_criteria",),
        "a single rise of V no longer flags a member for re-running",
    ),
    # ---- identification ------------------------------------------------------------------------
    M(
        "identify_log_box",
        "tuning/identify/model.py",
        "logv = safe_lo * jnp.exp(z * jnp.log(safe_hi / safe_lo))",
        "logv = safe_lo * jnp.exp(jnp.log(safe_hi / safe_lo))",
        ("tests/test_identify.py::test_values_and_unconstrained_invert_each_other",),
        "a log-scaled parameter stuck at its upper bound",
    ),
    M(
        "differentiator_window",
        "tuning/identify/equation_error.py",
        "out[:, k] = w @ y[a : a + 2 * half + 1]",
        "out[:, k] = w @ y[a + 1 : a + 2 * half + 2]",
        ("tests/test_identify.py::test_differentiate_is_exact_on_cubics",),
        "the logs' differentiator reads a window one sample late",
    ),
    # ---- tuning: optimisers, baselines, robust members, resume ---------------------------------
    M(
        "lm_accepts_uphill",
        "tuning/methods/solvers.py",
        "accept = fresh or (ok and cost < state.cost)",
        "accept = fresh or ok",
        (
            "tests/test_tuning_solvers.py::"
            "test_lm_solves_a_least_squares_problem_in_its_box_and_rejects_bad_steps",
        ),
        "Levenberg-Marquardt accepts a step that raised the cost",
    ),
    M(
        "adam_ascends",
        "tuning/methods/solvers.py",
        "updates, opt_state = opt.update(lin.grad, opt_state, x)",
        "updates, opt_state = opt.update(-lin.grad, opt_state, x)",
        ("tests/test_tuning.py::test_same_seed_same_gains_and_other_seed_differs",),
        "Adam climbs the cost",
    ),
    M(
        "cmaes_maximises",
        "tuning/methods/search.py",
        "fs = jnp.mean(jnp.concatenate(costs).reshape(m.lam, m.batch), axis=1)",
        "fs = -jnp.mean(jnp.concatenate(costs).reshape(m.lam, m.batch), axis=1)",
        (
            "tests/test_survivors.py::test_each_baseline_lowers_its_best_heldout_cost_below_the_start",
        ),
        "CMA-ES told the negated fitness, so it maximises",
    ),
    M(
        "random_keeps_worst",
        "tuning/methods/search.py",
        "return xs[int(np.argmin(fs))], {",
        "return xs[int(np.argmax(fs))], {",
        (
            "tests/test_survivors.py::test_each_baseline_lowers_its_best_heldout_cost_below_the_start",
        ),
        "random search keeps the worst candidate",
    ),
    M(
        "robust_ignores_plants",
        "tuning/members.py",
        "            sys = dataclasses.replace(sys, plant=plant)\n        return cost_mod.member(",
        "            pass\n        return cost_mod.member(",
        ("tests/test_survivors.py::test_robust_costs_follow_the_members_plants",),
        "robust tuning rolls out the nominal plant for every member",
    ),
    M(
        "best_needs_no_gain",
        "tuning/loop.py",
        'record.update(best_score=score, best_iteration=record["iteration"], bad_evals=0)',
        'record.update(best_iteration=record["iteration"], bad_evals=0)',
        ("tests/test_survivors.py::test_a_resumed_run_returns_the_best_point_not_the_last",),
        "the best score is never updated, so every later point counts as the best",
    ),
    M(
        "resume_saves_last_as_best",
        "tuning/loop.py",
        "snapshot = checkpoint.frozen(state, best)",
        "snapshot = checkpoint.frozen(state, method.point(state))",
        ("tests/test_survivors.py::test_a_resumed_run_returns_the_best_point_not_the_last",),
        "the checkpoint keeps the last point as the best, so a resumed run returns it",
    ),
    M(
        "resume_commits_state",
        "tuning/checkpoint.py",
        "t.sharding if committed else None",
        "t.sharding if isinstance(t, jax.Array) else None",
        (
            "tests/test_resume.py::test_every_method_resumes_after_sigkill_to_the_uninterrupted"
            "_results[minmax]",
        ),
        "a resumed run's state comes back committed to a device, and its programs compile again",
    ),
    M(
        "result_best_is_last",
        "tuning/loop.py",
        "    return Result(\n        best,\n        method.point(state),",
        "    return Result(\n        method.point(state),\n        best,",
        ("tests/test_survivors.py::test_a_resumed_run_returns_the_best_point_not_the_last",),
        "a run returns its last point as the best",
    ),
    M(
        "resimulated_settle",
        "tuning/worst.py",
        "settle=2.0 / t_final**2 * np.sum(w * t * h),",
        "settle=1.0 / t_final**2 * np.sum(w * t * h),",
        ("tests/test_worst.py::test_worst_json",),
        "worst.json's re-simulated settling objective at half its weight",
    ),
    M(
        "sus_random_walk",
        "auvjax/analysis/rare.py",
        "prop = rho * cur_x + spread * rng.standard_normal(cur_x.shape)",
        "prop = cur_x + spread * rng.standard_normal(cur_x.shape)",
        ("tests/test_rare.py::test_linear_limit_state_estimate_spread_and_coverage",),
        "subset simulation's chains take a random walk that does not keep N(0, I)",
    ),
    M(
        "sus_chains_independent",
        "auvjax/analysis/rare.py",
        "gamma += 2.0 * (1.0 - k / n_s) * r / var",
        "gamma += 0.0 * (1.0 - k / n_s) * r / var",
        ("tests/test_rare.py::test_linear_limit_state_estimate_spread_and_coverage",),
        "the c.o.v. of subset simulation ignores the chains' correlation",
    ),
    M(
        "normal_distance_skewed",
        "tuning/worst.py",
        "r = lo_r + (hi_r - lo_r) * u[:, 3:4]",
        "r = lo_r + (hi_r - lo_r) * u[:, 3:4] ** 1.2",
        ("tests/test_rare.py::test_normals_map_to_the_sets_own_distribution",),
        "the failure probability's measure draws distances unlike the set's own draws",
    ),
    M(
        "host_devices_see_own_flags",
        "auvjax/sharding.py",
        'for w in os.environ.get("XLA_FLAGS", "").split() if w not in _ADDED)',
        'for w in os.environ.get("XLA_FLAGS", "").split())',
        (
            "tests/test_sharding.py::test_configure_host_devices",
            "tests/test_sharding.py::test_a_flag_added_at_import_is_not_the_users",
        ),
        "the vector width asked for at import reads as the user's XLA_FLAGS: one host device",
    ),
    M(
        "processes_every_chunk_everywhere",
        "auvjax/processes.py",
        "return chunk % self.count == self.index",
        "return True",
        ("tests/test_processes.py::test_two_processes_give_the_one_process_files",),
        "every process of a group runs every chunk, not its share",
    ),
    M(
        "cache_not_configured",
        "auvjax/cli/cache.py",
        '    jax.config.update("jax_compilation_cache_dir", str(folder))',
        "    pass",
        ("tests/test_cache.py::test_a_second_process_compiles_nothing_new",),
        "the console command keeps no compiled program between runs",
    ),
    M(
        "worst_descends",
        "tuning/methods/worst.py",
        "upd, state = opt.update(-jnp.where(jnp.isfinite(g), g, 0.0), state, u)",
        "upd, state = opt.update(jnp.where(jnp.isfinite(g), g, 0.0), state, u)",
        ("tests/test_survivors.py::test_the_gradient_worst_case_search_climbs",),
        "the worst-case search descends instead of ascending",
    ),
    M(
        "basin_crossing_reversed",
        "auvjax/analysis/rays.py",
        "return [(a, b) for (a, ya), (b, yb) in pairs if ya and not yb and a < b]",
        "return [(a, b) for (a, ya), (b, yb) in pairs if yb and not ya and a < b]",
        ("tests/test_basin.py",),
        "the basin's re-search brackets a failing start below a settling one",
    ),
    M(
        "disturbance_wrench_dropped",
        "auvjax/closed_loop.py",
        "force = tau + columns(w_d, tau)",
        "force = tau",
        ("tests/test_disturbances.py::test_disturbed_derivative_matches_numpy",),
        "a disturbance's body force and moment never reach the vehicle",
    ),
    # ---- gain schedules (docs/schedules.md) -----------------------------------------------------
    M(
        "schedule_axes_swapped",
        "auvjax/schedules.py",
        "return jnp.stack([out[0]] * 3 + [out[1]] * 3)",
        "return jnp.stack([out[1]] * 3 + [out[0]] * 3)",
        ("tests/test_schedules.py::test_scheduled_controller_and_v_match_reference",),
        "the position gains scheduled on the attitude error and the reverse",
    ),
    M(
        "schedule_v_check_without_allowance",
        "auvjax/analysis/monitors.py",
        "rise = rise - jnp.sum(0.5 * (d0 + d1) * (g1 - g0))",
        "rise = rise",
        ("tests/test_schedules.py::test_v_check_allows_the_schedules_term_and_nothing_more",),
        "the V check of a scheduled run ignores what the gains' change allows",
    ),
    M(
        "schedule_lam_partial",
        "auvjax/lyapunov.py",
        "d_lam = k_d / (lam * lam) * (x * jnp.tanh(x) - lx)",
        "d_lam = k_d / (lam * lam) * (x * jnp.tanh(x))",
        ("tests/test_schedules.py::test_schedule_partials_match_finite_differences",),
        "dV/dLambda of the V check's allowance wrong",
    ),
    M(
        "adam_decay_ignored",
        "tuning/methods/solvers.py",
        "if decay_to >= 1.0",
        "if True",
        (
            "tests/test_tuning_solvers.py::test_adam_decays_its_step_by_a_cosine_to_the_fraction_asked",
        ),
        "tuning.adam.decay_to has no effect: the schedules' Adam keeps its first step size",
    ),
    M(
        "schedule_members_axes",
        "tuning/params.py",
        "given[n] = v if members is None else jnp.moveaxis(v, 0, -1)",
        "given[n] = v if members is None else jnp.moveaxis(v, 0, -1)[:, :, ::-1]",
        ("tests/test_schedules.py::test_members_schedules_equal_one_member_at_a_time",),
        "each tuning member runs another member's schedule",
    ),
    # ---- traced programs kept between runs (auvjax.io.traced) -----------------------------------
    M(
        "traced_key_without_identity",
        "auvjax/io/traced.py",
        "return (self._name, digest(self._identity), code, repr(self._jit_kwargs))",
        "return (self._name, code, repr(self._jit_kwargs))",
        (
            "tests/test_traced.py::test_a_second_build_reads_the_program_back_and_any_change_builds_anew",
        ),
        "a program stored for one closed-over value is read back for another",
    ),
    M(
        "traced_program_without_system",
        "tuning/problem.py",
        "key = (problem.system, problem.space, problem.cs, identity)",
        "key = (problem.space, problem.cs, identity)",
        ("tests/test_traced.py::test_a_tuning_run_reads_its_programs_back_with_the_same_results",),
        "a tuning run reads back the linearisation of another plant",
    ),
)


def check_list(mutations=MUTATIONS, root: Path = ROOT) -> None:
    """Each mutation's fragment occurs exactly once in its file and its tests exist; names are
    unique. ValueError naming the first mutation that does not hold."""
    names = [m.name for m in mutations]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"mutations: names repeated: {dup}")
    for m in mutations:
        text = (root / m.path).read_text()
        count = text.count(m.old)
        if count != 1:
            raise ValueError(f"{m.name}: the fragment occurs {count} times in {m.path}, not once")
        if m.old == m.new:
            raise ValueError(f"{m.name}: the mutation changes nothing")
        for t in m.tests:
            file, _, func = t.partition("::")
            if not (root / file).is_file():
                raise ValueError(f"{m.name}: no test file {file}")
            if func and f"def {func.split('[')[0]}(" not in (root / file).read_text():
                raise ValueError(f"{m.name}: no test {func} in {file}")


def copy_repo(dest: Path) -> None:
    """The repository's tracked files (git ls-files), as they are in the working tree."""
    files = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    for f in filter(None, files):
        src = ROOT / os.fsdecode(f)
        if src.is_file():
            (dest / os.fsdecode(f)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / os.fsdecode(f))


def run_tests(copy: Path, tests, timeout: float) -> tuple[int, float, str]:
    """(pytest's exit code, seconds, output's tail) of ``tests`` in ``copy``, stopping at the
    first failure (124 on timeout)."""
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(copy), os.environ.get("PYTHONPATH", "")])
    )
    env.setdefault("MPLBACKEND", "Agg")
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider", *tests]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return 124, time.perf_counter() - t0, "timed out"
    return proc.returncode, time.perf_counter() - t0, (proc.stdout + proc.stderr)[-2000:]


def run(mutations, timeout: float = 900.0, baseline: bool = True, log=print) -> list[dict] | None:
    """Each mutation's verdict ("killed", "SURVIVED" or "error (exit N)") and seconds, as dicts;
    None when the unchanged copy already fails the baseline run of the mutations' tests."""
    check_list(mutations)
    results = []
    with tempfile.TemporaryDirectory(prefix="auvjax-mutations-") as tmp:
        copy = Path(tmp)
        copy_repo(copy)
        if baseline:
            union = list(dict.fromkeys(t for m in mutations for t in m.tests))
            rc, secs, tail = run_tests(copy, union, timeout * len(mutations))
            log(f"baseline: the tests without mutation, exit {rc}, {secs:.0f} s")
            if rc != 0:
                log(tail)
                log("the unchanged code fails these tests: no mutation would prove anything")
                return None
        for m in mutations:
            target = copy / m.path
            original = target.read_text()
            target.write_text(original.replace(m.old, m.new, 1))
            try:
                rc, secs, tail = run_tests(copy, m.tests, timeout)
            finally:
                target.write_text(original)
            verdict = {0: "SURVIVED", 1: "killed"}.get(rc, f"error (exit {rc})")
            log(f"{m.name:28s} {verdict:16s} {secs:6.0f} s  {m.why}")
            if rc not in (0, 1):
                log(tail)
            results.append(dict(name=m.name, path=m.path, verdict=verdict, seconds=round(secs, 1)))
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="print the mutations and stop")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run these mutations only")
    ap.add_argument("--json", type=Path, metavar="FILE", help="also write the results here")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per mutation's tests")
    ap.add_argument(
        "--no-baseline", action="store_true", help="skip the run of the tests without mutation"
    )
    args = ap.parse_args(argv)
    chosen = list(MUTATIONS)
    if args.only:
        unknown = sorted(set(args.only) - {m.name for m in MUTATIONS})
        if unknown:
            ap.error(f"--only: no mutation named {', '.join(unknown)}")
        chosen = [m for m in MUTATIONS if m.name in args.only]
    if args.list:
        check_list(chosen)
        for m in chosen:
            print(f"{m.name:28s} {m.path}: {m.why}")
        return 0
    results = run(chosen, args.timeout, not args.no_baseline, lambda s: print(s, flush=True))
    if results is None:
        return 2
    survivors = [r["name"] for r in results if r["verdict"] != "killed"]
    print(f"{len(results) - len(survivors)} of {len(results)} killed", end="")
    print(f"; not killed: {', '.join(survivors)}" if survivors else "")
    if args.json:
        args.json.write_text(json.dumps(dict(results=results, survivors=survivors), indent=1))
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
