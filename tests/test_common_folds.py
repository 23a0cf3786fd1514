"""emdjax.eval.fold_planning and experiments/common_folds.py: named goals planned closed
loop with every planner, beside do-nothing and the scripted actions."""

import dataclasses
import os
import subprocess
import sys
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import configs
from emdjax.data import config as data_config
from emdjax.eval import fold_planning, metrics, planning
from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.plan import planner, sampling
from emdjax.sim.folds import FoldResult as folds_result

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHAPE = (8, 8, 4)
MODEL_CONFIG = ModelConfig(features=(4, 4, 8, 8, 8, 16), voxel_shape=SHAPE, m_layers=3)
VOXEL = data_config.VoxelConfig(shape=SHAPE, subdivide=0)
PLAN = dataclasses.replace(configs.PlanConfig(), num_instances=2, max_iterations=3)


def _cloth(cx=0.0, cy=0.0, z=0.03, n=5, half=0.5):
  g = np.linspace(-half, half, n)
  x, y = np.meshgrid(g + cx, g + cy, indexing="ij")
  return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], -1).astype(np.float32)


def _lift(states, actions):
  """A stand-in simulator: every action lifts the cloth by 5 cm (a state that changes)."""
  del actions
  return np.asarray(states, np.float32) + np.array([0.0, 0.0, 0.05], np.float32)


GOALS = {
    "one_a": fold_planning.Goal(_cloth(), _cloth(0.25, 0.0), np.full((1, 6), 0.1, np.float32)),
    "one_b": fold_planning.Goal(_cloth(), _cloth(0.0, 0.5), np.full((1, 6), 0.2, np.float32)),
    "two": fold_planning.Goal(_cloth(), _cloth(z=0.1), np.full((2, 6), 0.3, np.float32)),
}


class _Toy(NamedTuple):
  encode: Callable
  manipulate: Callable
  decode: Callable


LATENT = 8


def _toy_model() -> _Toy:
  """A stand-in for E, M, D that compiles in moments: the latent is the first voxels,
  M(c, a) = R c + tanh(A a)."""
  def encode(params, voxels):
    del params
    return voxels.reshape(-1)[:LATENT]

  def manipulate(params, latent, action):
    return params["R"] @ latent + jnp.tanh(params["A"] @ action)

  def decode(params, latent):
    del params
    return jnp.zeros(int(np.prod(SHAPE)), latent.dtype).at[:LATENT].set(latent).reshape(SHAPE)

  return _Toy(encode, manipulate, decode)


@pytest.fixture(scope="module")
def net():
  rs = np.random.default_rng(0)
  return _toy_model(), {"R": jnp.asarray(np.eye(LATENT) * 0.9, jnp.float32),
                        "A": jnp.asarray(rs.normal(size=(LATENT, 6)), jnp.float32)}


def _binary(a, b):
  obs = lambda x: planning.observe_batch(jnp.asarray(x)[None], VOXEL)[0]
  return float(metrics.binary_error(obs(a), obs(b)))


def test_unknown_planner_lists_the_known_ones():
  with pytest.raises(ValueError, match=r"unknown planners \['irprop'\]; known planners: "
                     "latent, voxel, cem, random, plan_auto"):
    fold_planning.check_planners(["latent", "irprop"])
  with pytest.raises(ValueError, match="distinct"):
    fold_planning.check_planners(["cem", "cem"])


@pytest.mark.parametrize("name", ["latent", "voxel", "cem", "random", "plan_auto"])
def test_every_planner_plans_every_goal(net, name):
  model, params = net
  sc = sampling.from_plan_config(PLAN, population=4, iterations=2, num_elites=2)
  calls = []

  def step(states, actions):
    calls.append(len(states))
    return _lift(states, actions)

  out = fold_planning.evaluate(model, params, VOXEL, PLAN, GOALS, step, name,
                               jax.random.key(1), sampling_config=sc, scripted_step=_lift)
  assert list(out) == list(GOALS)
  for goal_name, r in out.items():
    g = GOALS[goal_name]
    n = len(g.actions)
    assert r.steps == n
    assert r.predicted.shape == SHAPE and r.achieved.shape == SHAPE
    # The baselines and the score, recomputed from the states.
    assert r.nothing == pytest.approx(_binary(g.start, g.goal))
    scripted = g.start + np.array([0, 0, 0.05]) * n
    assert r.scripted == pytest.approx(_binary(scripted, g.goal))
    assert r.error == pytest.approx(_binary(r.achieved_vertices, g.goal))
    assert np.all(np.isfinite(r.actions))
    if name == "plan_auto":
      assert 1 <= r.executed_steps <= 2 and r.actions.shape == (2, 6)
      np.testing.assert_allclose(r.achieved_vertices, g.start + [0, 0, 0.05 * r.executed_steps],
                                 atol=1e-6)
    else:
      assert r.executed_steps == n and r.actions.shape == (n, 6)
      np.testing.assert_allclose(r.achieved_vertices, g.start + [0, 0, 0.05 * n], atol=1e-6)
  if name == "plan_auto":
    assert calls[0] == 3  # one group, all goals side by side
    assert [r.calls[0] for r in out.values()] == [(0, 0), (0, 1), (0, 2)]
  else:
    assert calls == [2, 1, 1]  # the two 1-step goals together, then the 2-step goal's rounds
    assert [r.calls for r in out.values()] == [((0, 0),), ((0, 1),), ((1, 0), (2, 0))]


def _first_grasp_to_target(ctx, target):
  """A module-level term (planners compile once per term set): first grasp to a point."""
  return jnp.sum((ctx.actions[0, :2] - target) ** 2)


@pytest.mark.parametrize("name", ["latent", "cem", "plan_auto"])
def test_costs_reach_the_planner(net, name):
  # With a cost that pulls the first grasp to one point instead of the paper's loss,
  # every planner's executed first grasps end nearer that point than the paper's.
  from emdjax.plan import costs as costs_lib  # pylint: disable=g-import-not-at-top
  model, params = net
  sc = sampling.from_plan_config(PLAN, population=8, iterations=2, num_elites=2)
  target = np.array([0.3, -0.2], np.float32)
  pull = (costs_lib.Cost(_first_grasp_to_target, 1.0, jnp.asarray(target), "pull"),)
  dist = {}
  for label, costs in (("paper", None), ("pull", pull)):
    out = fold_planning.evaluate(model, params, VOXEL, PLAN, GOALS, _lift, name,
                                 jax.random.key(3), sampling_config=sc, costs=costs)
    dist[label] = np.mean([np.linalg.norm(r.actions[0, :2] - target) for r in out.values()])
  assert dist["pull"] < dist["paper"], dist


def test_plan_auto_stops_after_a_one_step_plan(net):
  # A large length penalty makes every plan one step long: each goal executes one
  # action, and later rounds simulate nothing.
  model, params = net
  pc = dataclasses.replace(PLAN, length_penalty=1e3)
  calls = []

  def step(states, actions):
    calls.append(len(states))
    return _lift(states, actions)

  out = fold_planning.evaluate(model, params, VOXEL, pc, GOALS, step, "plan_auto",
                               jax.random.key(2), max_steps=3, scripted_step=_lift)
  assert [r.executed_steps for r in out.values()] == [1, 1, 1]
  assert calls == [3]
  assert [r.calls for r in out.values()] == [((0, 0),), ((0, 1),), ((0, 2),)]
  for r in out.values():
    np.testing.assert_array_equal(r.actions[1:], 0.0)


def test_padding_compiles_once_per_length(net):
  model, params = net
  fn = fold_planning.plan_batch_fn("latent", model, params, PLAN, batch=3)
  voxels = planning.observe_batch(jnp.asarray(np.stack([_cloth(), _cloth(0.3)])), VOXEL)
  keys = jax.random.split(jax.random.key(3), 2)
  before = planner._plan_batch_jit._cache_size()
  two = fn(voxels, voxels[::-1], 1, keys)
  one = fn(voxels[:1], voxels[1:], 1, keys[:1])
  assert planner._plan_batch_jit._cache_size() == before + 1
  assert two.plan.shape == (2, 1, 6) and one.plan.shape == (1, 1, 6)
  # Row 0 is planned alike whatever the batch it is padded into.
  np.testing.assert_allclose(np.asarray(one.plan[0]), np.asarray(two.plan[0]), atol=1e-6)
  with pytest.raises(ValueError, match="fixed-length planner"):
    fold_planning.plan_batch_fn("plan_auto", model, params, PLAN)


def test_table_rows_and_mean():
  r = lambda e, nothing: fold_planning.GoalResult(
      name="x", steps=1, error=e, nothing=nothing, scripted=0.0, executed_steps=1,
      actions=np.zeros((1, 6)), predicted=None, achieved=None, achieved_vertices=None,
      plan_seconds=0.0)
  results = {"latent": {"a": r(0.02, 0.08), "b": r(0.04, 0.08)},
             "plan_auto": {"a": r(0.08, 0.08), "b": r(0.08, 0.08)}}
  header, rows = fold_planning.table(results)
  assert header == ["goal", "steps", "do nothing", "scripted", "latent", "latent / nothing",
                    "plan_auto", "plan_auto / nothing", "executed steps"]
  assert rows[0] == ["a", 1, "0.0800", "0.0000", "0.0200", "0.25", "0.0800", "1.00", 1]
  assert rows[-1][:6] == ["mean", "", "0.0800", "0.0000", "0.0300", "0.38"]
  assert all(len(row) == len(header) for row in rows)


def test_goals_are_checked():
  with pytest.raises(ValueError, match="goal 'bad': actions"):
    fold_planning.check_goals({"bad": fold_planning.Goal(_cloth(), _cloth(), np.zeros((0, 6)))})
  with pytest.raises(ValueError, match="goal 'bad': start and goal"):
    fold_planning.check_goals({"bad": fold_planning.Goal(_cloth(), _cloth(n=4),
                                                         np.zeros((1, 6)))})
  folded = {"one_a": folds_result(np.stack([_cloth(), _cloth(z=0.1)]), np.zeros((1, 6)))}
  goals = fold_planning.fold_goals(folded, {"two": GOALS["two"]})
  assert list(goals) == ["one_a", "two"]
  np.testing.assert_array_equal(goals["one_a"].goal, _cloth(z=0.1))
  with pytest.raises(ValueError, match="given twice"):
    fold_planning.fold_goals(folded, {"one_a": GOALS["one_a"]})


def _launch(*args):
  return subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "common_folds.py"),
                         *args], cwd=ROOT, capture_output=True, text=True, timeout=900,
                        env={**os.environ, "JAX_PLATFORMS": "cpu"})


@pytest.mark.slow
def test_launcher_end_to_end(tmp_path):
  from emdjax.sim import generate  # pylint: disable=g-import-not-at-top
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  data = str(tmp_path / "data")
  generate.generate(data, configs.SimConfig(grid=9, size=0.6),
                    configs.GenerateConfig(num_train=2, num_test=1, num_val=1, chunk_size=4,
                                           max_displacement=0.6), progress=False)
  exp = dataclasses.replace(configs.experiment("C4"), model=MODEL_CONFIG,
                            voxel=data_config.VoxelConfig(shape=SHAPE))
  run = str(tmp_path / "run")
  checkpoint.save(run, "best", 0, {"params": emd.init(jax.random.key(0), MODEL_CONFIG)},
                  {"experiment": exp.name, "config": dataclasses.asdict(exp), "seed": 0,
                   "step": 0})
  out = tmp_path / "out"
  args = [f"--run={run}", f"--data={data}", "--folds=half_x,quarter",
          "--planners=latent,plan_auto", "--plan_budget=2x3", f"--out={out}"]
  proc = _launch(*args)
  assert proc.returncode == 0, proc.stderr[-3000:]
  md = (out / "common_folds.md").read_text()
  assert md.startswith("# Common folds") and "Command: `python " in md
  assert "| half_x | 1 |" in md and "| quarter | 2 |" in md and "| mean |" in md
  assert (out / "common_folds_latent.png").stat().st_size > 1000
  assert (out / "common_folds_plan_auto.png").stat().st_size > 1000
  again = _launch(*args)
  assert again.returncode != 0 and "refusing to overwrite" in again.stderr
