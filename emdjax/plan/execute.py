"""Executing plans against a simulator (paper, Closed-Loop Planning, Algorithm 2).

The simulator and the observation are callables, so this module never imports
MuJoCo or ``emdjax.sim``:

  step(vertices [V, 3], action [6]) -> next vertices [V, 3]
      performs one manipulation and returns the settled state, already expressed in
      the frame the network expects for the next step (the simulator side applies
      the paper's coordinate shift along the displacement).
  observe(vertices [V, 3]) -> voxels [X, Y, Z]
      e.g. ``functools.partial(emdjax.data.voxel.observe, voxel_config=...)``.

Execution is host-side Python (it calls the simulator); each plan inside is the
jitted ``planner.plan``, compiled once per remaining length, so a closed-loop run of
length n compiles at most n programs the first time and none afterwards.

The binary error to the goal is ``mean |round(a) - round(b)|`` over voxels (for
binary voxels the same as the MSE, paper Table 4). For the self-occlusion runs pass
an occluding ``observe`` (and occluded goal voxels) to plan as the paper does; the
paper scores those runs on the non-occluded voxels, which the caller gets by
re-observing ``Execution.vertices`` without occlusion and calling ``binary_error``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from emdjax import rng
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig

Step = Callable[[np.ndarray, np.ndarray], np.ndarray]
Observe = Callable[[np.ndarray], jax.typing.ArrayLike]


class Execution(NamedTuple):
  """One executed plan (NumPy arrays on the host).

  Attributes:
    vertices: [n + 1, V, 3] executed states, the start first.
    actions: [n, 6] executed actions.
    predicted: [n, X, Y, Z] what the planner expected after each step. Closed loop:
      ``D(M(E(achieved[t]), actions[t]))``, the one-step prediction from the state
      observed before the step; open loop: ``D(M^{t+1}(E(achieved[0]),
      actions[:t+1]))``, the prediction of the single plan.
    planned: [P, X, Y, Z] each plan's predicted final state ``PlanResult.predicted``
      (P = n plans closed loop, 1 open loop).
    achieved: [n + 1, X, Y, Z] ``observe(vertices[t])``.
    errors: [n + 1] binary error of ``achieved[t]`` to the goal.
    error: float, ``errors[-1]``, the error of the final state.
    plan_losses: [P] the planning loss of each plan.
  """

  vertices: np.ndarray
  actions: np.ndarray
  predicted: np.ndarray
  planned: np.ndarray
  achieved: np.ndarray
  errors: np.ndarray
  error: float
  plan_losses: np.ndarray


def binary_error(a: jax.typing.ArrayLike, b: jax.typing.ArrayLike) -> jax.Array:
  """``mean |round(a) - round(b)|`` over all voxels.

  Args:
    a: voxels [X, Y, Z] (binary, or decoder outputs in [0, 1]).
    b: voxels of the same shape.

  Returns:
    [] float32 in [0, 1] (for values in [0, 1]).
  """
  a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
  if a.shape != b.shape:
    raise ValueError(f"b has shape {b.shape} but a has shape {a.shape}")
  return jnp.mean(jnp.abs(jnp.round(a) - jnp.round(b)))


def _observe(observe: Observe, vertices: np.ndarray, shape) -> np.ndarray:
  voxels = np.asarray(observe(vertices), np.float32)
  if voxels.shape != tuple(shape):
    raise ValueError(f"observe returned voxels of shape {voxels.shape}, but goal_voxels "
                     f"have shape {tuple(shape)}")
  return voxels


def _step(step: Step, vertices: np.ndarray, action: np.ndarray) -> np.ndarray:
  nxt = np.asarray(step(vertices, action), np.float32)
  if nxt.shape != vertices.shape:
    raise ValueError(f"step returned vertices of shape {nxt.shape}, expected "
                     f"{vertices.shape}")
  return nxt


def _check_inputs(start_vertices, goal_voxels, n, step, observe):
  start = np.asarray(start_vertices, np.float32)
  if start.ndim != 2 or start.shape[1] != 3:
    raise ValueError(f"start_vertices must have shape [V, 3], got {start.shape}")
  if not np.isfinite(start).all():
    raise ValueError("start_vertices contains non-finite values (NaN or inf)")
  goal = np.asarray(goal_voxels, np.float32)
  if goal.ndim != 3:
    raise ValueError(f"goal_voxels must be voxels [X, Y, Z], got shape {goal.shape}")
  if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
    raise ValueError(f"n must be an integer >= 1, got {n!r}")
  if not callable(step):
    raise ValueError(f"step must be callable (vertices, action) -> vertices, got "
                     f"{type(step).__name__}")
  if not callable(observe):
    raise ValueError(f"observe must be callable vertices -> voxels, got "
                     f"{type(observe).__name__}")
  return start, goal, int(n)


def _finish(vertices, actions, predicted, planned, achieved, goal, plan_losses):
  errors = np.asarray([float(binary_error(a, goal)) for a in achieved], np.float32)
  return Execution(
      vertices=np.stack(vertices), actions=np.stack(actions).astype(np.float32),
      predicted=np.stack(predicted), planned=np.stack(planned), achieved=np.stack(achieved),
      errors=errors, error=float(errors[-1]),
      plan_losses=np.asarray(plan_losses, np.float32))


def closed_loop(model, params, start_vertices: np.ndarray, goal_voxels: jax.typing.ArrayLike,
                n: int, key: jax.Array, config: PlanConfig, step: Step,
                observe: Observe) -> Execution:
  """Algorithm 2: plan n steps, execute the first, observe, replan n - 1, ...

  The plan before step ``t`` (``t = 0..n-1``) uses key ``fold_in(key, t)``
  (``rng.step_key``), so a run is reproducible from one key.

  Args:
    model, params, config: as in ``planner.plan``.
    start_vertices: [V, 3] the cloth's start state.
    goal_voxels: [X, Y, Z] the goal state as the network sees it.
    n: number of manipulations (>= 1).
    key: PRNG key.
    step: simulator, ``(vertices [V, 3], action [6]) -> vertices [V, 3]``.
    observe: observation, ``vertices [V, 3] -> voxels [X, Y, Z]``.

  Returns:
    ``Execution`` with n executed steps.
  """
  start, goal, n = _check_inputs(start_vertices, goal_voxels, n, step, observe)
  vertices = [start]
  achieved = [_observe(observe, start, goal.shape)]
  actions, predicted, planned, plan_losses = [], [], [], []
  for t in range(n):
    result = planner.plan(model, params, achieved[-1], goal, n - t, rng.step_key(key, t),
                          config)
    action = np.asarray(result.plan[0])
    predicted.append(np.asarray(planner.predict(model, params, achieved[-1], action[None]))[0])
    planned.append(np.asarray(result.predicted))
    plan_losses.append(float(result.loss))
    actions.append(action)
    vertices.append(_step(step, vertices[-1], action))
    achieved.append(_observe(observe, vertices[-1], goal.shape))
  return _finish(vertices, actions, predicted, planned, achieved, goal, plan_losses)


def open_loop(model, params, start_vertices: np.ndarray, goal_voxels: jax.typing.ArrayLike,
              n: int, key: jax.Array, config: PlanConfig, step: Step,
              observe: Observe) -> Execution:
  """Plan once for n steps and execute the whole plan without re-observing.

  The plan uses key ``fold_in(key, 0)``, the same as the first plan of
  ``closed_loop``, so both start from the same plan.

  Args:
    As in ``closed_loop``.

  Returns:
    ``Execution`` with n executed steps and one plan.
  """
  start, goal, n = _check_inputs(start_vertices, goal_voxels, n, step, observe)
  first = _observe(observe, start, goal.shape)
  result = planner.plan(model, params, first, goal, n, rng.step_key(key, 0), config)
  plan = np.asarray(result.plan)
  predicted = list(np.asarray(planner.predict(model, params, first, plan)))
  vertices, achieved = [start], [first]
  for t in range(n):
    vertices.append(_step(step, vertices[-1], plan[t]))
    achieved.append(_observe(observe, vertices[-1], goal.shape))
  return _finish(vertices, list(plan), predicted, [np.asarray(result.predicted)], achieved,
                 goal, [float(result.loss)])
