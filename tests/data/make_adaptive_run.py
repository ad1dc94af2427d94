"""Regenerate ``adaptive_2s.npz``: 2 s of adaptive compensation (``controller.compensation =
"adaptive"``, a 10 % heavier plant with its CG moved), in float64 and float32, through the config.

Written by the adaptive law without leakage (before ``controller.sigma`` existed);
``tests/test_compensation.py`` checks that ``sigma = 0`` reproduces it bit for bit where the same
JAX version runs. Regenerate it only when the adaptive law's arithmetic changes on purpose, after
checking the new run against the old one (the script prints the change), and say why in the
commit:  python tests/data/make_adaptive_run.py
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from make_core_run import save  # noqa: E402  (this folder: run as a script)

from auvjax import closed_loop, config, rollouts  # noqa: E402

OUT = Path(__file__).with_name("adaptive_2s.npz")
ETA0 = (9.5, -1.0, 6.0, 0.1, 0.0, 0.3)
SETS = [
    "controller.compensation=adaptive",
    "mismatch.mass_scale=1.1",
    "mismatch.r_g_offset=[0.01,-0.01,0.02]",
    "sim.t_final=2",
]
FIELDS = ("eta", "nu", "tau", "v", "comp")


def run(dtype, name):
    system = config.build_system(config.load_config(None, SETS), dtype)
    x0 = closed_loop.initial_state(system, jnp.asarray(ETA0, dtype))
    traj, _ = rollouts.rollout(system, x0, 0.01, 200)
    return {f"{name}_{f}": np.asarray(getattr(traj, f)) for f in FIELDS}


def main() -> None:
    save(OUT, {**run(jnp.float64, "f64"), **run(jnp.float32, "f32")})


if __name__ == "__main__":
    main()
