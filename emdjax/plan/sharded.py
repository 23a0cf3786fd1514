"""``plan_batch`` with its task axis split over several devices.

The tasks of a batch are independent searches. They are padded to a multiple of the
device count (the last task repeated), placed on a 1-D mesh (``emdjax.parallel``)
with the task axis split into equal contiguous shares, and handed to the unchanged
public ``planner.plan_batch``: its jitted program takes the input shardings and XLA's
SPMD partitioner runs every device's share of the vmapped search where the data
lives. The one cross-device operation in the compiled program is a one-bit
all-reduce per while-loop trip (whether any task anywhere is still searching; read
off the compiled HLO), so, as on one device, the batch runs until its
last task stops, and every task keeps its own early stop.

Why not ``shard_map`` around the planner's jitted core: it would let each device stop
on its own tasks, but the core is private and takes the planner's internal
arguments; going through the public ``plan_batch`` keeps its validation, keeps the
sweepable numbers (``eta_plus`` ...) traced (no recompilation), and follows any new
planner argument (``**planner_kwargs``).

Numbers: a task's result equals a one-device ``plan_batch`` of a batch of the
per-device size exactly; against one device running the whole batch it agrees to
float32 rounding (XLA vectorises the loss reductions differently for other batch
sizes; about 1e-5 relative on the CPU). On one device this is ``planner.plan_batch``
itself.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from emdjax import parallel
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig


def plan_batch(model, params, start_voxels: jax.typing.ArrayLike,
               goal_voxels: jax.typing.ArrayLike, n: int, keys: jax.Array,
               config: PlanConfig = PlanConfig(), *,
               devices: Sequence[jax.Device] | jax.sharding.Mesh | None = None,
               **planner_kwargs: Any) -> planner.PlanResult:
  """``planner.plan_batch`` with the B tasks split over ``devices``.

  Args:
    model, params, start_voxels, goal_voxels, n, keys, config: as in
      ``planner.plan_batch`` (``start_voxels``/``goal_voxels`` [B, X, Y, Z], ``keys``
      [B] typed or [B, 2] raw PRNG keys).
    devices: the devices (e.g. ``parallel.select_devices("0,1")``), a 1-D mesh
      (``parallel.make_mesh``), or None for every local device. With one device
      this is exactly ``planner.plan_batch``.
    **planner_kwargs: further keyword arguments of ``planner.plan_batch``.

  Returns:
    ``PlanResult`` with a leading axis B on every field, split over the devices.

  Raises:
    ValueError: as ``planner.plan_batch``; ``starts``, ``goals`` and ``keys`` of
      different batch sizes; ``devices`` empty, repeated or a mesh of several axes.
  """
  mesh = parallel.as_mesh(devices)
  if mesh.size == 1:
    return planner.plan_batch(model, params, start_voxels, goal_voxels, n, keys, config,
                              **planner_kwargs)
  sizes = {name: _batch(x, name) for name, x in (("starts", start_voxels),
                                                 ("goals", goal_voxels), ("keys", keys))}
  if len(set(sizes.values())) != 1:
    raise ValueError(f"starts, goals and keys must share the batch size B, got {sizes}")
  tasks, b = parallel.pad_to_multiple(
      (jnp.asarray(start_voxels), jnp.asarray(goal_voxels), jnp.asarray(keys)), mesh.size)
  starts, goals, keys = parallel.shard_leading(tasks, mesh)
  params = jax.device_put(params, parallel.replicated(mesh))
  out = planner.plan_batch(model, params, starts, goals, n, keys, config, **planner_kwargs)
  return out if b == starts.shape[0] else parallel.unpad(out, b)


def _batch(x, name: str) -> int:
  shape = getattr(x, "shape", None)
  if shape is None:
    shape = np.shape(x)
  if not shape or shape[0] < 1:
    raise ValueError(f"{name} must have a leading batch axis B >= 1, got shape {tuple(shape)}")
  return int(shape[0])


__all__ = ["plan_batch"]
