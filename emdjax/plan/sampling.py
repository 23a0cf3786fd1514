"""Sampling planners through the same model and costs: random shooting and CEM.

For comparison with the gradient planner (``planner.plan``, iRprop-). Both search
``population`` plans per round for ``iterations`` rounds (``lax.scan``), scored by the
same planning loss (``emdjax.plan.costs``; default the paper's state matching for
``config.mode``), and keep the best plan evaluated:

  random shooting: every round draws from the initial-plan distribution of iRprop-
    (``planner.initial_plans``).
  CEM: round 0 draws from that distribution too; then a diagonal Gaussian over the
    ``n x 6`` plan coordinates is refitted to the ``num_elites`` lowest-loss plans of
    each round (optionally smoothed) and the next round samples from it.

Budget: ``population * iterations`` forward evaluations of ``E M^n [D]`` per plan,
no backward passes (``SamplingConfig.evaluations``; the default 2000 equals the FLOPs
of iRprop-'s 10 instances x 100 iterations of forward + input-gradient backward).
A NaN loss counts as +inf. Results are ``planner.PlanResult`` with:

  losses [population, iterations]: loss of sample ``j`` of round ``t``.
  instance_plans [population, n, 6], instance_losses [population]: the last round.
  iterations: ``config.iterations`` (no early stop).

Shares the planner's objective, validation and initial-plan draw (its private
helpers: the same package, one definition of each).

Static: the model, ``n``, ``method``, ``population``, ``iterations``,
``num_elites``, ``eval_chunk`` and the set of cost terms; the rest is traced.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from emdjax.plan import checks
from emdjax.plan import costs as costs_lib
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig, SamplingConfig


class _Static(NamedTuple):
  method: str
  population: int
  iterations: int
  num_elites: int
  eval_chunk: int
  terms: tuple
  clip_actions: bool = True


def _hyper(config: SamplingConfig) -> dict[str, float]:
  return {f: float(getattr(config, f)) for f in (
      "smoothing", "min_std", "grasp_range", "max_displacement", "one_hand_prob",
      "grasp_bound")}


def _search(model, params, task, cost_args, key, hyper, n, static):
  """Rounds of sampling; returns (best plan, best loss, losses [T, P], last plans, last losses)."""
  pop = static.population

  def loss_one(actions):
    return planner._objective(model, params, task, cost_args, static.terms, actions)

  def evaluate(plans):
    if 0 < static.eval_chunk < pop:
      losses = jax.lax.map(loss_one, plans, batch_size=static.eval_chunk)
    else:
      losses = jax.vmap(loss_one)(plans)
    losses = losses.astype(jnp.float32)
    return jnp.where(jnp.isnan(losses), jnp.inf, losses)

  r, d = hyper["grasp_range"], hyper["max_displacement"]
  # Moments of the uniform initial distribution: the Gaussian CEM starts from.
  scale = jnp.asarray([r, r, r, r, d, d], jnp.float32) / np.sqrt(3.0)
  mean0 = jnp.zeros((n, planner.ACTION_SIZE), jnp.float32)
  std0 = jnp.broadcast_to(scale, (n, planner.ACTION_SIZE))
  bound = planner._action_bounds(hyper, static.clip_actions)

  def one_round(carry, t):
    mean, std, best_loss, best_plan, _, _ = carry
    k_uniform, k_normal = jax.random.split(jax.random.fold_in(key, t))
    plans = planner._draw_plans(k_uniform, n, pop, hyper)
    if static.method == "cem":
      gauss = mean + std * jax.random.normal(k_normal, plans.shape, jnp.float32)
      gauss = jnp.clip(gauss, -bound, bound)
      plans = jnp.where(t == 0, plans, gauss)
    losses = evaluate(plans)
    i = jnp.argmin(losses)
    improved = losses[i] < best_loss
    best_loss = jnp.where(improved, losses[i], best_loss)
    best_plan = jnp.where(improved, plans[i], best_plan)
    if static.method == "cem":
      _, idx = jax.lax.top_k(-losses, static.num_elites)
      elites = plans[idx]
      keep = jnp.where(t == 0, 0.0, hyper["smoothing"])
      mean = keep * mean + (1 - keep) * jnp.mean(elites, axis=0)
      std = jnp.maximum(keep * std + (1 - keep) * jnp.std(elites, axis=0), hyper["min_std"])
    return (mean, std, best_loss, best_plan, plans, losses), losses

  init = (mean0, std0, jnp.asarray(jnp.inf, jnp.float32), mean0,
          jnp.zeros((pop, n, planner.ACTION_SIZE), jnp.float32),
          jnp.zeros((pop,), jnp.float32))
  (_, _, best_loss, best_plan, last_plans, last_losses), losses = jax.lax.scan(
      one_round, init, jnp.arange(static.iterations))
  return best_plan, best_loss, losses, last_plans, last_losses


def _sample_impl(model, params, start, goal, key, hyper, cost_args, n, static):
  task = planner._task(model, params, start, goal)
  best_plan, best_loss, losses, last_plans, last_losses = _search(
      model, params, task, cost_args, key, hyper, n, static)
  predicted = model.decode(params, planner._rollout(model, params, task.start_latent,
                                                    best_plan))
  return planner.PlanResult(
      plan=best_plan, loss=best_loss, predicted=predicted, losses=losses.T,
      instance_plans=last_plans, instance_losses=last_losses,
      iterations=jnp.asarray(static.iterations, jnp.int32))


_sample_jit = jax.jit(_sample_impl, static_argnames=("model", "n", "static"))


@functools.partial(jax.jit, static_argnames=("model", "n", "static"))
def _sample_batch_jit(model, params, starts, goals, keys, hyper, cost_args, n, static):
  def one(start, goal, key):
    return _sample_impl(model, params, start, goal, key, hyper, cost_args, n, static)
  return jax.vmap(one)(starts, goals, keys)


def _check_config(config) -> SamplingConfig:
  if not isinstance(config, SamplingConfig):
    raise ValueError(f"config must be a SamplingConfig, got {type(config).__name__}")
  return config


def _prepare(model, params, start, goal, config, costs, batched: bool):
  """Validates like ``planner.plan``; returns (hyper, cost args, static)."""
  _check_config(config)
  checks.check_model(model)
  names = ("starts", "goals") if batched else ("start", "goal")
  s = checks.check_voxels(start, names[0], batched)
  g = checks.check_voxels(goal, names[1], batched)
  if s.shape != g.shape:
    raise ValueError(f"{names[1]} has shape {g.shape} but {names[0]} has shape {s.shape}")
  one = jax.ShapeDtypeStruct(s.shape[1:] if batched else s.shape, s.dtype)
  checks.check_params(model, params, one)
  terms, cost_args = planner._cost_parts(costs, config.mode)
  static = _Static(config.method, config.population, config.iterations, config.num_elites,
                   config.eval_chunk, terms, config.clip_actions)
  return s, _hyper(config), cost_args, static


def from_plan_config(plan_config: PlanConfig, method: str = "cem",
                     **overrides) -> SamplingConfig:
  """A ``SamplingConfig`` with ``plan_config``'s mode and initial-plan distribution."""
  if not isinstance(plan_config, PlanConfig):
    raise ValueError(f"plan_config must be a PlanConfig, got {type(plan_config).__name__}")
  base = SamplingConfig(method=method, mode=plan_config.mode,
                        grasp_range=plan_config.grasp_range,
                        max_displacement=plan_config.max_displacement,
                        one_hand_prob=plan_config.one_hand_prob,
                        clip_actions=plan_config.clip_actions,
                        grasp_bound=plan_config.grasp_bound)
  return dataclasses.replace(base, **overrides)


def sample_plan(model, params, start_voxels: jax.typing.ArrayLike,
                goal_voxels: jax.typing.ArrayLike, n: int, key: jax.Array,
                config: SamplingConfig = SamplingConfig(), *,
                costs: Sequence[costs_lib.Cost] | None = None) -> planner.PlanResult:
  """An n-step plan by random shooting or CEM (``config.method``), one jitted program.

  Args:
    model, params, start_voxels, goal_voxels, n, costs: as in ``planner.plan``.
    key: PRNG key; round ``t`` uses ``fold_in(key, t)``.
    config: sampling settings.

  Returns:
    ``planner.PlanResult`` (see the module docstring for the sampling meaning of
    ``losses``, ``instance_plans`` and ``iterations``).

  Raises:
    ValueError: naming the bad argument, as ``planner.plan``.
  """
  n = checks.check_n(n)
  _, hyper, cost_args, static = _prepare(model, params, start_voxels, goal_voxels, config,
                                         costs, batched=False)
  key = checks.check_key(key, None)
  return _sample_jit(model, params, checks.as_voxels(start_voxels),
                     checks.as_voxels(goal_voxels), key, hyper, cost_args, n=n,
                     static=static)


def sample_plan_batch(model, params, start_voxels: jax.typing.ArrayLike,
                      goal_voxels: jax.typing.ArrayLike, n: int, keys: jax.Array,
                      config: SamplingConfig = SamplingConfig(), *,
                      costs: Sequence[costs_lib.Cost] | None = None) -> planner.PlanResult:
  """``sample_plan`` for B tasks in one jitted call (``jit(vmap(sample_plan))``).

  Args:
    start_voxels, goal_voxels: [B, X, Y, Z].
    keys: [B] PRNG keys.
    Others: as in ``sample_plan``.

  Returns:
    ``planner.PlanResult`` with a leading batch axis B.
  """
  n = checks.check_n(n)
  s, hyper, cost_args, static = _prepare(model, params, start_voxels, goal_voxels, config,
                                         costs, batched=True)
  keys = checks.check_key(keys, s.shape[0])
  return _sample_batch_jit(model, params, checks.as_voxels(start_voxels),
                           checks.as_voxels(goal_voxels), keys, hyper, cost_args, n=n,
                           static=static)


__all__ = ["from_plan_config", "sample_plan", "sample_plan_batch"]
