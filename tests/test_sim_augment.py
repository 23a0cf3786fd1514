"""Rotation augmentation is faithful to the simulator: rotating the state and the
action before simulating gives the rotated outcome of the original (tiny cloth)."""

import numpy as np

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
