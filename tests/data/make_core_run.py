"""Regenerate ``core_paper_2s.npz``: 2 s of the paper scenario through the core path.

The stored run is a loose regression guard of the ideal closed loop (``tests/test_actuators.py``
compares to stated tolerances, not bit for bit: another JAX or XLA version may move results by
round-off). It records the JAX version that wrote it. Regenerate it only when the core arithmetic
changes on purpose, after checking the new run against the old one (the script prints the
change), and say why in the commit:  python tests/data/make_core_run.py
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from auvjax import (  # noqa: E402
    closed_loop,
    controller,
    rollouts as rollout,  # noqa: E402
    vehicle,
)

OUT = Path(__file__).with_name("core_paper_2s.npz")
ETA0 = (1.5, 0.0, 1.0, 0.0, 0.0, 0.0)


def main() -> None:
    data = {}
    for dtype, name in ((jnp.float64, "f64"), (jnp.float32, "f32")):
        for law in ("passive", "printed", "measured"):
            system = closed_loop.make_system(
                vehicle.odin(dtype), controller.paper_controller(law, "printed", dtype)
            )
            x0 = closed_loop.initial_state(system, jnp.asarray(ETA0, dtype))
            traj, _ = rollout.rollout(system, x0, 0.01, 200)
            for field in ("eta", "nu", "tau", "eps", "v"):
                data[f"{law}_{name}_{field}"] = np.asarray(getattr(traj, field))
    save(OUT, data)


def save(out: Path, data: dict[str, np.ndarray]) -> None:
    """Print how far ``data`` moved from the run stored at ``out`` (if any), then store it there
    with the JAX version that wrote it (also used by ``make_adaptive_run.py``)."""
    if out.exists():
        old = np.load(out)
        print(f"stored with JAX {old['jax_version'] if 'jax_version' in old else 'unknown'}")
        for key, new in data.items():
            scale = max(float(np.max(np.abs(old[key]))), 1e-300)
            rel = np.max(np.abs(new - old[key])) / scale
            print(f"{key:22s} max |new - old| / max |old| = {rel:.2e}")
    np.savez(out, jax_version=np.asarray(jax.__version__), **data)


if __name__ == "__main__":
    main()
