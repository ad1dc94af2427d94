"""auvjax: a differentiable JAX simulator of autonomous underwater vehicles.

The curated API: a vehicle (:func:`odin`, :func:`preset`, :func:`make_vehicle`), a controller
(:func:`paper_controller`, :func:`make_controller`, :func:`make_gains`), the closed loop
(:func:`make_system`, :func:`initial_state`), and its rollouts (:func:`rollout` for one vehicle,
:func:`rollout_batch` for many), integrated as a :class:`Sim` says; start poses
(:mod:`auvjax.sampling`). The core modules, one per stage of the model, are importable as
``auvjax.<stage>``: ``vehicle``, ``kinematics``, ``dynamics``, ``regions``, ``controller``,
``lyapunov``, ``actuators``, ``sensing``, ``currents``, ``mismatch``, ``closed_loop``,
``integrators``, ``rollouts``, ``batch``, ``sampling``, ``sharding``. Above them sit
``analysis``, ``config``, ``io``, ``experiments`` and ``cli``, which import this core and never
the reverse.
"""

from importlib import metadata as _metadata

from auvjax import (
    actuators as actuators,
    batch as batch,
    closed_loop as closed_loop,
    controller as controller,
    currents as currents,
    dynamics as dynamics,
    integrators as integrators,
    kinematics as kinematics,
    lyapunov as lyapunov,
    mismatch as mismatch,
    regions as regions,
    rollouts as rollouts,
    sampling as sampling,
    sensing as sensing,
    sharding as sharding,
    vehicle as vehicle,
)
from auvjax.actuators import (
    Actuator as Actuator,
    load_thrusters as load_thrusters,
    make_actuator as make_actuator,
)
from auvjax.batch import initial_states as initial_states, rollout_batch as rollout_batch
from auvjax.closed_loop import (
    State as State,
    System as System,
    initial_state as initial_state,
    make_system as make_system,
)
from auvjax.controller import (
    Controller as Controller,
    Gains as Gains,
    make_controller as make_controller,
    make_gains as make_gains,
    paper_controller as paper_controller,
)
from auvjax.currents import Current as Current, make_current as make_current
from auvjax.rollouts import (
    Monitor as Monitor,
    Sample as Sample,
    Sim as Sim,
    Summary as Summary,
    rollout as rollout,
)
from auvjax.sensing import Sensor as Sensor, make_sensor as make_sensor
from auvjax.vehicle import (
    AXES as AXES,
    FORCE_AXES as FORCE_AXES,
    Vehicle as Vehicle,
    load_vehicle_toml as load_vehicle_toml,
    make_vehicle as make_vehicle,
    odin as odin,
    preset as preset,
)

try:
    __version__ = _metadata.version("auvjax")
except _metadata.PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

# XLA:CPU's widest vectors where the CPU has them, before anything starts JAX's backend (a vector
# width of the user's own in XLA_FLAGS wins): docs/performance.md#vector-width.
sharding.configure_vector_width()
