"""Cost terms against hand-computed values, and a region goal solved on a toy fold model."""

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from emdjax.plan import costs
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig


def _ctx(actions, latent=(0.0,), goal_latent=(0.0,), voxels=None, start=None, goal=None,
         steps=None):
  a = jnp.asarray(actions, jnp.float32).reshape(-1, 6)
  z = jnp.zeros((4, 4, 2), jnp.float32)
  return costs.Context(a, jnp.asarray(latent, jnp.float32),
                       z if start is None else jnp.asarray(start, jnp.float32),
                       z if goal is None else jnp.asarray(goal, jnp.float32),
                       goal_latent=jnp.asarray(goal_latent, jnp.float32),
                       voxels=None if voxels is None else jnp.asarray(voxels, jnp.float32),
                       steps=steps)


def _value(cost, ctx):
  return float(cost.fn(ctx, cost.data))


def test_state_matching_terms():
  ctx = _ctx(np.zeros(6), latent=[1.0, 2.0], goal_latent=[0.0, 0.0])
  assert _value(costs.latent_match(), ctx) == pytest.approx(2.5)
  voxels = np.zeros((4, 4, 2))
  voxels[0, 0, 0] = 0.5
  goal = np.zeros((4, 4, 2))
  goal[1, 0, 0] = 1.0
  ctx = _ctx(np.zeros(6), voxels=voxels, goal=goal)
  assert _value(costs.voxel_match(), ctx) == pytest.approx((0.25 + 1.0) / 32)
  assert [c.fn for c in costs.default_costs("voxel")] == [costs.voxel_match_cost]
  with pytest.raises(ValueError, match="mode must be"):
    costs.default_costs("pixel")


def test_frame_origins_accumulate_displacements():
  a = np.zeros((3, 6), np.float32)
  a[:, 4:6] = [[0.2, 0.1], [-0.5, 0.0], [0.1, 0.3]]
  o = np.asarray(costs.frame_origins(jnp.asarray(a)))
  np.testing.assert_allclose(o, [[0, 0], [0.2, 0.1], [-0.3, 0.1], [-0.2, 0.4]], atol=1e-6)
  o = np.asarray(costs.frame_origins(jnp.asarray(a), jnp.asarray([1.0, 0.0, 1.0])))
  np.testing.assert_allclose(o[-1], [0.3, 0.4], atol=1e-6)


def test_reach_box_in_the_start_frame():
  box = costs.reach_box([-0.3, -0.3], [0.3, 0.3])
  # One step: g1 = (0.5, 0) is 0.2 m right of the box; g2 inside.
  assert _value(box, _ctx([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])) == pytest.approx(0.04)
  # Two steps: after d0 = (0.2, 0) step 1's g1 = (0.2, 0) is at 0.4 in the start frame,
  # g2 = (-0.45, 0) at -0.25 (inside); step 0's g2 = (0, -0.5) is 0.2 below.
  a = [[0.0, 0.0, 0.0, -0.5, 0.2, 0.0], [0.2, 0.0, -0.45, 0.0, 0.0, 0.0]]
  assert _value(box, _ctx(a)) == pytest.approx(0.04 + 0.01)
  # An unused step costs nothing.
  assert _value(box, _ctx(a, steps=jnp.asarray([1.0, 0.0]))) == pytest.approx(0.04)
  with pytest.raises(ValueError, match="lo <= hi"):
    costs.reach_box([0.3, 0.0], [0.0, 0.3])
  with pytest.raises(ValueError, match=r"reach_box bounds must have shape \[2\]"):
    costs.reach_box([0.0], [1.0])


def test_desk_and_hand_distance():
  desk = costs.desk([-1.0, -1.0], [1.0, 0.5])
  # Place points: g1 + d = (0.2, 0.9) (0.4 beyond y = 0.5), g2 + d = (-1.3, 0.4) (0.3 left).
  a = [0.0, 0.3, -1.5, -0.2, 0.2, 0.6]
  assert _value(desk, _ctx(a)) == pytest.approx(0.16 + 0.09)
  hands = costs.hand_distance(0.2)
  assert _value(hands, _ctx([0.0, 0.0, 0.3, 0.4, 0.0, 0.0])) == pytest.approx(0.09, abs=1e-6)
  assert _value(hands, _ctx([0.1, 0.1, 0.1, 0.1, 0.0, 0.0])) == 0.0  # one hand
  # Smooth at g1 == g2: a finite gradient.
  g = jax.grad(lambda x: hands.fn(_ctx(x), hands.data))(jnp.asarray([0.1, 0.1, 0.1, 0.1, 0.0,
                                                                      0.0]))
  assert np.isfinite(np.asarray(g)).all()
  with pytest.raises(ValueError, match="max_distance"):
    costs.hand_distance(-1.0)


GRID = dict(shape=(4, 4, 2), half_extent=1.0, height=0.25)


def test_box_mask_follows_the_frame():
  data = costs.region_data([-1.0, -1.0, 0.0], [0.0, 0.0, 0.25], **GRID, softness=1e-3)
  m = np.asarray(costs.box_mask(data, hard=True))
  want = np.zeros((4, 4, 2))
  want[:2, :2, :] = 1  # centres -0.75, -0.25 lie in [-1, 0]
  np.testing.assert_array_equal(m, want)
  np.testing.assert_allclose(costs.box_mask(data), want, atol=1e-6)  # sharp soft mask
  # In the frame with origin (0.5, 0) voxel x-centres sit at -0.25, 0.25, 0.75, -0.75
  # (wrapped) of the start frame: x indices 0 and 3 are inside.
  m = np.asarray(costs.box_mask(data, jnp.asarray([0.5, 0.0]), hard=True))
  want = np.zeros((4, 4, 2))
  want[[0, 3], :2, :] = 1
  np.testing.assert_array_equal(m, want)


def test_region_terms():
  start = np.zeros((4, 4, 2))
  start[0:2, 0:2, 0] = 1  # 4 occupied voxels
  pred = np.zeros((4, 4, 2))
  pred[0, 0, 0] = 1.3  # inside, clipped to 1
  pred[0, 0, 1] = 1.0  # inside
  pred[3, 0, 0] = 0.5  # outside (x index 3)
  pred[2, 3, 1] = -0.4  # clipped to 0
  out = costs.outside_region([-1.0, -1.0, 0.0], [0.0, 0.0, 0.25], **GRID, softness=1e-3)
  ctx = _ctx(np.zeros(6), voxels=pred, start=start)
  assert _value(out, ctx) == pytest.approx(0.5 / 4, abs=1e-6)
  assert _value(costs.keep_occupancy(), ctx) == pytest.approx((2.5 / 4 - 1) ** 2)
  # The mask moves with the plan's displacement: d = (0.5, 0) puts x index 3 inside.
  ctx = _ctx([0, 0, 0, 0, 0.5, 0.0], voxels=pred, start=start)
  assert _value(out, ctx) == pytest.approx(0.0, abs=1e-6)
  # Weighted total; hard scores.
  fns, args = costs.split((out, costs.keep_occupancy(weight=4.0)))
  ctx = _ctx(np.zeros(6), voxels=pred, start=start)
  assert float(costs.total(fns, args, ctx)) == pytest.approx(0.125 + 4 * 0.140625, abs=1e-6)
  s = costs.region_score(pred > 0.4, start, out.data)  # 2 voxels inside, 1 outside
  assert s == {"outside": 0.25, "outside_fraction": pytest.approx(1 / 3),
               "occupancy_ratio": 0.75}


def test_grasp_on_cloth_term():
  start = np.zeros((4, 4, 2))
  start[0:2, 0:2, 1] = 1  # occupied columns: centres x, y in {-0.75, -0.25}
  term = costs.grasp_on_cloth(GRID["shape"], GRID["half_extent"])  # radius 0.25
  # g1 = (0.4, -0.25) is 0.65 from the nearest centre (-0.25, -0.25) (the periodic image
  # of (-0.75, -0.25) is 0.85 away): (0.65 - 0.25)^2; g2 = (-0.3, -0.7) is inside an
  # occupied column's circle: 0. Step 1 is not constrained.
  plan = [[0.4, -0.25, -0.3, -0.7, 0.0, 0.0], [0.9, 0.9, 0.9, 0.9, 0.0, 0.0]]
  ctx = _ctx(plan, start=start)
  assert _value(term, ctx) == pytest.approx(0.16, abs=1e-6)
  # The gradient pulls g1 towards the cloth (-x) and leaves g2 and step 1 alone.
  grad_of = lambda p: np.asarray(jax.grad(lambda a: term.fn(_ctx(a, start=start), term.data))(
      jnp.asarray(p, jnp.float32)))
  grad = grad_of(plan)
  assert float(grad[0, 0]) == pytest.approx(2 * 0.4, abs=1e-5)
  assert np.all(grad[0, 1:] == 0) and np.all(grad[1] == 0)
  # Distances are periodic (period 2 half_extent = 2 m), as the voxel view and
  # execution (manipulation.unwrap_grasps) are: g1 = (0.9, -0.25) is 0.35 from the
  # image of (-0.75, -0.25) at (1.25, -0.25), so (0.35 - 0.25)^2, pulled towards +x.
  edge = [[0.9, -0.25, -0.3, -0.7, 0.0, 0.0]] + plan[1:]
  assert _value(term, _ctx(edge, start=start)) == pytest.approx(0.01, abs=1e-6)
  assert float(grad_of(edge)[0, 0]) == pytest.approx(-2 * 0.1, abs=1e-5)
  # A larger radius reaches g1; a step the plan does not use costs nothing.
  wide = costs.grasp_on_cloth(GRID["shape"], GRID["half_extent"], radius=0.8)
  assert _value(wide, ctx) == 0.0
  unused = _ctx(plan, start=start, steps=jnp.asarray([0.0, 1.0]))
  assert _value(term, unused) == 0.0
  # No cloth in view: 0, with a finite gradient.
  empty = np.zeros((4, 4, 2))
  assert _value(term, _ctx(plan, start=empty)) == 0.0
  g = jax.grad(lambda a: term.fn(_ctx(a, start=empty), term.data))(jnp.asarray(plan, jnp.float32))
  assert np.all(np.isfinite(np.asarray(g)))
  with pytest.raises(ValueError, match="radius must be"):
    costs.grasp_on_cloth(GRID["shape"], radius=-0.1)
  with pytest.raises(ValueError, match="shape must be"):
    costs.grasp_on_cloth((4, 4))


# --------------------------------------------- a region goal on a toy fold model

VOX = (32, 32, 16)
CENTRES = -1.0 + (np.arange(32) + 0.5) / 16.0
HALF = 0.3  # the toy cloth spans [-0.3, 0.3]^2
LAYERS = (1, 3)  # voxel z layers of the bottom and the folded-over top sheet


class ToyModel(NamedTuple):
  encode: Callable
  manipulate: Callable
  decode: Callable


def _encode(params, voxels):
  # A flat start: the x extent [a, b] of the bottom sheet, top sheet over [b, b] (none).
  del params
  occ = voxels[:, :, LAYERS[0]].max(axis=1)
  c = jnp.asarray(CENTRES, jnp.float32)
  a = jnp.min(jnp.where(occ > 0.5, c, 9.0)) - 1 / 32
  b = jnp.max(jnp.where(occ > 0.5, c, -9.0)) + 1 / 32
  return jnp.stack([a, b, b])


def _manipulate(params, latent, action):
  # Fold from the right edge by f = clip(dx, -(b - a), 0): the bottom sheet ends at
  # b + f / 2, the top sheet covers [b + f, b + f / 2]; then the frame moves by dx
  # (the paper's coordinate shift), so every x coordinate loses dx.
  del params
  a, b = latent[0], latent[1]
  dx = action[4]
  f = jnp.clip(dx, -(b - a), 0.0)
  return jnp.stack([a, b + f / 2, b + f]) - dx


def _band(lo, hi):
  c = jnp.asarray(CENTRES, jnp.float32)
  return jax.nn.sigmoid(60 * (c - lo)) * jax.nn.sigmoid(60 * (hi - c))


def _decode(params, latent):
  del params
  a, b, c = latent
  y = _band(-HALF, HALF)
  out = jnp.zeros(VOX, jnp.float32)
  out = out.at[:, :, LAYERS[0]].set(jnp.outer(_band(a, b), y))
  return out.at[:, :, LAYERS[1]].set(jnp.outer(_band(c, b), y))


MODEL = ToyModel(_encode, _manipulate, _decode)


_cloth = toys.flat_cloth
_observe = toys.observe


def _step(vertices, action):
  """Folds the right part over the line x = b + f / 2, then shifts the frame by d."""
  v = np.array(vertices)
  a, b = v[:, 0].min(), v[:, 0].max()
  f = np.clip(action[4], -(b - a), 0.0)
  line = b + f / 2
  over = v[:, 0] > line
  v[over, 0] = 2 * line - v[over, 0]
  v[over, 2] = 0.05
  v[:, :2] -= np.asarray(action[4:6], np.float32)
  return v


def test_region_goal_solved_on_a_toy_fold_model():
  # The region is the left half of the cloth (plus one voxel for rasterization):
  # only folding it in half, grasping the right edge, fits it in.
  lo, hi = [-0.35, -0.35, 0.0], [0.07, 0.35, 0.25]
  terms = costs.region_goal(lo, hi, VOX, outside_weight=1.0, keep_weight=1.0)
  start = _observe(_cloth())
  config = PlanConfig(num_instances=8, max_iterations=60, patience=20)
  r = planner.plan(MODEL, {}, start, start, 1, jax.random.key(0), config, costs=terms)
  dx = float(r.plan[0, 4])
  assert dx <= -0.55  # a fold of (nearly) the whole width
  after = _step(_cloth(), np.asarray(r.plan[0]))
  achieved = _observe(after)
  score = costs.region_score(achieved, start, terms[0].data, origin=np.asarray(r.plan[0, 4:6]))
  assert score["outside"] == 0.0
  # Two layers: the same voxel count up to the fold's rasterization (one column).
  assert score["occupancy_ratio"] == pytest.approx(1.0, abs=0.15)
  # The start itself is half outside: the goal was not met before planning.
  assert costs.region_score(start, start, terms[0].data)["outside"] > 0.3
  # Changing the weights is traced: no recompilation.
  size = planner._plan_jit._cache_size()
  heavier = costs.region_goal(lo, hi, VOX, outside_weight=2.0, keep_weight=0.5)
  planner.plan(MODEL, {}, start, start, 1, jax.random.key(0), config, costs=heavier)
  assert planner._plan_jit._cache_size() == size
  # The cost values the planner minimised are reported per term.
  ctx = costs.Context(r.plan, MODEL.manipulate({}, MODEL.encode({}, start), r.plan[0]),
                      jnp.asarray(start), jnp.asarray(start),
                      decode=lambda z: MODEL.decode({}, z))
  vals = costs.values(terms, ctx)
  assert set(vals) == {"outside_region", "keep_occupancy"}
  assert float(r.loss) == pytest.approx(sum(float(v) for v in vals.values()), rel=1e-4)


def test_grasp_on_cloth_moves_planned_grasps_onto_the_cloth():
  # The toy M reads only the displacement, so state matching leaves the grasp points
  # where the random initial plans put them (uniform in [-0.7, 0.7]^2, mostly off the
  # 0.6 m cloth); with the term every instance's grasps end on an occupied column.
  start = _observe(_cloth())
  term = costs.grasp_on_cloth(VOX)
  config = PlanConfig(num_instances=8, max_iterations=100, patience=25)
  key = jax.random.key(3)

  def off(plans):
    ctx = [costs.Context(p, jnp.zeros(3), jnp.asarray(start), jnp.asarray(start))
           for p in plans]
    return np.asarray([float(term.fn(c, term.data)) > 0 for c in ctx])

  paper = planner.plan(MODEL, {}, start, start, 1, key, config)
  assert off(paper.instance_plans).sum() >= 4
  r = planner.plan(MODEL, {}, start, start, 1, key, config,
                   costs=costs.default_costs("latent") + (term,))
  assert not off(r.instance_plans).any()
  np.testing.assert_allclose(np.asarray(r.instance_losses), 0.0, atol=1e-6)


def test_plan_auto_masks_unused_steps_in_the_frame():
  # One fold solves it; with a length penalty plan_auto picks one step, and the unused
  # second step's (random, never moved) displacement must not shift the region mask.
  lo, hi = [-0.35, -0.35, 0.0], [0.07, 0.35, 0.25]
  terms = costs.region_goal(lo, hi, VOX)
  start = _observe(_cloth())
  config = PlanConfig(num_instances=8, max_iterations=60, patience=20, length_penalty=0.01)
  r = planner.plan_auto(MODEL, {}, start, start, 2, jax.random.key(0), config, costs=terms)
  assert int(r.length) == 1 and float(r.plan[0, 4]) <= -0.55
  one = r.length_plans[0, :1]
  ctx = costs.Context(one, MODEL.manipulate({}, MODEL.encode({}, start), one[0]),
                      jnp.asarray(start), jnp.asarray(start),
                      decode=lambda z: MODEL.decode({}, z))
  want = sum(float(v) for v in costs.values(terms, ctx).values())
  assert float(r.length_losses[0]) == pytest.approx(want, rel=1e-4, abs=1e-7)


def test_bad_costs():
  start = np.zeros(VOX, np.float32)
  with pytest.raises(ValueError, match="costs must hold at least one"):
    planner.plan(MODEL, {}, start, start, 1, jax.random.key(0), PlanConfig(), costs=())
  with pytest.raises(ValueError, match="Cost.fn must be callable"):
    costs.Cost(fn=3)
  with pytest.raises(ValueError, match="Cost.weight must be finite"):
    costs.Cost(costs.keep_occupancy_cost, weight=float("nan"))
