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
length n compiles at most n programs the first time and none afterwards. Planning
costs (``emdjax.plan.costs``) pass through ``costs=``, fixed or per round.

``closed_loop_batch`` runs B tasks side by side with any batched planner (iRprop-,
``sampling``'s CEM or random shooting) and times each round's plan after compiling;
``emdjax.plan.recovery`` adds failure detection and replanning.

The binary error to the goal is ``mean |round(a) - round(b)|`` over voxels (for
binary voxels the same as the MSE, paper Table 4). For the self-occlusion runs pass
an occluding ``observe`` (and occluded goal voxels) to plan as the paper does; the
paper scores those runs on the non-occluded voxels, which the caller gets by
re-observing ``Execution.vertices`` without occlusion and calling ``binary_error``.
"""

from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from emdjax import rng
from emdjax.perf import PerfConfig
from emdjax.plan import costs as costs_lib
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig

Step = Callable[[np.ndarray, np.ndarray], np.ndarray]
Observe = Callable[[np.ndarray], jax.typing.ArrayLike]
# Planning costs: None (the paper's loss), a fixed tuple of Cost, or a callable
# t -> tuple of Cost giving round t's terms (e.g. a region box moved into frame t).
Costs = Any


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


def costs_at(costs: Costs, t: int) -> Sequence[costs_lib.Cost] | None:
  """Round ``t``'s cost terms: ``costs(t)`` when callable, else ``costs`` itself."""
  return costs(t) if callable(costs) else costs


def closed_loop(model, params, start_vertices: np.ndarray, goal_voxels: jax.typing.ArrayLike,
                n: int, key: jax.Array, config: PlanConfig, step: Step,
                observe: Observe, *, costs: Costs = None,
                perf: PerfConfig | None = None) -> Execution:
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
    costs: planning costs (``planner.plan``'s ``costs``), or a callable ``t -> costs``
      called before round ``t`` (after step ``t - 1`` was executed), e.g. to express a
      region in the frame of the current state.
    perf: the planner's speed switches, as in ``planner.plan``.

  Returns:
    ``Execution`` with n executed steps.
  """
  start, goal, n = _check_inputs(start_vertices, goal_voxels, n, step, observe)
  vertices = [start]
  achieved = [_observe(observe, start, goal.shape)]
  actions, predicted, planned, plan_losses = [], [], [], []
  for t in range(n):
    result = planner.plan(model, params, achieved[-1], goal, n - t, rng.step_key(key, t),
                          config, costs=costs_at(costs, t), perf=perf)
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
              observe: Observe, *, perf: PerfConfig | None = None) -> Execution:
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
  result = planner.plan(model, params, first, goal, n, rng.step_key(key, 0), config,
                        perf=perf)
  plan = np.asarray(result.plan)
  predicted = list(np.asarray(planner.predict(model, params, first, plan)))
  vertices, achieved = [start], [first]
  for t in range(n):
    vertices.append(_step(step, vertices[-1], plan[t]))
    achieved.append(_observe(observe, vertices[-1], goal.shape))
  return _finish(vertices, list(plan), predicted, [np.asarray(result.predicted)], achieved,
                 goal, [float(result.loss)])


# ------------------------------------------------------------- batched, any planner

# plan_batch_fn(starts [B, X, Y, Z], goals [B, X, Y, Z], n, keys [B]) -> PlanResult (batched)
PlanBatchFn = Callable[[jax.Array, jax.Array, int, jax.Array], planner.PlanResult]
BatchStep = Callable[[np.ndarray, np.ndarray], np.ndarray]
ObserveBatch = Callable[[np.ndarray], jax.typing.ArrayLike]


class BatchExecution(NamedTuple):
  """B tasks executed closed loop side by side (NumPy arrays on the host).

  Attributes:
    vertices: [B, V, 3] final states (frame of the last state).
    actions: [B, n, 6] executed actions.
    predicted: [B, n, X, Y, Z] each round's plan-final prediction
      ``PlanResult.predicted``.
    plan_seconds: [n] wall time of each round's batched plan, device-synchronised
      (``block_until_ready``) and, with ``warm``, after compiling.
    iterations: [n, B] ``PlanResult.iterations`` of each round's plans.
    plan_losses: [n, B] each round's planning loss.
  """

  vertices: np.ndarray
  actions: np.ndarray
  predicted: np.ndarray
  plan_seconds: np.ndarray
  iterations: np.ndarray
  plan_losses: np.ndarray


def closed_loop_batch(plan_batch_fn: PlanBatchFn, start_vertices: np.ndarray,
                      goal_voxels: jax.typing.ArrayLike, n: int, key: jax.Array,
                      batch_step: BatchStep, observe_batch: ObserveBatch, *,
                      warm: set | None = None) -> BatchExecution:
  """Algorithm 2 for B tasks with any batched planner (iRprop-, CEM, random shooting).

  Round ``t = 0..n-1``: plan ``n - t`` steps for every task with keys
  ``split(fold_in(key, t), B)``, execute every task's first action in one
  ``batch_step`` call, observe.

  Args:
    plan_batch_fn: ``(starts, goals, m, keys) -> PlanResult`` with a batch axis.
    start_vertices: [B, V, 3].
    goal_voxels: [B, X, Y, Z] the goals as the planner sees them.
    n: manipulations (>= 1).
    key: PRNG key.
    batch_step: ``(vertices [B, V, 3], actions [B, 6]) -> [B, V, 3]`` (next frames).
    observe_batch: ``vertices [B, V, 3] -> voxels [B, X, Y, Z]``.
    warm: optional set of ``(m, B)`` already compiled; a round whose ``(m, B)`` is not
      in it first runs the planner once untimed (compiling it) and adds it, so
      ``plan_seconds`` never includes compilation. The caller keeps one set per
      planner function.

  Returns:
    ``BatchExecution``.
  """
  if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
    raise ValueError(f"n must be an integer >= 1, got {n!r}")
  states = np.asarray(start_vertices, np.float32)
  if states.ndim != 3 or states.shape[-1] != 3:
    raise ValueError(f"start_vertices must have shape [B, V, 3], got {states.shape}")
  goals = jnp.asarray(goal_voxels, jnp.float32)
  b = states.shape[0]
  if goals.ndim != 4 or goals.shape[0] != b:
    raise ValueError(f"goal_voxels must have shape [B={b}, X, Y, Z], got {goals.shape}")
  actions, predicted, seconds, iterations, losses = [], [], [], [], []
  for t in range(n):
    m = int(n - t)
    keys = jax.random.split(rng.step_key(key, t), b)
    starts = jnp.asarray(observe_batch(states), jnp.float32)
    if warm is not None and (m, b) not in warm:
      jax.block_until_ready(plan_batch_fn(starts, goals, m, keys))
      warm.add((m, b))
    t0 = time.perf_counter()
    result = jax.block_until_ready(plan_batch_fn(starts, goals, m, keys))
    seconds.append(time.perf_counter() - t0)
    first = np.asarray(result.plan[:, 0], np.float32)
    actions.append(first)
    predicted.append(np.asarray(result.predicted))
    iterations.append(np.asarray(result.iterations))
    losses.append(np.asarray(result.loss, np.float32))
    states = np.asarray(batch_step(states, first), np.float32)
  return BatchExecution(vertices=states, actions=np.stack(actions, 1),
                        predicted=np.stack(predicted, 1), plan_seconds=np.asarray(seconds),
                        iterations=np.stack(iterations), plan_losses=np.stack(losses))
