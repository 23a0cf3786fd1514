"""Tests of the iRprop- plan search on small hand-built differentiable models."""

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from emdjax import perf
from emdjax.bench import flops
from emdjax.model.config import ModelConfig
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig

from conftest import TINY_MODEL

VOX = (32, 32, 16)
L = 16  # toy latent size


# M(c, a) = R c + tanh(A a): injective in a (A has full column rank), and for n = 2 the
# map (a1, a2) -> R^2 c + R f(a1) + f(a2) is injective too (16 equations, 12 unknowns).
_manipulate = toys.affine_tanh


def _frozen(params, latent, action):
  # Ignores the action: no plan can improve on the first one.
  del action
  return params["R"] @ latent


MODEL = toys.latent_in_voxels(L, VOX)
FROZEN = toys.latent_in_voxels(L, VOX, _frozen)


def _params(seed=0):
  rng = np.random.default_rng(seed)
  q, _ = np.linalg.qr(rng.normal(size=(L, L)))
  return {"A": jnp.asarray(0.3 * rng.normal(size=(L, 6)), jnp.float32),
          "R": jnp.asarray(0.9 * q, jnp.float32)}


PARAMS = _params()


def _true_actions(seed, n):
  rng = np.random.default_rng(100 + seed)
  g = rng.uniform(-0.6, 0.6, size=(n, 4))
  d = rng.uniform(-1.2, 1.2, size=(n, 2))
  return np.concatenate([g, d], axis=1).astype(np.float32)


def _task(seed, actions, params=PARAMS):
  """Start voxels with a random latent, and the goal voxels ``actions`` lead to."""
  rng = np.random.default_rng(seed)
  start = np.zeros(VOX, np.float32)
  start.reshape(-1)[:L] = rng.uniform(-0.5, 0.5, L)
  latent = jnp.asarray(start.reshape(-1)[:L])
  for a in actions:
    latent = _manipulate(params, latent, jnp.asarray(a))
  goal = start.copy()
  goal.reshape(-1)[:L] = np.asarray(latent)
  return start, goal


CFG = PlanConfig()
FAST = PlanConfig(max_iterations=30, patience=10, num_instances=4)


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_known_actions(n, seed):
  true = _true_actions(seed, n)
  start, goal = _task(seed, true)
  r = planner.plan(MODEL, PARAMS, start, goal, n, jax.random.key(seed), CFG)
  assert r.plan.shape == (n, 6) and r.predicted.shape == VOX
  assert float(r.loss) < 1e-6
  # n = 2 is the less well-conditioned map: within 100 iterations a loss below 1e-6
  # leaves up to ~7e-3 of play in the plan (either clip_actions setting).
  np.testing.assert_allclose(r.plan, true, atol=5e-3 if n == 1 else 1e-2)
  np.testing.assert_allclose(r.predicted, goal, atol=1e-3 if n == 1 else 3e-3)
  # The random starts were far from the answer.
  init = planner.initial_plans(jax.random.key(seed), n, CFG)
  assert np.abs(np.asarray(init) - true).max() > 0.3


def test_clip_actions_keeps_the_search_in_the_data_domain():
  # The goal needs grasps at 1.3 and displacements of 2.0: outside the clipped box.
  true = np.array([[1.3, -1.3, 1.3, 1.3, 2.0, -2.0]], np.float32)
  start, goal = _task(5, true)
  clipped = planner.plan(MODEL, PARAMS, start, goal, 1, jax.random.key(5), CFG)
  free = planner.plan(MODEL, PARAMS, start, goal, 1, jax.random.key(5),
                      dataclasses.replace(CFG, clip_actions=False))
  p = np.asarray(clipped.plan)
  assert np.abs(p[:, :4]).max() <= CFG.grasp_bound + 1e-6
  assert np.abs(p[:, 4:]).max() <= CFG.max_displacement + 1e-6
  # The optimum lies outside, so the clipped plan ends on the box's faces (here both
  # displacements and a grasp coordinate)...
  np.testing.assert_allclose(np.abs(p[0, 4:]), CFG.max_displacement, atol=1e-6)
  assert np.isclose(np.abs(p[0, :4]), CFG.grasp_bound, atol=1e-6).any()
  # ... while the paper's free search leaves the box and finds the true action.
  np.testing.assert_allclose(free.plan, true, atol=1e-3)
  assert float(free.loss) < 1e-6 < float(clipped.loss)


def test_clip_config_is_checked():
  with pytest.raises(ValueError, match="grasp_bound"):
    PlanConfig(grasp_range=1.2)
  with pytest.raises(ValueError, match="clip_actions"):
    PlanConfig(clip_actions="no")


def test_voxel_mode_recovers_known_actions():
  true = _true_actions(3, 2)
  start, goal = _task(3, true)
  r = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(3),
                   dataclasses.replace(CFG, mode="voxel"))
  np.testing.assert_allclose(r.plan, true, atol=5e-3)
  assert float(r.loss) < 1e-8  # voxel MSE = latent MSE * L / 16384 here


def test_result_fields_consistent():
  start, goal = _task(0, _true_actions(0, 2))
  r = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(0), FAST)
  it = int(r.iterations)
  assert r.losses.shape == (FAST.num_instances, FAST.max_iterations)
  assert r.instance_plans.shape == (FAST.num_instances, 2, 6)
  assert np.isfinite(np.asarray(r.losses[:, :it])).all()
  assert np.isnan(np.asarray(r.losses[:, it:])).all()
  np.testing.assert_allclose(r.instance_losses, np.nanmin(np.asarray(r.losses), axis=1))
  assert float(r.loss) == float(np.min(r.instance_losses))
  # The reported loss is the true loss of the returned plan.
  pred = planner.predict(MODEL, PARAMS, start, r.plan)[-1]
  np.testing.assert_allclose(float(r.loss), np.mean((pred.reshape(-1)[:L] -
                                                     goal.reshape(-1)[:L]) ** 2), rtol=1e-4)


def test_vmap_over_instances_equals_separate_runs():
  # No early stop, so each instance runs the same iterations alone and side by side.
  cfg = PlanConfig(max_iterations=40, patience=40)
  start, goal = _task(5, _true_actions(5, 2))
  init = planner.initial_plans(jax.random.key(5), 2, dataclasses.replace(cfg, num_instances=3))
  together = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(0), cfg,
                          init_plans=init)
  for i in range(3):
    alone = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(0), cfg,
                         init_plans=init[i:i + 1])
    np.testing.assert_allclose(alone.losses[0], together.losses[i], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(alone.instance_plans[0], together.instance_plans[i], atol=1e-5)


def test_early_stopping_triggers():
  start, goal = _task(0, _true_actions(0, 1))
  cfg = PlanConfig(max_iterations=100, patience=7)
  r = planner.plan(FROZEN, PARAMS, start, goal, 1, jax.random.key(0), cfg)
  # Iteration 0 sets the best; 7 more without improvement stop the search.
  assert int(r.iterations) == cfg.patience + 1
  assert np.isnan(np.asarray(r.losses[:, cfg.patience + 1:])).all()
  init = planner.initial_plans(jax.random.key(0), 1, cfg)
  np.testing.assert_array_equal(r.instance_plans, init)  # zero gradient: nothing moved
  # A model that keeps improving runs to max_iterations.
  r = planner.plan(MODEL, PARAMS, start, goal, 1, jax.random.key(0), cfg)
  assert int(r.iterations) == cfg.max_iterations


def _stop_iteration(losses, patience, rtol, max_iterations):
  """The iteration count the stop rule gives for recorded losses [num, T], in numpy."""
  num = losses.shape[0]
  stagnant, reset = np.zeros(num, int), np.full(num, np.inf)
  for t in range(max_iterations):
    progress = losses[:, t] < reset * (1 - rtol)
    stagnant = np.where(progress, 0, stagnant + 1)
    reset = np.where(progress, losses[:, t], reset)
    if (stagnant >= patience).all():
      return t + 1
  return max_iterations


def test_stall_rtol_stops_slow_progress_and_keeps_the_best():
  start, goal = _task(3, _true_actions(3, 2))
  # Off the reachable set (16 equations, 12 unknowns): the loss levels off above 0, so
  # its relative progress fades, while each iteration still lowers it a little.
  goal = goal.copy()
  goal.reshape(-1)[:L] += 0.05 * np.random.default_rng(3).normal(size=L).astype(np.float32)
  base = PlanConfig(max_iterations=100, patience=6, num_instances=4)
  paper = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(3), base)
  assert int(paper.iterations) == 100  # MODEL keeps improving: the paper's rule never stops
  for rtol in (0.02, 0.1):
    r = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(3),
                     dataclasses.replace(base, stall_rtol=rtol))
    losses = np.asarray(r.losses, np.float64)
    it = int(r.iterations)
    assert it < 100, rtol
    # Same iterations as the paper's search up to the stop (the rule moves only the stop).
    np.testing.assert_array_equal(losses[:, :it], np.asarray(paper.losses)[:, :it])
    assert np.isnan(losses[:, it:]).all()
    assert it == _stop_iteration(np.nan_to_num(losses, nan=np.inf), 6, rtol, 100)
    # The best plan is kept at every lower loss, not only at a reset.
    np.testing.assert_allclose(r.instance_losses, np.nanmin(losses, axis=1), rtol=1e-6)
  # rtol 0 is the paper's rule, through the same code path.
  assert _stop_iteration(np.asarray(paper.losses, np.float64), 6, 0.0, 100) == 100


@pytest.mark.parametrize("model", [MODEL, FROZEN])
def test_check_every_does_not_change_results(model):
  start, goal = _task(1, _true_actions(1, 2))
  cfg = PlanConfig(max_iterations=30, patience=5, num_instances=3)
  one = planner.plan(model, PARAMS, start, goal, 2, jax.random.key(1), cfg)
  four = planner.plan(model, PARAMS, start, goal, 2, jax.random.key(1), cfg,
                      perf=perf.resolve(check_every=4))
  assert int(one.iterations) == int(four.iterations)
  np.testing.assert_array_equal(one.losses, four.losses)
  np.testing.assert_array_equal(one.instance_plans, four.instance_plans)


def test_same_key_same_plan_and_keys_differ():
  start, goal = _task(2, _true_actions(2, 2))
  a = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(7), FAST)
  b = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(7), FAST)
  c = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(8), FAST)
  np.testing.assert_array_equal(a.plan, b.plan)
  np.testing.assert_array_equal(a.losses, b.losses)
  assert not np.array_equal(a.instance_plans, c.instance_plans)
  # Raw uint32 keys work too.
  d = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.PRNGKey(7), FAST)
  assert d.plan.shape == (2, 6)


def test_initial_plan_distribution():
  cfg = PlanConfig(num_instances=4000, grasp_range=0.5, max_displacement=1.0)
  p = np.asarray(planner.initial_plans(jax.random.key(0), 1, cfg))[:, 0]
  assert p.shape == (4000, 6)
  assert np.abs(p[:, :4]).max() <= 0.5 and np.abs(p[:, 4:]).max() <= 1.0
  one_hand = np.all(p[:, 0:2] == p[:, 2:4], axis=1)
  assert 0.45 < one_hand.mean() < 0.55
  assert np.abs(p[:, 4:]).mean() == pytest.approx(0.5, abs=0.03)


def test_plan_inside_user_jit_and_no_recompile():
  true = _true_actions(4, 1)
  start, goal = _task(4, true)
  eager = planner.plan(MODEL, PARAMS, start, goal, 1, jax.random.key(4), CFG)

  @jax.jit
  def user(params, s, g, key):
    r = planner.plan(MODEL, params, s, g, 1, key, CFG)
    return r.plan, r.loss

  p, loss = user(PARAMS, jnp.asarray(start), jnp.asarray(goal), jax.random.key(4))
  np.testing.assert_allclose(p, eager.plan, atol=1e-5)
  np.testing.assert_allclose(loss, eager.loss, atol=1e-8)
  # New tasks and traced hyperparameters reuse the compiled program.
  before = planner._plan_jit._cache_size()
  s2, g2 = _task(9, _true_actions(9, 1))
  planner.plan(MODEL, PARAMS, s2, g2, 1, jax.random.key(1), CFG)
  planner.plan(MODEL, PARAMS, s2, g2, 1, jax.random.key(1),
               dataclasses.replace(CFG, eta_plus=1.2, step_init=0.05, length_penalty=0.3))
  assert planner._plan_jit._cache_size() == before


def test_plan_batch_equals_plan():
  tasks = [_task(s, _true_actions(s, 2)) for s in range(3)]
  starts = np.stack([t[0] for t in tasks])
  goals = np.stack([t[1] for t in tasks])
  keys = jax.random.split(jax.random.key(0), 3)
  batch = planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST)
  assert batch.plan.shape == (3, 2, 6) and batch.predicted.shape == (3,) + VOX
  for b in range(3):
    one = planner.plan(MODEL, PARAMS, starts[b], goals[b], 2, keys[b], FAST)
    np.testing.assert_allclose(batch.plan[b], one.plan, atol=1e-4)
    np.testing.assert_allclose(batch.losses[b], one.losses, rtol=1e-4, atol=1e-9)
    assert int(batch.iterations[b]) == int(one.iterations)


@pytest.mark.parametrize("true_n", [1, 2])
def test_plan_auto_picks_the_length(true_n):
  true = _true_actions(6, true_n)
  start, goal = _task(6, true)
  cfg = dataclasses.replace(CFG, length_penalty=1e-4)
  r = planner.plan_auto(MODEL, PARAMS, start, goal, 3, jax.random.key(6), cfg)
  assert int(r.length) == true_n
  assert r.plan.shape == (3, 6) and r.length_losses.shape == (3,)
  np.testing.assert_allclose(r.plan[:true_n], true, atol=1e-2)
  assert np.isnan(np.asarray(r.plan[true_n:])).all()
  assert float(r.score) == pytest.approx(float(r.loss) + 1e-4 * true_n, rel=1e-5)
  if true_n == 2:
    assert float(r.length_losses[0]) > 1e-3  # one step cannot reach this goal
  np.testing.assert_allclose(r.predicted, goal, atol=2e-2)


def test_predict_shapes():
  start, _ = _task(0, [])
  out = planner.predict(MODEL, PARAMS, start, _true_actions(0, 3))
  assert out.shape == (3,) + VOX


def test_plan_flops_formula():
  f = flops.plan_flops(ModelConfig(), 3, CFG)
  sizes = flops.manipulator_sizes(ModelConfig())
  assert sizes[0] == (518, 1024) and sizes[-1] == (1030, 512) and len(sizes) == 9
  s = 518 * 1024 + 7 * 1030 * 1024 + 1030 * 512
  assert f.per_iteration == 10 * 3 * 4 * s
  enc, dec = flops.conv_flops(ModelConfig())
  assert f.setup == 2 * enc + 3 * 2 * s + dec
  assert f.max_total == f.setup + 100 * f.per_iteration
  v = flops.plan_flops([(4, 3), (3, 2)], 2, PlanConfig(mode="voxel", num_instances=1),
                       decoder_flops=10)
  assert v.per_iteration == 2 * 4 * 18 + 2 * 10
  with pytest.raises(ValueError, match="decoder_flops"):
    flops.plan_flops([(4, 3)], 1, PlanConfig(mode="voxel"))
  forward = perf.resolve(grad_mode="forward")
  fwd = flops.plan_flops(ModelConfig(), 3, CFG, perf=forward)
  assert fwd.per_iteration == 10 * 19 * 3 * 2 * s and fwd.setup == f.setup
  vf = flops.plan_flops([(4, 3), (3, 2)], 2, PlanConfig(mode="voxel", num_instances=1),
                        decoder_flops=10, perf=forward)
  assert vf.per_iteration == 13 * (2 * 2 * 18 + 10)


def test_forward_grad_equals_reverse_grad():
  # A non-linear scalar function of a [n, 6] plan, with an extra argument.
  def fun(x, scale):
    w = jnp.asarray(np.random.default_rng(0).normal(size=(6, 5)), x.dtype)
    return scale * jnp.sum(jnp.tanh(x @ w) ** 2) + jnp.sum(jnp.sin(x))

  with jax.enable_x64(True):
    x = jnp.asarray(np.random.default_rng(1).normal(size=(3, 6)), jnp.float64)
    v_rev, g_rev = jax.value_and_grad(fun)(x, 0.7)
    v_fwd, g_fwd = planner.value_and_forward_grad(fun)(x, 0.7)
    assert g_fwd.shape == x.shape and g_fwd.dtype == x.dtype
    np.testing.assert_allclose(v_fwd, v_rev, rtol=1e-14)
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("mode", ["latent", "voxel"])
def test_forward_grad_mode_gives_the_same_plans(mode):
  # Through the toy model (tanh, and the straight-through discretization of
  # layers.discretize on the latent) both gradient modes make the same iRprop- moves:
  # only the gradient's sign is used, and the two agree to float32 rounding.
  true = _true_actions(4, 2)
  start, goal = _task(4, true)
  cfg = PlanConfig(max_iterations=40, patience=40, num_instances=3, mode=mode)
  rev = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(4), cfg)
  fwd = planner.plan(MODEL, PARAMS, start, goal, 2, jax.random.key(4), cfg,
                     perf=perf.resolve(grad_mode="forward"))
  assert int(fwd.iterations) == int(rev.iterations)
  np.testing.assert_allclose(fwd.losses, rev.losses, rtol=1e-4, atol=1e-9)
  np.testing.assert_allclose(fwd.instance_plans, rev.instance_plans, atol=1e-5)
  with pytest.raises(ValueError, match="PerfConfig.grad_mode"):
    perf.resolve(grad_mode="backward")


def test_forward_grad_mode_in_plan_batch_and_plan_auto():
  fwd = perf.resolve(grad_mode="forward")
  tasks = [_task(s, _true_actions(s, 2)) for s in range(2)]
  starts, goals = np.stack([t[0] for t in tasks]), np.stack([t[1] for t in tasks])
  keys = jax.random.split(jax.random.key(0), 2)
  a = planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST)
  b = planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST, perf=fwd)
  np.testing.assert_allclose(b.plan, a.plan, atol=1e-4)
  np.testing.assert_array_equal(b.iterations, a.iterations)
  # plan_auto: the loss reads the latent after a traced length; unused steps get a
  # zero forward-mode gradient too, so their actions never move.
  start, goal = _task(6, _true_actions(6, 1))
  cfg = dataclasses.replace(CFG, length_penalty=1e-4)
  r = planner.plan_auto(MODEL, PARAMS, start, goal, 2, jax.random.key(6), cfg)
  f = planner.plan_auto(MODEL, PARAMS, start, goal, 2, jax.random.key(6), cfg, perf=fwd)
  assert int(f.length) == int(r.length) == 1
  np.testing.assert_allclose(f.plan[:1], r.plan[:1], atol=1e-4)
  np.testing.assert_allclose(f.length_losses, r.length_losses, rtol=1e-3, atol=1e-9)


def _real_model_task(seed):
  """The tests' tiny real E M D (discretization on), its parameters, random start and
  goal."""
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  cfg = TINY_MODEL
  rng = np.random.default_rng(seed)
  start = jnp.asarray(rng.random(cfg.voxel_shape) < 0.1, jnp.float32)
  goal = jnp.asarray(rng.random(cfg.voxel_shape) < 0.1, jnp.float32)
  return emd.make_model(cfg), emd.init(jax.random.key(0), cfg), start, goal


def test_forward_grad_mode_through_the_real_model():
  # The action gradient of the latent loss by forward mode equals reverse mode.
  model, params, vox, goal = _real_model_task(0)
  c0, cg = model.encode(params, vox), model.encode(params, goal)
  actions = planner.initial_plans(jax.random.key(1), 2, CFG)[0]

  def loss(a):
    c = c0
    for t in range(a.shape[0]):
      c = model.manipulate(params, c, a[t])
    return jnp.mean((c - cg) ** 2)

  v_rev, g_rev = jax.jit(jax.value_and_grad(loss))(actions)
  v_fwd, g_fwd = jax.jit(planner.value_and_forward_grad(loss))(actions)
  np.testing.assert_allclose(v_fwd, v_rev, rtol=1e-6)
  np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-3, atol=1e-7)
  assert float(jnp.abs(g_rev).max()) > 0


@pytest.mark.parametrize("mode", ["latent", "voxel"])
def test_real_model_plans_alike_with_and_without_prepared_params(mode):
  # The real model's planner stacks M's kernels and builds the decoder's GEMM weights
  # once (Model.prepare) before the search; a Model without prepare plans on the raw
  # parameters. Same search, in both modes (voxel mode decodes every iteration).
  model, params, start, goal = _real_model_task(1)
  pc = PlanConfig(max_iterations=12, patience=12, num_instances=3, mode=mode)
  fast = planner.plan(model, params, start, goal, 2, jax.random.key(2), pc)
  raw = planner.plan(model._replace(prepare=None), params, start, goal, 2,
                     jax.random.key(2), pc)
  assert int(fast.iterations) == int(raw.iterations) == 12
  np.testing.assert_allclose(fast.losses, raw.losses, rtol=1e-5)
  np.testing.assert_allclose(fast.instance_plans, raw.instance_plans, atol=1e-5)
  np.testing.assert_allclose(fast.predicted, raw.predicted, atol=1e-5)


class TestBadInput:

  start, goal = _task(0, _true_actions(0, 1))

  def _plan(self, **kw):
    args = dict(model=MODEL, params=PARAMS, start_voxels=self.start, goal_voxels=self.goal,
                n=1, key=jax.random.key(0), config=FAST)
    args.update(kw)
    return planner.plan(**args)

  def test_start_rank(self):
    with pytest.raises(ValueError, match="start must be voxels"):
      self._plan(start_voxels=self.start[0])

  def test_start_shape_vs_model(self):
    with pytest.raises(ValueError, match=r"start/goal have shape \(32, 32, 8\)"):
      self._plan(start_voxels=self.start[..., :8], goal_voxels=self.goal[..., :8])

  def test_goal_shape(self):
    with pytest.raises(ValueError, match="goal has shape"):
      self._plan(goal_voxels=self.goal[..., :8])

  def test_dtype(self):
    with pytest.raises(ValueError, match="goal must have a boolean, integer or real"):
      self._plan(goal_voxels=self.goal.astype(np.complex64))

  def test_integer_and_bool_voxels_plan_as_their_float_values(self):
    start, goal = self.start > 0, self.goal > 0  # the toy latents: signs
    assert start.any() and goal.any() and (start != goal).any()
    ref = self._plan(start_voxels=start.astype(np.float32), goal_voxels=goal.astype(np.float32))
    got = self._plan(start_voxels=start, goal_voxels=goal.astype(np.int32))
    assert int(got.iterations) == int(ref.iterations)
    np.testing.assert_array_equal(got.plan, ref.plan)
    np.testing.assert_array_equal(got.losses, ref.losses)
    # A plan from other voxels differs: the comparison can tell inputs apart.
    other = self._plan(start_voxels=goal.astype(np.float32), goal_voxels=goal.astype(np.float32))
    assert not np.array_equal(other.losses, ref.losses)

  def test_non_finite(self):
    bad = self.goal.copy()
    bad[3, 4, 5] = np.nan
    with pytest.raises(ValueError, match="goal contains non-finite"):
      self._plan(goal_voxels=bad)
    bad[3, 4, 5] = np.inf
    with pytest.raises(ValueError, match="start contains non-finite"):
      self._plan(start_voxels=bad)

  @pytest.mark.parametrize("n", [0, -1, 1.5, True])
  def test_n(self, n):
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
      self._plan(n=n)

  def test_params_from_another_model(self):
    other = dict(PARAMS, A=jnp.zeros((L, 5)))
    with pytest.raises(ValueError, match="params do not match the model"):
      self._plan(params=other)
    with pytest.raises(ValueError, match="params do not match the model"):
      self._plan(params={"A": PARAMS["A"]})

  def test_key(self):
    with pytest.raises(ValueError, match="key must be a PRNG key"):
      self._plan(key=jnp.zeros(3, jnp.uint32))

  def test_config_and_model(self):
    with pytest.raises(ValueError, match="config must be a PlanConfig"):
      self._plan(config={"mode": "latent"})
    with pytest.raises(ValueError, match="model must have callable"):
      self._plan(model=(lambda p, v: v,))

  def test_init_plans(self):
    with pytest.raises(ValueError, match="init_plans must have shape"):
      self._plan(init_plans=jnp.zeros((3, 2, 6)))

  def test_batch_keys(self):
    starts = np.stack([self.start] * 2)
    goals = np.stack([self.goal] * 2)
    with pytest.raises(ValueError, match="keys must be a PRNG key of shape \\(2,\\)"):
      planner.plan_batch(MODEL, PARAMS, starts, goals, 1, jax.random.split(
          jax.random.key(0), 3), FAST)
    with pytest.raises(ValueError, match="starts must be voxels"):
      planner.plan_batch(MODEL, PARAMS, self.start, self.goal, 1, jax.random.key(0), FAST)


def test_search_budgets_parse_and_apply():
  from emdjax.plan import config as plan_config  # pylint: disable=g-import-not-at-top
  assert plan_config.parse_budget("10x100") == (10, 100, None, None)
  assert plan_config.parse_budget(" 20X40 ") == (20, 40, None, None)
  assert plan_config.parse_budget("10x100p10r0.01") == (10, 100, 10, 0.01)
  assert plan_config.parse_budget("4x50r1e-3") == (4, 50, None, 1e-3)
  pc = plan_config.with_budget(PlanConfig(eta_plus=1.2, patience=9), "3x7")
  assert (pc.num_instances, pc.max_iterations, pc.eta_plus, pc.patience, pc.stall_rtol) == (
      3, 7, 1.2, 9, 0.0)  # what the spec leaves out stays the config's
  pc = plan_config.with_budget(PlanConfig(), "3x7p4r0.05")
  assert (pc.patience, pc.stall_rtol) == (4, 0.05)
  assert plan_config.budget_name(PlanConfig()) == "10x100"  # the paper's
  assert plan_config.budget_name(pc) == "3x7p4r0.05"
  assert plan_config.with_budget(PlanConfig(), plan_config.budget_name(pc)) == pc
  for bad in ("10", "10x", "x5", "10x5x2", "ax5", "1.5x4", "10x5q3", "10x5r", "10x5r0.1p3",
              "10x5r1.2.3"):
    with pytest.raises(ValueError, match="INSTANCESxITERATIONS"):
      plan_config.parse_budget(bad)
  for bad in ("0x5", "10x5p0"):
    with pytest.raises(ValueError, match=">= 1 instance"):
      plan_config.parse_budget(bad)
  with pytest.raises(ValueError, match="stall tolerance"):
    plan_config.parse_budget("10x5r1.5")
  with pytest.raises(ValueError, match="stall_rtol must be < 1"):
    PlanConfig(stall_rtol=1.0)


def test_start_losses_score_the_start_state_as_the_search_does():
  tasks = [_task(s, _true_actions(s, 1)) for s in range(3)]
  starts = np.stack([t[0] for t in tasks])
  goals = np.stack([t[1] for t in tasks])
  enc = jax.vmap(lambda v: MODEL.encode(PARAMS, v))
  want = np.mean(np.square(np.asarray(enc(starts)) - np.asarray(enc(goals))), axis=1)
  got = planner.start_losses(MODEL, PARAMS, starts, goals, PlanConfig())
  np.testing.assert_allclose(got, want, rtol=1e-6)
  assert np.all(want > 0)
  dec = jax.vmap(lambda v: MODEL.decode(PARAMS, MODEL.encode(PARAMS, v)))
  want = np.mean(np.square(np.asarray(dec(starts)) - goals), axis=(1, 2, 3))
  got = planner.start_losses(MODEL, PARAMS, starts, goals, PlanConfig(mode="voxel"))
  np.testing.assert_allclose(got, want, rtol=1e-6)
  with pytest.raises(ValueError, match="starts must be voxels"):
    planner.start_losses(MODEL, PARAMS, starts[0], goals[0])


def test_plan_batch_warm_plans_start_instance_zero():
  tasks = [_task(s, _true_actions(s, 2)) for s in range(3)]
  starts = np.stack([t[0] for t in tasks])
  goals = np.stack([t[1] for t in tasks])
  true = np.stack([_true_actions(s, 2) for s in range(3)]).astype(np.float32)
  keys = jax.random.split(jax.random.key(0), 3)
  cold = planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST)
  warm = planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST, warm_plans=true)
  # Instance 0's first evaluated plan is the warm one (the true actions: loss ~0); the
  # other instances start from the same draws as without it.
  assert np.all(np.asarray(warm.losses[:, 0, 0]) < 1e-8)
  assert np.all(np.asarray(cold.losses[:, 0, 0]) > 1e-4)
  np.testing.assert_array_equal(warm.losses[:, 1:, 0], cold.losses[:, 1:, 0])
  assert np.all(np.asarray(warm.loss) <= np.asarray(cold.loss))
  with pytest.raises(ValueError, match=r"warm_plans must have shape \[B=3, n=2, 6\]"):
    planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST, warm_plans=true[:, :1])
  with pytest.raises(ValueError, match="warm_plans contains non-finite"):
    planner.plan_batch(MODEL, PARAMS, starts, goals, 2, keys, FAST,
                       warm_plans=np.full_like(true, np.nan))
