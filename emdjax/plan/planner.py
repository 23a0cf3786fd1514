"""Plan generation (paper, Algorithm 1): iRprop- on the actions through E M^n [D].

A plan is ``actions [n, 6]``, each ``(g1x, g1y, g2x, g2y, dx, dy)`` in the frame of the
state it is applied to (a one-handed manipulation has ``g2 == g1``). For start voxels
``s_a`` and goal voxels ``s_b`` the planner minimises, over the actions,

  latent mode (Figure 4B, default):  mean((M^n(E(s_a), m) - E(s_b))^2)
  voxel mode  (Figure 4A, the paper's * rows):  mean((D(M^n(E(s_a), m)) - s_b)^2)

with ``num_instances`` independent searches started from random plans, run side by
side (``vmap``) for at most ``max_iterations`` iterations of iRprop- in one
``lax.while_loop``, stopped once every instance has gone ``patience`` iterations
without improving its best loss (with ``stall_rtol`` > 0, beyond the paper: without
lowering it by more than that fraction below the loss of its last reset). Each instance keeps the best plan it has evaluated;
the result is the best of those.

Design decisions (measurements in BUILD_NOTES.md, "Planner"):

- Each instance's best loss starts at ``+inf``, not the paper's 1.0. With tanh
  latents the latent MSE can reach 4, and a start of 1.0 would leave an instance
  whose plans all score above 1 with no recorded plan; with ``+inf`` the first
  evaluated plan is always recorded, so the returned plan is always one that was
  evaluated and its reported loss is its true loss. For voxel MSE of outputs in
  [0, 1] against binary goals both choices agree except at iteration 0.
- One iteration evaluates loss and gradient of the current plans once
  (``value_and_grad``), updates best/stagnation, then moves the plans: so
  ``iterations`` counts loss evaluations, and a model whose loss cannot improve
  stops after ``patience + 1`` iterations.
- ``losses[i, t]`` is instance ``i``'s loss at iteration ``t``; iterations after the
  stop are NaN (plots skip them; use ``np.nanmin``).
- Initial plans follow the data's action distribution: grasp points uniform in
  ``[-grasp_range, grasp_range]^2``, displacement uniform in
  ``[-max_displacement, max_displacement]^2``, and each manipulation one-handed
  (``g2 = g1``) with probability ``one_hand_prob``. With ``clip_actions`` (default;
  beyond the paper) every update is followed by clipping grasp coordinates to
  ``[-grasp_bound, grasp_bound]`` and displacements to ``[-max_displacement,
  max_displacement]``; without it the search moves every coordinate freely, as in the
  paper.
- Static (recompile when changed): ``n``, the model, ``mode``, ``num_instances``,
  ``max_iterations``, ``patience``, ``clip_actions``, and the speed switches
  ``check_every`` and ``grad_mode`` (keyword ``perf``, an ``emdjax.perf.PerfConfig``;
  None: ``perf.resolve()``; they do not change the plans).
  Everything else in ``PlanConfig`` is traced, so sweeping e.g. ``eta_plus`` does not
  recompile.
- The loss is a weighted sum of cost terms (``emdjax.plan.costs``; keyword
  ``costs``): the functions are static, weights and data traced. Without
  ``costs`` it is the paper's state matching for ``mode`` (weight 1: ``1.0 * x`` is
  exact, so the loss is the bare state-matching MSE to the bit).
- Every public function checks its arguments before it traces anything
  (``emdjax.plan.checks``). The FLOPs of a search are counted by
  ``emdjax.bench.flops.plan_flops``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from emdjax import perf as perf_lib
from emdjax.optim import irprop
from emdjax.plan import checks
from emdjax.plan import costs as costs_lib
from emdjax.plan.checks import ACTION_SIZE
from emdjax.plan.config import PlanConfig


class PlanResult(NamedTuple):
  """The outcome of one plan search.

  Attributes:
    plan: [n, 6] the best plan found (lowest loss over all instances).
    loss: [] its planning loss (latent or voxel MSE, per ``config.mode``).
    predicted: voxels [X, Y, Z] float, ``D(M^n(E(start), plan))``.
    losses: [I, max_iterations] each instance's loss per iteration; NaN after the
      search stopped.
    instance_plans: [I, n, 6] each instance's best plan.
    instance_losses: [I] each instance's best loss.
    iterations: [] int32, iterations run (loss evaluations per instance).
  """

  plan: jax.Array
  loss: jax.Array
  predicted: jax.Array
  losses: jax.Array
  instance_plans: jax.Array
  instance_losses: jax.Array
  iterations: jax.Array


class AutoPlanResult(NamedTuple):
  """The outcome of ``plan_auto``: the best plan over lengths 1..max_n.

  Attributes:
    length: [] int32, the chosen plan length ``k``.
    plan: [max_n, 6]; rows ``>= k`` are NaN (execute ``plan[:k]``).
    loss: [] the planning loss of the chosen plan.
    score: [] ``loss + length_penalty * k``, the minimised quantity.
    predicted: voxels [X, Y, Z], ``D(M^k(E(start), plan[:k]))``.
    length_losses: [max_n] best loss found for each length 1..max_n.
    length_plans: [max_n, max_n, 6] best plan of each length (NaN-padded rows).
    losses: [max_n, I, max_iterations] per-iteration losses per length and
      instance (NaN after the stop).
    iterations: [] int32, iterations run.
  """

  length: jax.Array
  plan: jax.Array
  loss: jax.Array
  score: jax.Array
  predicted: jax.Array
  length_losses: jax.Array
  length_plans: jax.Array
  losses: jax.Array
  iterations: jax.Array


class _Static(NamedTuple):
  mode: str
  max_iterations: int
  patience: int
  check_every: int
  terms: tuple = ()  # the cost functions (static); their weights and data are traced
  grad_mode: str = "reverse"
  clip_actions: bool = True


def _static(config: PlanConfig, terms: tuple = (),
            perf: perf_lib.PerfConfig | None = None) -> _Static:
  perf = perf_lib.or_resolve(perf)
  return _Static(config.mode, config.max_iterations, config.patience, perf.check_every,
                 terms, perf.grad_mode, config.clip_actions)


def value_and_forward_grad(fun: Callable) -> Callable:
  """``jax.value_and_grad(fun)`` by forward mode, for a scalar ``fun(x, *args)``.

  One ``jax.jvp`` per element of ``x`` (its standard basis), vmapped: the primal
  computation does not depend on the tangent, so it runs once, and every linear
  operation runs on the stacked tangents as one batched operation. For the plan
  search (``x`` = a plan of 6 n numbers) that turns the backward pass into 6 n extra
  rows of the forward GEMMs.
  """

  def vg(x, *args):
    basis = jnp.eye(x.size, dtype=x.dtype).reshape((x.size,) + x.shape)
    push = lambda t: jax.jvp(lambda y: fun(y, *args), (x,), (t,))
    value, tangents = jax.vmap(push, out_axes=(None, 0))(basis)
    return value, tangents.reshape(x.shape).astype(x.dtype)

  return vg


def _cost_parts(costs, mode: str) -> tuple[tuple, tuple]:
  """(static functions, traced (weight, data)) of ``costs`` (default: the paper's loss)."""
  costs = costs_lib.default_costs(mode) if costs is None else costs_lib.check_costs(costs)
  return costs_lib.split(costs)


def _hyper(config: PlanConfig) -> dict[str, float]:
  # Python floats are traced (weakly typed) jit arguments: changing them never recompiles.
  return {f: float(getattr(config, f)) for f in (
      "eta_plus", "eta_minus", "step_init", "step_min", "step_max", "grasp_range",
      "max_displacement", "one_hand_prob", "length_penalty", "grasp_bound",
      "stall_rtol")}


def _action_bounds(hyper: dict, clip: bool) -> jax.Array:
  """[6] upper bounds of ``(g1x, g1y, g2x, g2y, dx, dy)`` (+inf without clipping)."""
  if not clip:
    return jnp.full((6,), jnp.inf, jnp.float32)
  g, d = hyper["grasp_bound"], hyper["max_displacement"]
  return jnp.asarray([g, g, g, g, d, d], jnp.float32)


# ----------------------------------------------------------------------------- core


def _draw_plans(key: jax.Array, n: int, num: int, hyper: dict) -> jax.Array:
  k_g1, k_g2, k_d, k_hand = jax.random.split(key, 4)
  r, d = hyper["grasp_range"], hyper["max_displacement"]
  g1 = jax.random.uniform(k_g1, (num, n, 2), jnp.float32, -1.0, 1.0) * r
  g2 = jax.random.uniform(k_g2, (num, n, 2), jnp.float32, -1.0, 1.0) * r
  one_hand = jax.random.uniform(k_hand, (num, n, 1)) < hyper["one_hand_prob"]
  g2 = jnp.where(one_hand, g1, g2)
  disp = jax.random.uniform(k_d, (num, n, 2), jnp.float32, -1.0, 1.0) * d
  return jnp.concatenate([g1, g2, disp], axis=-1)


def _rollout(model, params, latent, actions, length=None):
  """M applied along ``actions [n, 6]``; with ``length``, steps >= length are identity."""
  for t in range(actions.shape[0]):
    nxt = model.manipulate(params, latent, actions[t])
    latent = nxt if length is None else jnp.where(t < length, nxt, latent)
  return latent


class _Task(NamedTuple):
  start: jax.Array
  goal: jax.Array
  start_latent: jax.Array
  goal_latent: jax.Array


def _task(model, params, start, goal) -> _Task:
  # E(goal) is only read by the latent-matching term; XLA drops it when unused.
  return _Task(start, goal, model.encode(params, start), model.encode(params, goal))


def _objective(model, params, task: _Task, cost_args, terms, actions, length=None):
  """The planning loss ``sum_k w_k term_k`` of one plan (``length``: steps used)."""
  latent = _rollout(model, params, task.start_latent, actions, length)
  steps = None if length is None else (jnp.arange(actions.shape[0]) < length)
  ctx = costs_lib.Context(actions, latent, task.start, task.goal,
                          start_latent=task.start_latent, goal_latent=task.goal_latent,
                          decode=functools.partial(model.decode, params), steps=steps)
  return costs_lib.total(terms, cost_args, ctx)


def _search(model, params, task, cost_args, init_plans, lengths, hyper, static):
  """The vmapped iRprop- search of Algorithm 1 from ``init_plans [I, n, 6]``.

  ``lengths`` is None (every instance uses all n steps) or [I] int32 (instance i's
  loss uses the latent after ``lengths[i]`` steps; later actions get zero gradient
  and therefore never move).
  """
  num = init_plans.shape[0]
  tx = irprop.scale_by_irprop_minus(
      eta_plus=hyper["eta_plus"], eta_minus=hyper["eta_minus"],
      step_init=hyper["step_init"], step_min=hyper["step_min"],
      step_max=hyper["step_max"])

  def objective(actions, length):
    return _objective(model, params, task, cost_args, static.terms, actions, length)

  grad_fn = (value_and_forward_grad if static.grad_mode == "forward"
             else jax.value_and_grad)
  value_and_grad = jax.vmap(grad_fn(objective), in_axes=(0, None if lengths is None else 0))
  bound = _action_bounds(hyper, static.clip_actions).astype(init_plans.dtype)

  class Carry(NamedTuple):
    it: jax.Array
    plans: jax.Array
    opt_state: Any
    best_loss: jax.Array
    best_plans: jax.Array
    stagnant: jax.Array
    reset_loss: jax.Array  # the loss at the instance's last reset of ``stagnant``
    losses: jax.Array

  def active(c: Carry):
    return (c.it < static.max_iterations) & jnp.any(c.stagnant < static.patience)

  def iteration(c: Carry):
    loss, grad = value_and_grad(c.plans, lengths)
    loss = loss.astype(jnp.float32)
    improved = loss < c.best_loss  # False for NaN: a diverged instance just stagnates
    # With stall_rtol = 0 (the paper's rule) progress == improved and reset_loss ==
    # best_loss; inf * (1 - rtol) = inf, so the first finite loss always resets.
    progress = loss < c.reset_loss * (1.0 - hyper["stall_rtol"])
    updates, opt_state = tx.update(grad, c.opt_state)
    return Carry(
        it=c.it + 1,
        plans=jnp.clip(c.plans + updates, -bound, bound),
        opt_state=opt_state,
        best_loss=jnp.where(improved, loss, c.best_loss),
        best_plans=jnp.where(improved[:, None, None], c.plans, c.best_plans),
        stagnant=jnp.where(progress, 0, c.stagnant + 1),
        reset_loss=jnp.where(progress, loss, c.reset_loss),
        losses=jax.lax.dynamic_update_index_in_dim(c.losses, loss, c.it, axis=1))

  def body(c: Carry):
    # check_every iterations per loop trip: every trip evaluates the stop condition on
    # the device and hands it to the host, so fewer trips save that latency; an
    # iteration after the stop within a trip is computed but discarded, so results do
    # not depend on check_every.
    c = iteration(c)
    for _ in range(static.check_every - 1):
      on = active(c)
      c = jax.tree.map(functools.partial(jnp.where, on), iteration(c), c)
    return c

  init = Carry(
      it=jnp.zeros((), jnp.int32),
      plans=init_plans,
      opt_state=tx.init(init_plans),
      best_loss=jnp.full((num,), jnp.inf, jnp.float32),
      best_plans=init_plans,
      stagnant=jnp.zeros((num,), jnp.int32),
      reset_loss=jnp.full((num,), jnp.inf, jnp.float32),
      losses=jnp.full((num, static.max_iterations), jnp.nan, jnp.float32))
  out = jax.lax.while_loop(active, body, init)
  return out.best_plans, out.best_loss, out.losses, out.it


def _prepared(model, params):
  """``model.prepare(params)`` where the model has one (``emd.prepare``: M's kernels
  stacked once, outside the search loop, instead of in every iteration)."""
  prepare = getattr(model, "prepare", None)
  return params if prepare is None else prepare(params)


def _plan_impl(model, params, start, goal, key, init_plans, hyper, cost_args, n, num, static):
  params = _prepared(model, params)
  task = _task(model, params, start, goal)
  if init_plans is None:
    init_plans = _draw_plans(key, n, num, hyper)
  best_plans, best_loss, losses, it = _search(
      model, params, task, cost_args, init_plans, None, hyper, static)
  best = jnp.argmin(best_loss)
  plan = best_plans[best]
  predicted = model.decode(params, _rollout(model, params, task.start_latent, plan))
  return PlanResult(plan=plan, loss=best_loss[best], predicted=predicted, losses=losses,
                    instance_plans=best_plans, instance_losses=best_loss, iterations=it)


_plan_jit = jax.jit(_plan_impl, static_argnames=("model", "n", "num", "static"))


@functools.partial(jax.jit, static_argnames=("model", "n", "num", "static"))
def _plan_batch_jit(model, params, starts, goals, keys, hyper, cost_args, n, num, static,
                    warm=None):
  def one(start, goal, key, warm_plan):
    init = None
    if warm_plan is not None:  # instance 0 starts from it, the others as drawn
      init = _draw_plans(key, n, num, hyper).at[0].set(warm_plan)
    return _plan_impl(model, params, start, goal, key, init, hyper, cost_args, n, num, static)
  return jax.vmap(one)(starts, goals, keys, warm)


@functools.partial(jax.jit, static_argnames=("model", "max_n", "num", "static"))
def _plan_auto_jit(model, params, start, goal, key, hyper, cost_args, max_n, num, static):
  params = _prepared(model, params)
  task = _task(model, params, start, goal)
  keys = jax.random.split(key, max_n)
  init = jax.vmap(lambda k: _draw_plans(k, max_n, num, hyper))(keys)  # [max_n, I, max_n, 6]
  lengths = jnp.repeat(jnp.arange(1, max_n + 1, dtype=jnp.int32), num)
  best_plans, best_loss, losses, it = _search(
      model, params, task, cost_args, init.reshape(max_n * num, max_n, ACTION_SIZE),
      lengths, hyper, static)
  best_plans = best_plans.reshape(max_n, num, max_n, ACTION_SIZE)
  best_loss = best_loss.reshape(max_n, num)
  pick = jnp.argmin(best_loss, axis=1)  # best instance per length
  length_plans = jnp.take_along_axis(best_plans, pick[:, None, None, None], axis=1)[:, 0]
  length_losses = jnp.take_along_axis(best_loss, pick[:, None], axis=1)[:, 0]
  steps = jnp.arange(1, max_n + 1, dtype=jnp.int32)
  scores = length_losses + hyper["length_penalty"] * steps
  k = jnp.argmin(scores)
  length = steps[k]
  plan = length_plans[k]
  predicted = model.decode(params, _rollout(model, params, task.start_latent, plan, length))
  pad = jnp.arange(max_n)[None, :, None] >= steps[:, None, None]
  length_plans = jnp.where(pad, jnp.nan, length_plans)
  return AutoPlanResult(
      length=length, plan=length_plans[k], loss=length_losses[k], score=scores[k],
      predicted=predicted, length_losses=length_losses, length_plans=length_plans,
      losses=losses.reshape(max_n, num, -1), iterations=it)


@functools.partial(jax.jit, static_argnames=("model",))
def _predict_jit(model, params, start, actions):
  latent = model.encode(params, start)
  out = []
  for t in range(actions.shape[0]):
    latent = model.manipulate(params, latent, actions[t])
    out.append(model.decode(params, latent))
  return jnp.stack(out)


# ------------------------------------------------------------------------ public API


def initial_plans(key: jax.Array, n: int, config: PlanConfig = PlanConfig()) -> jax.Array:
  """Random initial plans from the data's action distribution.

  Args:
    key: PRNG key.
    n: plan length (>= 1).
    config: ``grasp_range``, ``max_displacement``, ``one_hand_prob`` and
      ``num_instances`` are used.

  Returns:
    [num_instances, n, 6] float32 plans: ``g1, g2 ~ U[-r, r]^2`` (``g2 = g1`` with
    probability ``one_hand_prob``), ``d ~ U[-d_max, d_max]^2``.
  """
  n = checks.check_n(n)
  checks.check_config(config)
  key = checks.check_key(key, None)
  return _draw_plans(key, n, config.num_instances, _hyper(config))


def plan(model, params, start_voxels: jax.typing.ArrayLike,
         goal_voxels: jax.typing.ArrayLike, n: int, key: jax.Array,
         config: PlanConfig = PlanConfig(), *,
         init_plans: jax.typing.ArrayLike | None = None,
         costs: Sequence[costs_lib.Cost] | None = None,
         perf: perf_lib.PerfConfig | None = None) -> PlanResult:
  """An n-step plan from ``start_voxels`` to ``goal_voxels`` (Algorithm 1).

  One jitted program (compiled once per model, ``n``, instance count and the static
  config fields). Callable inside a user's ``jax.jit``: shapes are checked while
  tracing, but the non-finite check on the voxel values only runs when they are
  concrete (eager calls), never under a trace.

  Args:
    model: an ``emdjax.model.emd.Model`` (``encode``, ``manipulate``, ``decode``
      with their config bound); static, so it must be hashable.
    params: the model's parameter pytree.
    start_voxels: [X, Y, Z] current state (binary; bool/int/float).
    goal_voxels: [X, Y, Z] goal state.
    n: plan length, a Python int >= 1 (static).
    key: PRNG key for the initial plans (unused when ``init_plans`` is given).
    config: search settings.
    init_plans: optional [I, n, 6] initial plans replacing the random draw (e.g. a
      warm start from a previous plan); I then overrides ``config.num_instances``.
    costs: optional tuple of ``emdjax.plan.costs.Cost`` terms whose weighted sum is
      the planning loss (default: the paper's state matching for ``config.mode``,
      ``costs.default_costs``). The set of term functions is static; weights and
      data are traced (changing them does not recompile). ``goal_voxels`` is passed
      to the terms as ``ctx.goal`` (a region goal may pass any voxels of the shape).
    perf: ``check_every`` and ``grad_mode`` (``emdjax.perf.PerfConfig``; None:
      ``perf.resolve()``); static, the same plans either way.

  Returns:
    ``PlanResult``: best ``plan [n, 6]``, its ``loss``, ``predicted`` voxels, the
    per-iteration ``losses [I, max_iterations]`` (NaN after the stop), every
    instance's best plan and loss, and the number of ``iterations`` run.

  Raises:
    ValueError: naming the bad argument, for voxels of the wrong rank, shape (vs.
      each other and vs. the model's decoder output) or dtype, non-finite concrete
      voxels, ``n < 1``, a bad key, a params pytree that does not fit the model, or
      bad ``init_plans`` or ``costs``.
  """
  n = checks.check_n(n)
  checks.check_task(model, params, start_voxels, goal_voxels, config)
  key = checks.check_key(key, None)
  terms, cost_args = _cost_parts(costs, config.mode)
  num = config.num_instances
  if init_plans is not None:
    init_plans = checks.check_init_plans(init_plans, n)
    num = init_plans.shape[0]
  return _plan_jit(model, params, checks.as_voxels(start_voxels),
                   checks.as_voxels(goal_voxels), key, init_plans, _hyper(config),
                   cost_args, n=n, num=num, static=_static(config, terms, perf))


def plan_batch(model, params, start_voxels: jax.typing.ArrayLike,
               goal_voxels: jax.typing.ArrayLike, n: int, keys: jax.Array,
               config: PlanConfig = PlanConfig(), *,
               costs: Sequence[costs_lib.Cost] | None = None,
               warm_plans: jax.typing.ArrayLike | None = None,
               perf: perf_lib.PerfConfig | None = None) -> PlanResult:
  """``plan`` for B tasks in one jitted call (``jit(vmap(plan))``).

  Args:
    model, params, n, config, perf: as in ``plan``.
    start_voxels: [B, X, Y, Z].
    goal_voxels: [B, X, Y, Z].
    keys: [B] PRNG keys (or [B, 2] uint32 raw keys), one per task.
    costs: as in ``plan``; the same terms, weights and data for every task.
    warm_plans: optional [B, n, 6]: task b's search instance 0 starts from
      ``warm_plans[b]`` instead of its random draw (the other instances draw as
      without it), e.g. the unexecuted rest of the previous round's plan in closed
      loop (``PlanConfig.warm_start``). Beyond the paper.

  Returns:
    ``PlanResult`` with a leading batch axis B on every field. Every task keeps its
    own early stop (``iterations[b]``), but the batch runs until the last task stops.

  Raises:
    ValueError: as ``plan`` (argument names ``starts``, ``goals``, ``keys``).
  """
  n = checks.check_n(n)
  s = checks.check_task(model, params, start_voxels, goal_voxels, config, batched=True)
  keys = checks.check_key(keys, s.shape[0])
  terms, cost_args = _cost_parts(costs, config.mode)
  if warm_plans is not None:
    warm_plans = checks.check_warm_plans(warm_plans, s.shape[0], n)
  return _plan_batch_jit(model, params, checks.as_voxels(start_voxels),
                         checks.as_voxels(goal_voxels), keys, _hyper(config), cost_args,
                         n=n, num=config.num_instances,
                         static=_static(config, terms, perf), warm=warm_plans)


def start_losses(model, params, start_voxels: jax.typing.ArrayLike,
                 goal_voxels: jax.typing.ArrayLike,
                 config: PlanConfig = PlanConfig()) -> jax.Array:
  """[B] the paper's planning loss (``config.mode``) of the empty plan: each start
  state scored against its goal as the search scores a plan (``E M^0 [D]``), the
  level a search has to improve on.

  Args:
    model, params, config: as in ``plan``.
    start_voxels, goal_voxels: [B, X, Y, Z].

  Raises:
    ValueError: as ``plan_batch``.
  """
  checks.check_task(model, params, start_voxels, goal_voxels, config, batched=True)
  terms, cost_args = _cost_parts(None, config.mode)
  return _start_losses_jit(model, params, checks.as_voxels(start_voxels),
                           checks.as_voxels(goal_voxels), cost_args, terms=terms)


@functools.partial(jax.jit, static_argnames=("model", "terms"))
def _start_losses_jit(model, params, starts, goals, cost_args, terms):
  def one(start, goal):
    return _objective(model, params, _task(model, params, start, goal), cost_args, terms,
                      jnp.zeros((0, ACTION_SIZE), jnp.float32))
  return jax.vmap(one)(starts, goals)


def plan_auto(model, params, start_voxels: jax.typing.ArrayLike,
              goal_voxels: jax.typing.ArrayLike, max_n: int, key: jax.Array,
              config: PlanConfig = PlanConfig(), *,
              costs: Sequence[costs_lib.Cost] | None = None,
              perf: perf_lib.PerfConfig | None = None) -> AutoPlanResult:
  """A plan of unknown length: searches lengths 1..max_n at once (paper, Future Work).

  Runs ``num_instances`` searches for every length ``k`` side by side in one
  ``while_loop`` (all as ``max_n``-step plans whose loss reads the latent after
  ``k`` steps, so unused actions get zero gradient and never move), and picks

    k* = argmin_k  best_loss_k + config.length_penalty * k

  ``length_penalty`` is in the units of the planning loss (latent or voxel MSE).
  The search stops once every instance of every length is stagnant. Costs about
  ``max_n`` times a single ``max_n``-step search.

  Args:
    model, params, start_voxels, goal_voxels, key, config, perf: as in ``plan``.
    max_n: the longest plan considered (static, >= 1).
    costs: as in ``plan``; terms see ``ctx.steps`` (1 for the used steps), and the
      constraint terms ignore unused steps.

  Returns:
    ``AutoPlanResult``; execute ``result.plan[:result.length]``.
  """
  max_n = checks.check_n(max_n, "max_n")
  checks.check_task(model, params, start_voxels, goal_voxels, config)
  key = checks.check_key(key, None)
  terms, cost_args = _cost_parts(costs, config.mode)
  return _plan_auto_jit(model, params, checks.as_voxels(start_voxels),
                        checks.as_voxels(goal_voxels), key, _hyper(config), cost_args,
                        max_n=max_n, num=config.num_instances,
                        static=_static(config, terms, perf))


def predict(model, params, start_voxels: jax.typing.ArrayLike,
            actions: jax.typing.ArrayLike) -> jax.Array:
  """The model's expected states along a plan: ``D(M^t(E(start), actions[:t]))``.

  Args:
    model, params: as in ``plan``.
    start_voxels: [X, Y, Z].
    actions: [n, 6].

  Returns:
    [n, X, Y, Z] float voxels, entry ``t`` the predicted state after step ``t + 1``.
  """
  checks.check_prediction(model, params, start_voxels, actions)
  return _predict_jit(model, params, checks.as_voxels(start_voxels),
                      jnp.asarray(actions, jnp.float32))


__all__ = [
    "AutoPlanResult", "PlanResult", "initial_plans", "plan", "plan_auto", "plan_batch",
    "predict",
]
