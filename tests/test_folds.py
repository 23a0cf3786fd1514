"""emdjax.sim.folds: named common folds executed in the C MuJoCo cloth."""

import numpy as np
import pytest

from emdjax.data import config as data_config
from emdjax.data import voxel
from emdjax.sim import backends, cloth, folds
from emdjax.sim.config import SimConfig

TINY = SimConfig(grid=9, size=0.6)


def _voxel_config(config: SimConfig) -> data_config.VoxelConfig:
  # A viewport whose period holds the cloth wherever a fold's frame shift puts it.
  vc = data_config.VoxelConfig(half_extent=config.size * 5 / 6)
  return data_config.VoxelConfig(half_extent=vc.half_extent,
                                 subdivide=voxel.subdivision_for(config.spacing, vc))


def _covered(vertices, vc) -> int:
  """Occupied voxel columns (any z) of a state."""
  return int(np.asarray(voxel.voxelize(np.asarray(vertices), vc)).max(axis=-1).sum())


def _ratios(result: folds.FoldResult, vc) -> list[float]:
  flat = _covered(result.states[0], vc)
  return [_covered(s, vc) / flat for s in result.states]


@pytest.fixture(scope="module")
def tiny_folds():
  return folds.make_goals(folds.names(), TINY)


def test_unknown_fold_lists_the_known_ones():
  with pytest.raises(ValueError, match="unknown fold 'half_z'.*half_x, half_y, diagonal"):
    folds.get("half_z")
  with pytest.raises(ValueError, match=r"unknown folds \['nope'\]; known folds: half_x"):
    folds.make_goals(["half_x", "nope"], TINY)
  with pytest.raises(ValueError, match="distinct"):
    folds.check_names(["half_x", "half_x"])


def test_the_required_folds_exist_with_their_lengths():
  steps = {name: folds.get(name).num_steps for name in folds.names()}
  assert steps == {"half_x": 1, "half_y": 1, "diagonal": 1, "antidiagonal": 1, "quarter": 2,
                   "thirds_half": 3}


def test_fold_points_are_validated():
  with pytest.raises(ValueError, match="fractions in"):
    folds.FoldStep(((1.5, 0.0),), ((0.0, 0.0),))
  with pytest.raises(ValueError, match="1 or 2 grasps"):
    folds.FoldStep(((1, 1), (1, -1)), ((0, 0),))


def test_first_steps_grasp_the_corners_of_the_default_flat_cloth():
  config = SimConfig()
  flat = cloth.flat_vertices(config)
  action = lambda name: folds.resolve_step(folds.get(name).steps[0], flat, config)
  # Grasp points at the corners (+-0.7 m), displacements onto the opposite side.
  np.testing.assert_allclose(action("half_x"), [0.7, 0.7, 0.7, -0.7, -1.4, 0.0], atol=1e-12)
  np.testing.assert_allclose(action("half_y"), [0.7, 0.7, -0.7, 0.7, 0.0, -1.4], atol=1e-12)
  np.testing.assert_allclose(action("diagonal"), [0.7, 0.7, 0.7, 0.7, -1.4, -1.4], atol=1e-12)
  np.testing.assert_allclose(action("antidiagonal"), [0.7, -0.7, 0.7, -0.7, -1.4, 1.4],
                             atol=1e-12)
  # Thirds: the +x edge onto the vertex nearest x = -size/6 (index 7 of 21: -0.21 m).
  np.testing.assert_allclose(action("thirds_half"), [0.7, 0.7, 0.7, -0.7, -0.91, 0.0],
                             atol=1e-12)
  assert folds.vertex_of((-1, -1), config) == 0
  assert folds.vertex_of((1, 1), config) == config.num_vertices - 1
  assert folds.vertex_of((1, -1), config) == (config.grid - 1) * config.grid


def test_folds_execute_on_the_cloth_and_shrink_it(tiny_folds):
  vc = _voxel_config(TINY)
  flat = cloth.flat_vertices(TINY)
  for name, r in tiny_folds.items():
    n = folds.get(name).num_steps
    assert r.states.shape == (n + 1, TINY.num_vertices, 3) and r.actions.shape == (n, 6)
    np.testing.assert_allclose(r.states[0], flat, atol=1e-6)
    np.testing.assert_array_equal(r.goal, r.states[-1])
    # Every grasp point lies on the cloth of the state it is applied to.
    for t, (x, a) in enumerate(zip(r.states[:-1], r.actions)):
      for g in (a[0:2], a[2:4]):
        d = np.min(np.linalg.norm(x[:, :2] - g, axis=-1))
        assert d <= TINY.grasp_reach, (name, t, g, d)
    ratios = _ratios(r, vc)
    # Each step covers less of the table (a fold stacks layers).
    assert all(b < a for a, b in zip(ratios, ratios[1:])), (name, ratios)
  ratio = lambda name: _ratios(tiny_folds[name], vc)[-1]
  for name in ("half_x", "half_y", "diagonal", "antidiagonal"):
    assert 0.35 <= ratio(name) <= 0.65, (name, ratio(name))
  assert 0.2 <= ratio("quarter") <= 0.4
  assert ratio("thirds_half") <= 0.35


def test_half_folds_mirror_each_other(tiny_folds):
  # half_y is half_x with x and y swapped (the flat cloth is symmetric in x <-> y).
  a, b = tiny_folds["half_x"], tiny_folds["half_y"]
  np.testing.assert_allclose(b.actions[0], a.actions[0][[1, 0, 3, 2, 5, 4]], atol=1e-6)
  vc = _voxel_config(TINY)
  assert abs(_ratios(a, vc)[-1] - _ratios(b, vc)[-1]) <= 0.05


def test_re_executing_the_actions_reproduces_the_goal(tiny_folds):
  # The same actions from the flat cloth, alone in their batch.
  r = tiny_folds["quarter"]
  step = backends.make_batch_step_fn(backends.make_simulator(TINY, "cpu"))
  x = r.states[:1]
  for a in r.actions:
    x = step(x, a[None])
  # Up to the simulator's sensitivity to the batch a world runs in (millimetres).
  np.testing.assert_allclose(x[0], r.goal, atol=5e-3)


def test_another_simulator_config_is_refused():
  sim = backends.make_simulator(SimConfig(grid=5, size=0.4), "cpu")
  with pytest.raises(ValueError, match="another SimConfig"):
    folds.make_goals(["half_x"], TINY, sim)


@pytest.mark.slow
def test_default_cloth_covered_area():
  # The default 21 x 21 cloth of 1.4 m in the default 2 m viewport: a half or diagonal
  # fold covers about half the voxel columns of the flat cloth, a quarter fold about a
  # quarter, the letter fold then half about a sixth.
  config = SimConfig()
  results = folds.make_goals(folds.names(), config)
  vc = data_config.VoxelConfig()
  ratio = {name: _ratios(r, vc)[-1] for name, r in results.items()}
  for name in ("half_x", "half_y", "diagonal", "antidiagonal"):
    assert 0.4 <= ratio[name] <= 0.6, ratio
  assert 0.2 <= ratio["quarter"] <= 0.35, ratio
  assert 0.12 <= ratio["thirds_half"] <= 0.3, ratio
