"""Random shooting and CEM through a small hand-built differentiable model."""

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from emdjax.plan import costs
from emdjax.plan import planner
from emdjax.plan import sampling
from emdjax.plan.config import PlanConfig, SamplingConfig

VOX = (8, 8, 4)
L = 8


_manipulate = toys.affine_tanh
MODEL = toys.latent_in_voxels(L, VOX)
_rng = np.random.default_rng(0)
PARAMS = {"A": jnp.asarray(0.5 * _rng.normal(size=(L, 6)), jnp.float32),
          "R": jnp.asarray(0.9 * np.linalg.qr(_rng.normal(size=(L, L)))[0], jnp.float32)}
CEM = SamplingConfig(method="cem", population=64, iterations=12, num_elites=8)
RANDOM = SamplingConfig(method="random", population=64, iterations=12)


def _task(seed, n):
  rng = np.random.default_rng(seed)
  start = np.zeros(VOX, np.float32)
  start.reshape(-1)[:L] = rng.uniform(-0.5, 0.5, L)
  actions = np.concatenate([rng.uniform(-0.6, 0.6, (n, 4)), rng.uniform(-1.2, 1.2, (n, 2))],
                           axis=1).astype(np.float32)
  latent = jnp.asarray(start.reshape(-1)[:L])
  for a in actions:
    latent = _manipulate(PARAMS, latent, jnp.asarray(a))
  goal = start.copy()
  goal.reshape(-1)[:L] = np.asarray(latent)
  return start, goal


def _true_loss(start, goal, plan):
  pred = np.asarray(planner.predict(MODEL, PARAMS, start, plan))[-1]
  return float(np.mean((pred.reshape(-1)[:L] - goal.reshape(-1)[:L]) ** 2))


@pytest.mark.parametrize("config", [CEM, RANDOM], ids=["cem", "random"])
def test_improves_over_initial_samples(config):
  start, goal = _task(0, 2)
  r = sampling.sample_plan(MODEL, PARAMS, start, goal, 2, jax.random.key(0), config)
  losses = np.asarray(r.losses)
  assert losses.shape == (config.population, config.iterations)
  assert r.plan.shape == (2, 6) and r.predicted.shape == VOX
  assert int(r.iterations) == config.iterations
  first_best = losses[:, 0].min()
  assert float(r.loss) == pytest.approx(losses.min())
  assert float(r.loss) < first_best
  # The reported loss is the true latent MSE of the returned plan.
  assert float(r.loss) == pytest.approx(_true_loss(start, goal, r.plan), rel=1e-4)
  if config.method == "cem":
    # CEM concentrates: its last round is far better than the initial samples.
    assert float(r.loss) < 0.2 * first_best
    assert np.median(losses[:, -1]) < 0.2 * np.median(losses[:, 0])
  else:
    # Random shooting never refits: every round has the initial distribution's spread.
    assert np.median(losses[:, -1]) > 0.3 * np.median(losses[:, 0])


def test_cem_beats_random_shooting_and_round_zero_is_shared():
  start, goal = _task(1, 2)
  key = jax.random.key(3)
  cem = sampling.sample_plan(MODEL, PARAMS, start, goal, 2, key, CEM)
  rnd = sampling.sample_plan(MODEL, PARAMS, start, goal, 2, key, RANDOM)
  # Both start from the same draw of iRprop-'s initial-plan distribution.
  np.testing.assert_allclose(cem.losses[:, 0], rnd.losses[:, 0], rtol=1e-6)
  assert float(cem.loss) < float(rnd.loss)


def test_batch_equals_single_and_no_recompile_on_traced_fields():
  # n = 2 and the module's configs throughout: the single-task programs are the ones
  # the tests above compiled.
  tasks = [_task(s, 2) for s in range(3)]
  starts, goals = np.stack([t[0] for t in tasks]), np.stack([t[1] for t in tasks])
  keys = jax.random.split(jax.random.key(0), 3)
  batch = sampling.sample_plan_batch(MODEL, PARAMS, starts, goals, 2, keys, CEM)
  assert batch.plan.shape == (3, 2, 6)
  for b in range(3):
    one = sampling.sample_plan(MODEL, PARAMS, starts[b], goals[b], 2, keys[b], CEM)
    np.testing.assert_allclose(batch.plan[b], one.plan, atol=1e-4)
    np.testing.assert_allclose(batch.loss[b], one.loss, rtol=1e-4, atol=1e-9)
  size = sampling._sample_jit._cache_size()
  smoothed = sampling.sample_plan(MODEL, PARAMS, starts[0], goals[0], 2, keys[0],
                                  dataclasses.replace(CEM, smoothing=0.3, min_std=0.05))
  again = sampling.sample_plan(MODEL, PARAMS, starts[0], goals[0], 2, keys[0], CEM)
  assert sampling._sample_jit._cache_size() == size
  assert not np.array_equal(smoothed.losses, again.losses)  # the traced fields do act
  np.testing.assert_array_equal(again.plan, sampling.sample_plan(
      MODEL, PARAMS, starts[0], goals[0], 2, keys[0], CEM).plan)


def test_chunked_evaluation_equals_whole_round_and_costs_apply():
  start, goal = _task(2, 2)
  whole = sampling.sample_plan(MODEL, PARAMS, start, goal, 2, jax.random.key(1), RANDOM)
  chunked = sampling.sample_plan(MODEL, PARAMS, start, goal, 2, jax.random.key(1),
                                 dataclasses.replace(RANDOM, eval_chunk=16))
  np.testing.assert_allclose(chunked.losses, whole.losses, rtol=1e-5)
  # A huge hand-distance weight makes only (nearly) one-handed plans competitive.
  terms = costs.default_costs("latent") + (costs.hand_distance(0.0, weight=1e3),)
  r = sampling.sample_plan(MODEL, PARAMS, start, goal, 2, jax.random.key(1), CEM, costs=terms)
  assert np.linalg.norm(np.asarray(r.plan[:, :2] - r.plan[:, 2:4]), axis=1).max() < 0.05


def test_from_plan_config_and_bad_inputs():
  c = sampling.from_plan_config(PlanConfig(mode="voxel", grasp_range=0.5), "random",
                                population=10, num_elites=5)
  assert (c.mode, c.grasp_range, c.method, c.population, c.evaluations) == (
      "voxel", 0.5, "random", 10, 100)
  assert SamplingConfig().evaluations == 2000
  with pytest.raises(ValueError, match="SamplingConfig.method"):
    SamplingConfig(method="mppi")
  with pytest.raises(ValueError, match="num_elites"):
    SamplingConfig(population=4, num_elites=5)
  start, goal = _task(0, 1)
  with pytest.raises(ValueError, match="config must be a SamplingConfig"):
    sampling.sample_plan(MODEL, PARAMS, start, goal, 1, jax.random.key(0), PlanConfig())
  with pytest.raises(ValueError, match="goal has shape"):
    sampling.sample_plan(MODEL, PARAMS, start, goal[..., :2], 1, jax.random.key(0), CEM)
  with pytest.raises(ValueError, match="n must be an integer"):
    sampling.sample_plan(MODEL, PARAMS, start, goal, 0, jax.random.key(0), CEM)
  with pytest.raises(ValueError, match="costs must hold Cost"):
    sampling.sample_plan(MODEL, PARAMS, start, goal, 1, jax.random.key(0), CEM, costs=[1])


def test_cem_samples_stay_in_the_clipped_domain():
  start = np.zeros(VOX, np.float32)
  start.reshape(-1)[:L] = 0.2
  true = jnp.asarray([1.3, -1.3, 1.3, 1.3, 2.0, -2.0], jnp.float32)  # outside the box
  goal = start.copy()
  goal.reshape(-1)[:L] = np.asarray(_manipulate(PARAMS, jnp.asarray(start.reshape(-1)[:L]), true))
  # A small box, so that the elites crowd its faces and unclipped samples spill over.
  cfg = dataclasses.replace(CEM, grasp_range=0.3, grasp_bound=0.3, max_displacement=0.2)
  clipped = sampling.sample_plan(MODEL, PARAMS, start, goal, 1, jax.random.key(0), cfg)
  free = sampling.sample_plan(MODEL, PARAMS, start, goal, 1, jax.random.key(0),
                              dataclasses.replace(cfg, clip_actions=False))
  for plans in (np.asarray(clipped.instance_plans), np.asarray(clipped.plan)[None]):
    assert np.abs(plans[..., :4]).max() <= cfg.grasp_bound + 1e-6
    assert np.abs(plans[..., 4:]).max() <= cfg.max_displacement + 1e-6
  free_plans = np.asarray(free.instance_plans)
  assert (np.abs(free_plans[..., :4]).max() > cfg.grasp_bound
          or np.abs(free_plans[..., 4:]).max() > cfg.max_displacement)
  c = sampling.from_plan_config(PlanConfig(clip_actions=False, grasp_bound=0.9))
  assert (c.clip_actions, c.grasp_bound) == (False, 0.9)
  with pytest.raises(ValueError, match="grasp_bound"):
    SamplingConfig(grasp_range=1.5)
