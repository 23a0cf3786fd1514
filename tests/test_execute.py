"""Closed- and open-loop execution against a toy simulator whose toy model is exact."""

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from emdjax.plan import execute
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig

VOX = (32, 32, 16)
CENTRES = -1.0 + (np.arange(32) + 0.5) / 16.0  # voxel centres in x and y, metres
HALF = 0.3  # half side of the toy cloth


class ToyModel(NamedTuple):
  encode: Callable
  manipulate: Callable
  decode: Callable


_cloth = toys.flat_cloth
_observe = toys.observe


def _step(vertices, action):
  """Rigid translation by the displacement (dx, dy)."""
  return vertices + np.array([action[4], action[5], 0.0], np.float32)


def _encode(params, voxels):
  # The cloth's position: circular mean of occupied voxel centres per axis (exact up to
  # the voxel grid for this symmetric cloth).
  del params
  angles = jnp.pi * jnp.asarray(CENTRES, jnp.float32)
  mx, my = voxels.sum(axis=(1, 2)), voxels.sum(axis=(0, 2))
  cx = jnp.arctan2(mx @ jnp.sin(angles), mx @ jnp.cos(angles)) / jnp.pi
  cy = jnp.arctan2(my @ jnp.sin(angles), my @ jnp.cos(angles)) / jnp.pi
  return jnp.stack([cx, cy])


def _manipulate(params, latent, action):
  return latent + params["gain"] * action[4:6]


def _decode(params, latent):
  del params
  c = jnp.asarray(CENTRES, jnp.float32)
  sx = jax.nn.sigmoid(60.0 * (HALF + 1 / 32 - jnp.abs(c - latent[0])))
  sy = jax.nn.sigmoid(60.0 * (HALF + 1 / 32 - jnp.abs(c - latent[1])))
  return jnp.zeros(VOX, jnp.float32).at[:, :, 1].set(jnp.outer(sx, sy))


MODEL = ToyModel(_encode, _manipulate, _decode)
PARAMS = {"gain": jnp.ones(())}
CFG = PlanConfig(num_instances=4, max_iterations=60, patience=15)


def _goal(*moves):
  return _observe(_cloth(*np.sum(moves, axis=0)))


def test_binary_error():
  a = np.zeros(VOX, np.float32)
  b = a.copy()
  b[0, 0, 0] = 0.7  # rounds to 1
  b[1, 0, 0] = 0.4  # rounds to 0
  assert float(execute.binary_error(a, b)) == pytest.approx(1 / a.size)
  with pytest.raises(ValueError, match="b has shape"):
    execute.binary_error(a, b[:, :, :8])


def test_closed_loop_end_to_end():
  goal = _goal((0.5, -0.3), (-0.2, 0.45))
  start = _cloth()
  ex = execute.closed_loop(MODEL, PARAMS, start, goal, 2, jax.random.key(0), CFG,
                           _step, _observe)
  assert ex.vertices.shape == (3, start.shape[0], 3)
  assert ex.actions.shape == (2, 6)
  assert ex.predicted.shape == (2,) + VOX and ex.planned.shape == (2,) + VOX
  assert ex.achieved.shape == (3,) + VOX
  assert ex.errors.shape == (3,) and ex.plan_losses.shape == (2,)
  np.testing.assert_array_equal(ex.vertices[0], start)
  np.testing.assert_array_equal(ex.achieved[1], _observe(ex.vertices[1]))
  assert ex.errors[0] > 0.005  # the goal is far from the start (~60 voxels differ)
  assert ex.error == pytest.approx(float(ex.errors[-1]))
  assert ex.error < 0.002  # within a voxel column of the goal (exact toy model)
  np.testing.assert_allclose(ex.actions[:, 4:].sum(0), [0.3, 0.15], atol=0.07)
  # The one-step prediction of the last step matches what was achieved.
  assert float(execute.binary_error(ex.predicted[-1], ex.achieved[-1])) < 0.003


def test_open_loop_end_to_end():
  goal = _goal((0.4, 0.2), (0.3, -0.5))
  ex = execute.open_loop(MODEL, PARAMS, _cloth(), goal, 2, jax.random.key(1), CFG,
                         _step, _observe)
  assert ex.actions.shape == (2, 6) and ex.predicted.shape == (2,) + VOX
  assert ex.planned.shape == (1,) + VOX and ex.plan_losses.shape == (1,)
  assert ex.errors[0] > 0.005 and ex.error < 0.002
  np.testing.assert_allclose(ex.predicted[-1], ex.planned[0], atol=1e-5)


def test_same_key_same_execution_and_no_recompile():
  goal = _goal((0.2, 0.2), (0.1, -0.3))
  a = execute.closed_loop(MODEL, PARAMS, _cloth(), goal, 2, jax.random.key(3), CFG,
                          _step, _observe)
  size = planner._plan_jit._cache_size()
  b = execute.closed_loop(MODEL, PARAMS, _cloth(), goal, 2, jax.random.key(3), CFG,
                          _step, _observe)
  np.testing.assert_array_equal(a.actions, b.actions)
  c = execute.closed_loop(MODEL, PARAMS, _cloth(0.1, 0.0), _goal((-0.3, 0.1)), 2,
                          jax.random.key(4), CFG, _step, _observe)
  assert c.actions.shape == (2, 6)
  assert planner._plan_jit._cache_size() == size  # one program per remaining length


def test_bad_inputs():
  goal = _goal((0.1, 0.1))
  with pytest.raises(ValueError, match="start_vertices must have shape"):
    execute.closed_loop(MODEL, PARAMS, _cloth()[:, :2], goal, 1, jax.random.key(0), CFG,
                        _step, _observe)
  with pytest.raises(ValueError, match="n must be an integer"):
    execute.open_loop(MODEL, PARAMS, _cloth(), goal, 0, jax.random.key(0), CFG,
                      _step, _observe)
  with pytest.raises(ValueError, match="observe returned voxels of shape"):
    execute.closed_loop(MODEL, PARAMS, _cloth(), goal, 1, jax.random.key(0), CFG,
                        _step, lambda v: _observe(v)[..., :8])
  with pytest.raises(ValueError, match="step must be callable"):
    execute.open_loop(MODEL, PARAMS, _cloth(), goal, 1, jax.random.key(0), CFG,
                      None, _observe)


def test_closed_loop_batch_with_any_planner():
  goals = np.stack([_goal((0.3, -0.2), (0.1, 0.2)), _goal((-0.4, 0.1), (0.2, 0.3))])
  starts = np.stack([_cloth(), _cloth()])
  calls = []

  def plan_fn(s, g, m, keys):
    calls.append(m)
    return planner.plan_batch(MODEL, PARAMS, s, g, m, keys, CFG)

  def batch_step(vertices, actions):
    return np.stack([_step(v, a) for v, a in zip(vertices, actions)])

  observe = lambda v: np.stack([_observe(x) for x in np.asarray(v)])  # noqa: E731
  warm = set()
  ex = execute.closed_loop_batch(plan_fn, starts, goals, 2, jax.random.key(0), batch_step,
                                 observe, warm=warm)
  assert ex.vertices.shape == starts.shape and ex.actions.shape == (2, 2, 6)
  assert ex.predicted.shape == (2, 2) + VOX and ex.iterations.shape == (2, 2)
  # Each length was compiled by one untimed call first, then timed once.
  assert calls == [2, 2, 1, 1] and warm == {(2, 2), (1, 2)}
  assert ex.plan_seconds.shape == (2,) and np.all(ex.plan_seconds > 0)
  for b in range(2):
    assert float(execute.binary_error(_observe(ex.vertices[b]), goals[b])) < 0.002
  # The first round's keys are split(fold_in(key, 0), B), as evaluate_planning's.
  keys = jax.random.split(jax.random.fold_in(jax.random.key(0), 0), 2)
  first = planner.plan_batch(MODEL, PARAMS, observe(starts), goals, 2, keys, CFG)
  np.testing.assert_allclose(ex.actions[:, 0], first.plan[:, 0], atol=1e-6)
  calls.clear()
  execute.closed_loop_batch(plan_fn, starts, goals, 2, jax.random.key(0), batch_step,
                            observe, warm=warm)
  assert calls == [2, 1]  # already warm: no untimed calls


@pytest.mark.parametrize("warm_start", [False, True])
def test_evaluation_closed_loop_warm_start_passes_the_rest_of_the_plan(monkeypatch, warm_start):
  import dataclasses  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  from emdjax.data import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  from emdjax.eval import planning  # pylint: disable=g-import-not-at-top
  moves = [((0.3, -0.2), (0.1, 0.2), (-0.1, 0.1)), ((-0.4, 0.1), (0.2, 0.3), (0.1, 0.0))]
  starts = np.stack([_cloth(), _cloth()])
  goal_vertices = np.stack([_cloth(*np.sum(m, axis=0)) for m in moves])
  tasks = tasks_lib.Tasks(starts, goal_vertices, np.zeros((2, 3, 6), np.float32),
                          np.arange(2, dtype=np.int32))
  seen, real = [], planner.plan_batch

  def spy(*args, warm_plans=None, **kwargs):
    out = real(*args, warm_plans=warm_plans, **kwargs)
    seen.append((None if warm_plans is None else np.asarray(warm_plans), np.asarray(out.plan)))
    return out

  monkeypatch.setattr(planner, "plan_batch", spy)

  def batch_step(vertices, actions):
    return np.stack([_step(v, a) for v, a in zip(vertices, actions)])

  cfg = dataclasses.replace(CFG, warm_start=warm_start)
  res = planning.closed_loop_batch(MODEL, PARAMS, tasks, batch_step, data_config.VoxelConfig(),
                                   cfg, jax.random.key(0))
  assert [p.shape[1] for _, p in seen] == [3, 2, 1]
  assert seen[0][0] is None
  for t in (1, 2):
    if warm_start:  # round t starts from round t-1's plan less its executed first step
      np.testing.assert_array_equal(seen[t][0], seen[t - 1][1][:, 1:])
    else:
      assert seen[t][0] is None
  assert res.errors.shape == (2,) and np.all(res.errors < 0.01)
