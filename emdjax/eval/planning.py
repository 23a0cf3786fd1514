"""Tables 4 and 6: closed-loop planning executed in the simulator, and baselines.

All tasks of one subsequence type run side by side: Algorithm 2 for a batch of tasks
is ``n`` rounds of (``plan_batch`` of length ``n - t`` for every task, execute every
task's first action in one batched simulator call). This is the paper's closed loop,
only batched over tasks; the simulator sees one batch per round, which is what makes
the evaluation affordable on MJX.

Scoring: the binary error between the goal and the achieved state, both voxelized
without occlusion (for occlusion runs the planner sees occluded states, the score
uses the full ones, as the paper's Table 6).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from emdjax import rng
from emdjax.data import config as data_config
from emdjax.data import tasks as tasks_lib
from emdjax.data import voxel
from emdjax.eval import metrics
from emdjax.plan import config as plan_config_lib
from emdjax.plan import planner

# batch_step(vertices [B, V, 3], actions [B, 6]) -> next vertices [B, V, 3], network frame.
BatchStep = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclasses.dataclass
class KindResult:
  """The outcome of one subsequence type for one planner (or baseline)."""

  errors: np.ndarray  # [K] binary error of the final achieved state vs the goal
  achieved: np.ndarray  # [K, X, Y, Z] final achieved voxels (non-occluded)
  actions: np.ndarray  # [K, n, 6] executed actions
  predicted: np.ndarray | None = None  # [K, n, X, Y, Z] one-step predictions (closed loop)
  plan_seconds: float = 0.0  # wall time spent in planning (device-synchronised)
  search_losses: np.ndarray | None = None  # [K, I, T] of the first plan
  # [K, n] whether each executed action changed the state. A grasp that finds no cloth
  # returns the state unchanged (no frame shift), so this is the grasp success rate.
  moved: np.ndarray | None = None


def _step(batch_step: BatchStep, states: np.ndarray, actions) -> tuple[np.ndarray, np.ndarray]:
  """One batched simulator step: (next states, [B] whether each state changed)."""
  nxt = np.asarray(batch_step(states, np.asarray(actions, np.float32)), np.float32)
  return nxt, np.any(nxt != states, axis=(1, 2))


@functools.partial(jax.jit, static_argnums=1)
def observe_batch(vertices: jax.typing.ArrayLike,
                  voxel_config: data_config.VoxelConfig) -> jax.Array:
  """``voxel.observe`` of a batch ``[B, V, 3]`` -> ``[B, X, Y, Z]``; one compile per config."""
  return jax.vmap(voxel.observe, in_axes=(0, None))(vertices, voxel_config)


def _errors(achieved: np.ndarray, goals: np.ndarray) -> np.ndarray:
  return np.asarray(jax.vmap(metrics.binary_error)(achieved, goals), np.float64)


def closed_loop_batch(model, params, tasks: tasks_lib.Tasks, batch_step: BatchStep,
                      voxel_config: data_config.VoxelConfig,
                      plan_config: plan_config_lib.PlanConfig, key: jax.Array, *,
                      costs=None) -> KindResult:
  """Algorithm 2 for K tasks of one type, side by side.

  Args:
    model, params: the trained EM*D net (``emd.make_model(config)``, its params).
    tasks: start/goal vertices of K tasks with plan length n = ``tasks.actions.shape[1]``.
    batch_step: the simulator, batched, returning states in the network's next frame.
    voxel_config: what the network sees (``occlusion`` applies to its inputs only).
    plan_config: planner settings (``mode`` picks latent or voxel planning;
      ``warm_start``: rounds after the first start one instance from the rest of the
      previous round's plan).
    key: planning key; round ``t`` uses ``fold_in(key, t)``, task ``k`` a split of it.
    costs: optional planning cost terms (``planner.plan_batch``'s ``costs``; default:
      the paper's state matching for ``plan_config.mode``).
  """
  n = int(tasks.actions.shape[1])
  score_config = dataclasses.replace(voxel_config, occlusion=False)
  states = np.asarray(tasks.start_vertices, np.float32)
  goal_in = observe_batch(jnp.asarray(tasks.goal_vertices), voxel_config)
  k = states.shape[0]
  executed, predicted, moved, plan_seconds, first_losses = [], [], [], 0.0, None
  rest = None  # the previous round's plan, less its executed first step
  for t in range(n):
    keys = jax.random.split(rng.step_key(key, t), k)
    start_in = observe_batch(jnp.asarray(states), voxel_config)
    t0 = time.perf_counter()
    result = planner.plan_batch(model, params, start_in, goal_in, n - t, keys, plan_config,
                                costs=costs,
                                warm_plans=rest if plan_config.warm_start else None)
    jax.block_until_ready(result.plan)
    rest = result.plan[:, 1:]
    plan_seconds += time.perf_counter() - t0
    first = np.asarray(result.plan[:, 0])
    if first_losses is None:
      first_losses = np.asarray(result.losses)
    one_step = jax.vmap(lambda s, a: planner.predict(model, params, s, a[None]))(
        start_in, jnp.asarray(first))
    predicted.append(np.asarray(one_step)[:, 0])
    executed.append(first)
    states, changed = _step(batch_step, states, first)
    moved.append(changed)
  achieved = np.asarray(observe_batch(jnp.asarray(states), score_config))
  goals = np.asarray(observe_batch(jnp.asarray(tasks.goal_vertices), score_config))
  return KindResult(errors=_errors(achieved, goals), achieved=achieved,
                    actions=np.stack(executed, 1), predicted=np.stack(predicted, 1),
                    plan_seconds=plan_seconds, search_losses=first_losses,
                    moved=np.stack(moved, 1))


def execute_actions(tasks: tasks_lib.Tasks, actions: np.ndarray, batch_step: BatchStep,
                    voxel_config: data_config.VoxelConfig) -> KindResult:
  """Executes given actions [K, n, 6] open loop and scores the outcome (baselines)."""
  score_config = dataclasses.replace(voxel_config, occlusion=False)
  states = np.asarray(tasks.start_vertices, np.float32)
  moved = []
  for t in range(actions.shape[1]):
    states, changed = _step(batch_step, states, actions[:, t])
    moved.append(changed)
  achieved = np.asarray(observe_batch(jnp.asarray(states), score_config))
  goals = np.asarray(observe_batch(jnp.asarray(tasks.goal_vertices), score_config))
  return KindResult(errors=_errors(achieved, goals), achieved=achieved,
                    actions=np.asarray(actions, np.float32),
                    moved=np.stack(moved, 1) if moved else None)


def do_nothing(tasks: tasks_lib.Tasks, voxel_config: data_config.VoxelConfig) -> KindResult:
  """Baseline: the start state itself scored against the goal."""
  score_config = dataclasses.replace(voxel_config, occlusion=False)
  achieved = np.asarray(observe_batch(jnp.asarray(tasks.start_vertices), score_config))
  goals = np.asarray(observe_batch(jnp.asarray(tasks.goal_vertices), score_config))
  k, n = tasks.actions.shape[:2]
  return KindResult(errors=_errors(achieved, goals), achieved=achieved,
                    actions=np.zeros((k, 0, 6), np.float32))


def random_actions(key: jax.Array, k: int, n: int,
                   plan_config: plan_config_lib.PlanConfig) -> np.ndarray:
  """K random n-step plans from the planner's initial-plan distribution."""
  one = dataclasses.replace(plan_config, num_instances=1)
  keys = jax.random.split(key, k)
  return np.stack([np.asarray(planner.initial_plans(kk, n, one)[0]) for kk in keys])


def summarize(result: KindResult) -> dict:
  """Mean, std, median and count of a kind's binary errors, and (for executed
  actions) ``grasp_rate``: the share of executed actions that moved the cloth.

  ``errors`` keeps every task's error (in task order, the same tasks for every row of
  a table), so two rows can be compared task by task (paired differences).
  """
  out: dict = metrics.summarize(result.errors)
  if result.moved is not None and result.moved.size:
    out["grasp_rate"] = float(np.mean(result.moved))
  out["errors"] = [float(e) for e in np.asarray(result.errors, np.float64)]
  return out
