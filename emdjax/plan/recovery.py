"""Closed-loop execution that notices failed manipulations and replans with a step more.

Paper, Future Work: when a manipulation does not do what the network predicted
(e.g. the grasp missed the cloth), the remaining plan is one step short. After each
executed step the observed voxels are compared with the one-step prediction
``D(M(E(s_t), a_t))`` by the binary error; when it exceeds ``threshold`` the step
counts as failed and the next plan gets the same number of steps as the failed one
had (one more than the normal schedule ``n - t - 1``), at most ``max_extra`` times.
The run ends when the plan of length 1 was executed successfully (or any
recoveries are spent), so it executes between ``n`` and ``n + max_extra`` steps.

Round ``r`` (counting every executed step) plans with key ``fold_in(key, r)``; with
no failure this is exactly ``execute.closed_loop``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from emdjax import rng
from emdjax.perf import PerfConfig
from emdjax.plan import execute
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig


class RecoveryExecution(NamedTuple):
  """``execute.Execution`` of a run with recovery, plus what the monitor saw.

  Attributes:
    execution: ``execute.Execution`` over all executed steps (S of them).
    discrepancies: [S] binary error between each step's one-step prediction and
      the observed state after it.
    failed: [S] bool, discrepancy above the threshold.
    plan_lengths: [S] int, the length of the plan each executed action came from.
    recoveries: int, failed steps that were replanned with a step more.
  """

  execution: execute.Execution
  discrepancies: np.ndarray
  failed: np.ndarray
  plan_lengths: np.ndarray
  recoveries: int


def closed_loop_with_recovery(model, params, start_vertices: np.ndarray,
                              goal_voxels: jax.typing.ArrayLike, n: int, key: jax.Array,
                              config: PlanConfig, step: execute.Step,
                              observe: execute.Observe, *, threshold: float = 0.02,
                              max_extra: int = 2,
                              costs: execute.Costs = None,
                              perf: PerfConfig | None = None) -> RecoveryExecution:
  """Algorithm 2 with failure recovery (see the module docstring).

  Args:
    model, params, start_vertices, goal_voxels, n, key, config, step, observe: as in
      ``execute.closed_loop``.
    threshold: binary error (fraction of voxels) between prediction and observation
      above which a step counts as failed. The default 0.02 is ~330 of the 16384
      voxels of the paper's grid, about a third of a flat 1.4 m cloth's footprint.
    max_extra: most extra steps (recoveries), >= 0.
    costs: as in ``execute.closed_loop``; a callable gets the round index.
    perf: as in ``execute.closed_loop``.

  Returns:
    ``RecoveryExecution``.
  """
  start, goal, n = execute._check_inputs(start_vertices, goal_voxels, n, step, observe)  # pylint: disable=protected-access
  if not (isinstance(threshold, (int, float)) and np.isfinite(threshold) and threshold >= 0):
    raise ValueError(f"threshold must be a finite number >= 0, got {threshold!r}")
  if isinstance(max_extra, bool) or not isinstance(max_extra, (int, np.integer)) or max_extra < 0:
    raise ValueError(f"max_extra must be an integer >= 0, got {max_extra!r}")
  vertices = [start]
  achieved = [execute._observe(observe, start, goal.shape)]  # pylint: disable=protected-access
  actions, predicted, planned, plan_losses = [], [], [], []
  discrepancies, failed, lengths = [], [], []
  remaining, extra, r = n, 0, 0
  while remaining > 0:
    result = planner.plan(model, params, achieved[-1], goal, remaining, rng.step_key(key, r),
                          config, costs=execute.costs_at(costs, r), perf=perf)
    action = np.asarray(result.plan[0])
    one_step = np.asarray(planner.predict(model, params, achieved[-1], action[None]))[0]
    vertices.append(execute._step(step, vertices[-1], action))  # pylint: disable=protected-access
    achieved.append(execute._observe(observe, vertices[-1], goal.shape))  # pylint: disable=protected-access
    gap = float(execute.binary_error(one_step, achieved[-1]))
    bad = gap > threshold
    actions.append(action)
    predicted.append(one_step)
    planned.append(np.asarray(result.predicted))
    plan_losses.append(float(result.loss))
    discrepancies.append(gap)
    failed.append(bad)
    lengths.append(remaining)
    if bad and extra < max_extra:
      extra += 1  # the step did not happen as planned: keep the plan length
    else:
      remaining -= 1
    r += 1
  ex = execute._finish(vertices, actions, predicted, planned, achieved, goal, plan_losses)  # pylint: disable=protected-access
  return RecoveryExecution(execution=ex, discrepancies=np.asarray(discrepancies, np.float32),
                           failed=np.asarray(failed, bool), plan_lengths=np.asarray(lengths),
                           recoveries=extra)


__all__ = ["RecoveryExecution", "closed_loop_with_recovery"]
