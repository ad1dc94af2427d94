"""Closed-loop right-hand side x' = f(x, params): plant (kinematics + dynamics) and controller.

The state is ``State(eta, nu, zf)``; the static model is ``System(plant, ctrl, model)``, where
``model`` is the vehicle the controller compensates gravity for (the plant unless a study of model
mismatch says otherwise). Integration lives in ``integrators``; this module never steps in time.

Optional realistic conditions, all off (None) by default, in which case the code path is exactly
the ideal one of the paper: ``System.actuator`` (saturation, thrusters, lag; ``actuators``),
``System.sensor`` (noisy, slow pose measurement; ``sensing``), ``System.current`` (ocean
current; ``currents``) and ``System.disturbance`` (a current profile and a body wrench over
time, unknown to the controller; ``disturbances``). Their state rides along in ``State``:
``thrust`` (continuous, integrated with the rest: the thruster lag) and ``held`` (discrete,
updated by the rollout between steps and constant within one: the held measurement, the current
and the member's PRNG key); the disturbance is a function of the time :func:`rhs` is given.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import actuators, compensation, controller, currents, disturbances, dynamics, kinematics
from auvjax.actuators import Actuator
from auvjax.controller import Controller
from auvjax.currents import Current
from auvjax.disturbances import Disturbance
from auvjax.layout import block, columns, fence
from auvjax.sensing import Sensor
from auvjax.vehicle import Vehicle


class Held(NamedTuple):
    """Discrete state, constant within an integration step (updated by the rollout).

    eta: (6,) held measured pose.  nu: (6,) held measured velocity (velocity sensor or finite
    differences).  current: (3,) NED current velocity, m/s, or None.  key: (2,) uint32 raw PRNG key
    of this Monte-Carlo member (sensor noise, Gauss-Markov current). In a batch-last rollout
    every leaf has the batch axes last (key (2, N)), like the rest of the state.
    """

    eta: jax.Array
    nu: jax.Array
    current: jax.Array | None
    key: jax.Array


class State(NamedTuple):
    """Closed-loop state of one vehicle.

    eta (6,) NED pose, m, rad; nu (6,) body velocity, m/s, rad/s; zf (6,) filter state.
    thrust: (n,) thrusts of a lagged thruster set, N, or None.  held: :class:`Held` or None (only
    with a sensor or a current). quat: (4,) unit quaternion [w, x, y, z] body to NED in
    quaternion attitude, else None; the angles of ``eta`` are then derived from it after every
    step (:func:`project`). comp: the compensation state of ``System.ctrl.comp``
    (``auvjax.compensation``: chi (4,) "adaptive", iota (6,) "integral"), else None.
    ``State(eta, nu, zf)`` is the ideal closed loop. A batch has the batch axes last on every
    leaf (eta (6, N), thrust (n, N)).
    """

    eta: jax.Array
    nu: jax.Array
    zf: jax.Array
    thrust: jax.Array | None = None
    held: Held | None = None
    quat: jax.Array | None = None
    comp: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class System:
    """Everything static about one closed loop: the plant, the controller and its model, and
    the optional actuator, sensor and current (None = ideal, as in the paper).

    plant: the simulated :class:`Vehicle`.  model: the vehicle the controller believes in (its
    g(eta) is compensated; differs from the plant under model mismatch).  attitude (static):
    "euler" (the plant integrates the Euler angles, the paper's model) or "quaternion"
    (the plant integrates a unit quaternion; the controller reads the Euler angles derived
    from it), see ``kinematics.ATTITUDES``.  disturbance: a :class:`Disturbance` over time
    (None: none), evaluated at the time :func:`rhs` is given.
    """

    plant: Vehicle
    ctrl: Controller
    model: Vehicle
    actuator: Actuator | None = None
    sensor: Sensor | None = None
    current: Current | None = None
    attitude: str = dataclasses.field(default="euler", metadata=dict(static=True))
    disturbance: Disturbance | None = None


def make_system(
    plant: Vehicle,
    ctrl: Controller,
    model: Vehicle | None = None,
    *,
    actuator: Actuator | None = None,
    sensor: Sensor | None = None,
    current: Current | None = None,
    attitude: kinematics.Attitude = "euler",
    disturbance: Disturbance | None = None,
) -> System:
    """Closed loop of ``plant`` under ``ctrl``; ``model`` defaults to the plant (exact g(eta));
    ``attitude``, ``disturbance``: see :class:`System`."""
    if attitude not in kinematics.ATTITUDES:
        raise ValueError(
            f"attitude: unknown value {attitude!r} (expected one of {kinematics.ATTITUDES})"
        )
    return System(
        plant,
        ctrl,
        plant if model is None else model,
        actuator,
        sensor,
        current,
        attitude,
        disturbance,
    )


def with_attitude(system: System, attitude: kinematics.Attitude) -> System:
    """``system`` with another attitude representation (see :class:`System`)."""
    if attitude not in kinematics.ATTITUDES:
        raise ValueError(
            f"attitude: unknown value {attitude!r} (expected one of {kinematics.ATTITUDES})"
        )
    return dataclasses.replace(system, attitude=attitude)


def project(system: System, x: State) -> State:
    """``x`` after an integration step: in quaternion attitude the quaternion renormalised to
    unit length and the Euler angles of ``eta`` recomputed from it; otherwise ``x`` itself."""
    if system.attitude != "quaternion":
        return x
    q = kinematics.normalize_quat(x.quat)
    angles = kinematics.euler_from_rotation(kinematics.quat_rotation(q))
    return x._replace(eta=jnp.concatenate([block(x.eta, 0, 3), angles]), quat=q)


def needs_held(system: System) -> bool:
    """True when the closed loop carries discrete state (a sensor or a current)."""
    return system.sensor is not None or system.current is not None


def is_ideal(system: System) -> bool:
    """True for the paper's closed loop: no actuator, sensor, current or disturbance."""
    return system.actuator is None and not needs_held(system) and system.disturbance is None


def initial_state(
    system: System, eta0: jax.Array, nu0: jax.Array | None = None, key: jax.Array | None = None
) -> State:
    """State at rest (or with nu0) and eps(0) = 0.

    With a sensor or a current the state also holds the measurement (initially the true state),
    the current (its mean) and ``key``, this member's raw PRNG key (2,) uint32. By default the key
    is derived from the bits of ``eta0``, so the members of a batch of distinct poses draw
    independent noise without being told; pass ``key`` (or use :func:`with_keys` with
    ``sensing.member_keys``) to choose the draws, e.g. to give two laws the same noise.
    Lagged thrusters start at rest.

    Concrete inputs are validated (finite, |theta| below the Euler singularity); traced inputs
    (inside jit/vmap) are not, and are caught by the rollout's divergence flag instead.
    """
    if not isinstance(eta0, jax.core.Tracer):
        eta0 = kinematics.check_pose(eta0, field="eta0")
    if nu0 is not None and not isinstance(nu0, jax.core.Tracer):
        nu0 = np.asarray(nu0, dtype=np.float64)
        if nu0.shape != (6,) or not np.all(np.isfinite(nu0)):
            raise ValueError(f"nu0: expected 6 finite values, got {nu0.tolist()}")
    eta0 = jnp.asarray(eta0, system.ctrl.eta_d.dtype)
    nu0 = jnp.zeros_like(eta0) if nu0 is None else jnp.asarray(nu0, eta0.dtype)
    zf0 = controller.init(system.ctrl, eta0)
    comp0 = compensation.init(system.ctrl.comp, system.model, system.ctrl.eta_d, eta0)
    thrust0 = actuators.initial_thrust(system.actuator, eta0.dtype)
    quat0 = None
    if system.attitude == "quaternion":
        quat0 = kinematics.quat_from_euler(block(eta0, 3, 6))
    if not needs_held(system):
        return State(eta0, nu0, zf0, thrust0, quat=quat0, comp=comp0)
    key = _pose_key(eta0) if key is None else jnp.asarray(key, jnp.uint32)
    cur = None if system.current is None else system.current.mean
    return State(eta0, nu0, zf0, thrust0, Held(eta0, nu0, cur, key), quat0, comp0)


def _pose_key(eta0: jax.Array) -> jax.Array:
    """A raw PRNG key (2,) that depends on every bit of eta0 (traceable)."""
    key = jax.random.PRNGKey(0)
    for word in jax.lax.bitcast_convert_type(eta0, jnp.uint32).reshape(-1):
        key = jax.random.fold_in(key, word)
    return key


def with_keys(x: State, keys: jax.Array) -> State:
    """A batch of states (N, ...) with member i's PRNG key set to keys[i] (keys: (N, 2))."""
    if x.held is None:
        raise ValueError("key: this closed loop has no sensor or current, so it draws no noise")
    return x._replace(held=x.held._replace(key=jnp.asarray(keys, jnp.uint32)))


def _net_force(system: System, x: State, tau, terms, tr, token, t) -> jax.Array:
    """The net force of :func:`rhs` on the plant: the actuator's ``tau``, the disturbance's
    wrench at ``t`` and the current (the held one plus the disturbance's) through the relative
    velocity and the rotation of the body frame."""
    force, v_c = tau, None if system.current is None else x.held.current
    if system.disturbance is not None:
        v_d, w_d = disturbances.evaluate(system.disturbance, t)
        force = tau + columns(w_d, tau)
        v_c = columns(v_d, tau) if v_c is None else v_c + columns(v_d, v_c)
    if v_c is None:
        return dynamics.net_force(system.plant, x.eta, x.nu, force, terms=terms, tr=tr, token=token)
    nu_c = currents.body_velocity(x.eta, v_c, tr)
    force = force + currents.rotation_force(system.plant.m_a, x.nu, nu_c)
    return dynamics.net_force(
        system.plant, x.eta, x.nu, force, nu_c=nu_c, terms=terms, tr=tr, token=token
    )


def rhs(
    system: System,
    x: State,
    terms: dynamics.InertiaTerms | None = None,
    token=None,
    t: jax.Array | None = None,
) -> tuple[State, jax.Array]:
    """(x', tau): the closed loop's time derivative and the force (6,) acting at x.

    The controller reads the held measurement when there is a sensor (else the true state); the
    force is what the actuator delivers (the command itself when there is no actuator). The
    derivative has ``held=None``: discrete state is not integrated.

    Every closed loop also takes a batch of states (6, N) (component axis first, see
    ``layout``; ``thrust`` (n, N), ``held`` likewise). ``token`` (a runtime scalar that is not
    batched under ``vmap``; the rollout passes the step's time) has the shared intermediates
    (attitude sines and cosines, feedback and control forces, net force, the derivative)
    computed once per evaluation on CPU (:func:`auvjax.layout.fence`); None leaves the fusion
    to XLA.

    ``t`` () s: the time the disturbance is evaluated at (``System.disturbance``; the rollout
    passes the step's start, a zero-order hold); its wrench adds to the force on the body, its
    current to the current, and the returned ``tau`` stays the actuator's force.
    """
    if needs_held(system) and x.held is None:
        raise ValueError("state: this closed loop needs State.held (use initial_state)")
    if system.disturbance is not None and t is None:
        raise ValueError("t: this closed loop has a disturbance over time, which needs the time")
    terms = dynamics.inertia_terms(system.plant) if terms is None else terms
    quaternion = system.attitude == "quaternion"
    if quaternion:
        # the pose the controller and the figures read: position and the quaternion's Euler
        # angles (the angles stored in x.eta are those of the step's start only)
        angles, tr = kinematics.quat_trig(x.quat, token)
        x = x._replace(eta=jnp.concatenate([block(x.eta, 0, 3), angles]))
    else:
        tr = kinematics.trig(x.eta, token)
    if system.sensor is None:
        eta_m, nu_m, tr_m = x.eta, x.nu, tr
    else:
        eta_m, nu_m = x.held.eta, x.held.nu
        tr_m = kinematics.trig(eta_m, token)
    tau_cmd, _ = controller.update(
        system.ctrl, system.model, eta_m, x.zf, nu=nu_m, tr=tr_m, token=token, xc=x.comp
    )
    tau, thrust_dot = actuators.apply(system.actuator, tau_cmd, x.thrust)
    net = _net_force(system, x, tau, terms, tr, token, t)

    # every fence above stands alone (none inside another's function): nested conditionals
    # multiplied the work of tracing and differentiating the program
    def derivative():
        if quaternion:
            # the attitude moves through the quaternion; eta's angle rows are recomputed from
            # it after the step (project), so their rate here is zero
            v = kinematics.rotation_apply(tr, block(x.nu, 0, 3))
            eta_rate = jnp.concatenate([v, jnp.zeros_like(v)])
            quat_rate = kinematics.quat_rate(x.quat, block(x.nu, 3, 6))
        else:
            eta_rate, quat_rate = kinematics.eta_dot(x.eta, x.nu, tr), None
        return State(
            eta_rate,
            dynamics.acceleration(terms, net),
            controller.filter_rate(system.ctrl, eta_m, x.zf),
            thrust_dot,
            quat=quat_rate,
            comp=controller.compensation_rate(system.ctrl, system.model, eta_m, x.comp, tr_m),
        )

    return fence(derivative, token), tau
