"""Step functions over a simulator, in network frames (``make_batch_step_fn``,
``make_step_fn``): the next state is the settled state shifted by the displacement
when something was grasped (``shift_to_next_frame``).
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import numpy as np

from emdjax.sim import manipulation as manip
from emdjax.sim.schedule import Simulator, shift_to_next_frame


def make_batch_step_fn(simulator: Simulator, strict: bool = True,
                       grasp_period: float | None = None
                       ) -> Callable[[Any, Any], np.ndarray]:
  """``step(vertices [B, V, 3], actions [B, 6]) -> next [B, V, 3]`` (network frames).

  Args:
    simulator: a batched simulator (``backends.make_simulator``).
    strict: raise RuntimeError naming the worlds whose simulation diverged (data
      generation, tests). With ``strict=False`` (executing plans for evaluation, where
      a planner may propose wild actions) a diverged world keeps its simulated state
      when that is finite, or its input state otherwise, and a warning names them.
    grasp_period: executing plans made on the wrapped voxel view: each grasp point
      first moves to its periodic image nearest the cloth (``manip.unwrap_grasps``;
      the viewport's ``2 * half_extent``). None: grasp points are taken as given.
  """
  if grasp_period is not None and not (np.isfinite(grasp_period) and grasp_period > 0):
    raise ValueError(f"grasp_period must be a finite number > 0 or None, got {grasp_period!r}")

  def step(vertices, actions) -> np.ndarray:
    a = manip.check_actions(actions)
    x = np.asarray(vertices, np.float64)
    if grasp_period is not None:
      a = manip.unwrap_grasps(x, a, grasp_period)
    result = simulator.simulate(x, a)
    bad = np.nonzero(result.diverged)[0]
    if bad.size and strict:
      raise RuntimeError(f"simulation diverged in worlds {bad}")
    out = shift_to_next_frame(result.vertices, a, result.grasped)
    if bad.size:
      broken = ~np.all(np.isfinite(out.reshape(out.shape[0], -1)), axis=1)
      out[broken] = x[broken]
      warnings.warn(f"simulation diverged (non-finite, out of the scene or not at rest) in "
                    f"worlds {bad}; non-finite ones ({np.nonzero(broken)[0]}) keep their "
                    f"input state", RuntimeWarning, stacklevel=2)
    return out.astype(np.float32)

  step.grasp_period = grasp_period  # read by reports.check_grasp_period
  return step


def make_step_fn(simulator: Simulator) -> Callable[[Any, Any], np.ndarray]:
  """``step(vertices [V, 3], action [6]) -> next_vertices [V, 3]`` float32 (network frame).

  For closed-loop execution: the next state is shifted by the displacement when
  something was grasped (``shift_to_next_frame``). Accepts NumPy or JAX arrays.
  """
  batch_step = make_batch_step_fn(simulator)

  def step(vertices, action) -> np.ndarray:
    x = np.asarray(vertices, np.float64)
    a = np.asarray(action, np.float64)
    if x.ndim != 2 or a.shape != (manip.ACTION_SIZE,):
      raise ValueError(f"step takes vertices [V, 3] and action [6], got {x.shape} and "
                       f"{a.shape}")
    return batch_step(x[None], a[None])[0]

  return step
