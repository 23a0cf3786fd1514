"""Rotation augmentation is faithful to the simulator: rotating the state and the
action before simulating gives the rotated outcome of the original (tiny cloth)."""

import numpy as np
import pytest

from emdjax.data import augment
from emdjax.sim import backends, cloth
from emdjax.sim.config import SimConfig


def test_rotated_action_gives_rotated_outcome():
  config = SimConfig(grid=7)
  flat = cloth.flat_vertices(config).astype(np.float64)
  corner = flat[0, :2]
  action = np.array([*corner, *corner, 0.6, 0.5])  # one-handed corner fold
  angle, mirror = 1.1, True
  r_flat, r_action = augment.rotate_mirror(flat, action, angle, mirror)
  step = backends.make_batch_step_fn(backends.make_simulator(config, "cpu"))
  out = step(np.stack([flat, np.asarray(r_flat)]),
             np.stack([action, np.asarray(r_action)]).astype(np.float64))
  expected, _ = augment.rotate_mirror(out[0], action, angle, mirror)
  moved = np.abs(out[0] - flat).max()
  err = np.abs(np.asarray(expected) - out[1]).max()
  assert moved > 0.2  # the manipulation really moved the cloth
  print(f"moved {moved:.3f} m, rotated-outcome difference {err:.2e} m")
  assert err < 0.02, f"rotated outcome differs by {err:.4f} m"


def _failure_grasps(vertices, num, seed=0):
  """Grasp points of ``num`` failure-to-grasp examples made on ``vertices``."""
  import jax  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  vc = data_config.VoxelConfig()
  ac = data_config.AugmentConfig()
  keys = jax.random.split(jax.random.key(seed), num)
  action = np.zeros(6, np.float32)
  acts = jax.vmap(lambda k: augment.failure_action(k, vertices, action, 2, vc, ac))(keys)
  return np.asarray(acts, np.float64), ac


@pytest.mark.parametrize("grid", [7, 21])
def test_failure_examples_grasp_nothing_in_the_simulator(grid):
  from emdjax.sim import manipulation as manip  # pylint: disable=g-import-not-at-top
  config = SimConfig(grid=grid)
  flat = cloth.flat_vertices(config).astype(np.float32)
  acts, ac = _failure_grasps(flat, 256)
  augment.check_failure_radius(ac, config.grasp_reach)  # the defaults agree
  mask = manip.grasp_mask(np.broadcast_to(flat, (256,) + flat.shape).astype(np.float64),
                          acts, config.pick_radius, config.snap_radius)
  assert not mask.any()
  # With a pick radius whose reach exceeds the failure radius, some would grasp, and
  # the check refuses the pair.
  wide = SimConfig(grid=grid, pick_radius=0.06)
  assert wide.grasp_reach > ac.off_cloth_radius
  mask = manip.grasp_mask(np.broadcast_to(flat, (256,) + flat.shape).astype(np.float64),
                          acts, wide.pick_radius, wide.snap_radius)
  assert mask.any()
  with pytest.raises(ValueError, match="off_cloth_radius"):
    augment.check_failure_radius(ac, wide.grasp_reach)


def test_grasp_reach():
  assert SimConfig(grid=21).grasp_reach == pytest.approx(1.4 / 20 / 2**0.5)
  assert SimConfig(grid=7).grasp_reach == pytest.approx(0.05)  # the snap cap
  assert SimConfig(grid=81).grasp_reach == pytest.approx(0.025)  # the pick radius
  assert SimConfig(grid=7, grasp_snap=False).grasp_reach == pytest.approx(0.025)


def test_training_refuses_a_dataset_whose_grasps_reach_the_failure_points(tmp_path):
  import dataclasses  # pylint: disable=g-import-not-at-top
  from emdjax import configs  # pylint: disable=g-import-not-at-top
  from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
  from emdjax.train import trainer  # pylint: disable=g-import-not-at-top
  sim = SimConfig(grid=7, pick_radius=0.04)
  splits = {"train": (0, 1), "test": (1, 2), "validation": (2, 3)}
  dataset.DatasetWriter(str(tmp_path), {"seed": 0}, 3, 3, sim.num_vertices, 3, splits,
                        extra={"sim_config": dataclasses.asdict(sim)})
  with pytest.raises(ValueError, match="grasp reach"):
    trainer.dataset_inputs(configs.experiment("C4"), str(tmp_path))


def test_sim_config_from_dict():
  import dataclasses  # pylint: disable=g-import-not-at-top
  config = SimConfig(grid=9, friction=0.5)
  assert SimConfig.from_dict(dataclasses.asdict(config)) == config
  with pytest.raises(ValueError, match="unknown SimConfig fields"):
    SimConfig.from_dict({**dataclasses.asdict(config), "wind": 1.0})
