"""Batched cloth manipulation behind one interface, on two backends.

``make_simulator(config, "cpu")`` steps C MuJoCo (``mujoco.batch.Batch``: one
``mj_step`` per world per call, on a thread pool); ``make_simulator(config, "mjx")``
steps MJX ``impl="warp"`` (MuJoCo Warp) over a ``jax.vmap`` of worlds, on the GPU or
on Warp's CPU device. Both run the schedule of ``emdjax.sim.manipulation``:

* Pinning: the pinned vertices' ``qpos`` are overwritten with ``start + offset(t)``
  and their ``qvel`` with the finite-difference velocity to the next step's offset
  before every physics step, per world (MuJoCo equalities are fixed at compile time
  and cannot grasp arbitrary vertices).
* Each world runs exactly ``num_move_steps + num_settle_steps`` steps whatever the
  other worlds of its batch do (a finished world is frozen), so results do not depend
  on the batch a manipulation landed in.
* A manipulation that grasps nothing returns its input unchanged.

Start states have zero velocity. Results are world-frame settled positions; the
network-frame step (shift by the displacement) is ``make_step_fn``.

The parts live in their own modules, re-exported here:

* ``schedule``: ``SimResult``, the ``Simulator`` interface, the per-world schedule both
  backends run (``make_schedule``), ``divergence_reasons``, ``shift_to_next_frame``.
* ``cpu_backend``: ``CpuSimulator``, ``Recording``, ``RecordingSimulator``.
* ``mjx_backend``: ``MjxSimulator``, ``GRAPH_MODES``, ``prefer_cubin``,
  ``clear_graph_cache``, ``is_out_of_memory``.
* ``adapters``: ``make_batch_step_fn``, ``make_step_fn``.
"""

from __future__ import annotations

from typing import Any

from emdjax.sim.adapters import make_batch_step_fn, make_step_fn
from emdjax.sim.config import SimConfig
from emdjax.sim.cpu_backend import CpuSimulator, Recording, RecordingSimulator
from emdjax.sim.mjx_backend import (GRAPH_MODES, MjxSimulator, clear_graph_cache,
                                    is_out_of_memory, prefer_cubin)
from emdjax.sim.schedule import (DIVERGENCE_REASONS, SimResult, Simulator,
                                 divergence_reasons, shift_to_next_frame)

__all__ = [
    "BACKENDS", "CpuSimulator", "DIVERGENCE_REASONS", "GRAPH_MODES", "MjxSimulator",
    "Recording", "RecordingSimulator", "SimResult", "Simulator", "clear_graph_cache",
    "divergence_reasons", "is_out_of_memory", "make_batch_step_fn", "make_simulator",
    "make_step_fn", "prefer_cubin", "shift_to_next_frame",
]

BACKENDS = ("cpu", "mjx")


def make_simulator(config: SimConfig, backend: str = "cpu", batch_size: int | None = None,
                   **backend_options: Any) -> Simulator:
  """A batched cloth simulator.

  Args:
    config: the cloth and motion parameters.
    backend: ``"cpu"`` (C MuJoCo on threads; option ``nthread``, 0 = all CPUs) or
      ``"mjx"`` (MJX warp; options ``naconmax_per_world``, ``njmax``, ``chunk_steps``,
      ``raise_on_overflow``, ``compiler_options``, ``graph_mode``, ``shrink_on_oom``;
      see ``MjxSimulator``).
    batch_size: worlds per call; required for ``"mjx"``, where it is the number of
      slots of the one compiled program (any number of worlds runs through them,
      refilled as manipulations finish; unused slots hold a resting flat cloth).
    **backend_options: passed to the backend.

  Returns:
    An object with ``simulate(vertices [B, V, 3], actions [B, 6]) -> SimResult``.
  """
  if backend == "cpu":
    return CpuSimulator(config, batch_size=batch_size, **backend_options)
  if backend == "mjx":
    return MjxSimulator(config, batch_size=batch_size, **backend_options)
  raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
