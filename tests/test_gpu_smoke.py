"""The device machine's smoke test: one MJX warp simulation, one train step and one plan
on a CUDA GPU.

Run there with ``scripts/gpu_smoke.sh`` (``pytest -m gpu``); skipped where JAX sees no
CUDA device. A missing GPU package (jax[cuda12], warp) on a machine with a GPU fails.
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import configs
from emdjax.model import emd
from emdjax.plan import planner
from emdjax.plan.config import PlanConfig
from emdjax.sim import backends, cloth
from emdjax.sim.config import SimConfig
from emdjax.train import trainer

from conftest import TINY_MODEL

pytestmark = pytest.mark.gpu


@pytest.fixture(scope="module")
def gpu():
  try:
    devices = jax.devices("cuda")
  except RuntimeError:
    devices = []
  if not devices:
    pytest.skip("no CUDA device")
  return devices[0]


class Batch(NamedTuple):
  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


def _on(x, device) -> bool:
  return all(d == device for leaf in jax.tree.leaves(x) for d in leaf.devices())


def test_mjx_warp_simulates_like_c_mujoco(gpu):
  del gpu
  cfg = SimConfig(grid=7, settle_frames=4, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  # A corner dragged by 0.3 m, and a grasp off the cloth (nothing moves).
  acts = np.array([[-0.7, -0.7, -0.7, -0.7, 0.3, 0.3], [5.0, 5.0, 5.0, 5.0, 0.1, 0.1]])
  x = np.stack([flat] * 2)
  got = backends.make_simulator(cfg, "mjx", batch_size=2).simulate(x, acts)
  ref = backends.make_simulator(cfg, "cpu").simulate(x, acts)
  assert not got.overflow.any()
  np.testing.assert_array_equal(got.grasped, ref.grasped)
  assert got.grasped[0].any() and not got.grasped[1].any()
  np.testing.assert_array_equal(got.world_steps, ref.world_steps)
  np.testing.assert_allclose(got.vertices, ref.vertices, atol=1e-3)  # float32 vs float64
  assert np.abs(got.vertices[0] - flat).max() > 0.1  # the dragged corner moved


def test_train_step_on_the_gpu(gpu):
  e = configs.experiment("C4")
  tc = dataclasses.replace(e.train, learning_rate=1e-3)
  state = jax.device_put(trainer.init_state(TINY_MODEL, tc), gpu)
  before = jax.tree.map(np.asarray, state.params)
  shape = TINY_MODEL.voxel_shape
  s_before = jnp.zeros((16, *shape)).at[:, :3, :3, 0].set(1.0)
  batch = jax.device_put(Batch(s_before, jnp.zeros((16, 6)), jnp.roll(s_before, 1, axis=1)), gpu)
  host_state, host_batch = jax.tree.map(np.asarray, (state, batch))  # the step donates state
  step = trainer.make_train_step(TINY_MODEL, tc)
  new, losses = step(state, batch)
  assert int(new.step) == 1 and _on(new.params, gpu)
  # The same step on the CPU gives the same losses (loss_c of this untrained tiny model
  # on this batch is exactly 0 on both, so only loss_s must be positive).
  cpu = jax.devices("cpu")[0]
  _, cpu_losses = step(jax.device_put(host_state, cpu), jax.device_put(host_batch, cpu))
  assert sorted(losses) == sorted(cpu_losses) and float(losses["loss_s"]) > 0
  for k in losses:
    assert np.isfinite(float(losses[k])), k
    # (rtol: the GPU may run float32 convolutions in TF32.)
    np.testing.assert_allclose(float(losses[k]), float(cpu_losses[k]), rtol=2e-2, atol=1e-7)
  moved = [np.abs(np.asarray(a) - b).max() for a, b in zip(jax.tree.leaves(new.params),
                                                            jax.tree.leaves(before))]
  assert max(moved) == pytest.approx(1e-3, rel=1e-3)  # the Manhattan step: +-lr per leaf


def test_plan_on_the_gpu(gpu):
  model = emd.make_model(TINY_MODEL)
  params = jax.device_put(emd.init(jax.random.key(0), TINY_MODEL), gpu)
  shape = TINY_MODEL.voxel_shape
  start = jax.device_put(jnp.zeros(shape).at[:3, :3, 0].set(1.0), gpu)
  goal = jnp.roll(start, 2, axis=0)
  config = PlanConfig(max_iterations=10, patience=10, num_instances=4)
  result = planner.plan(model, params, start, goal, 2, jax.random.key(1), config)
  assert result.plan.shape == (2, 6) and _on(result.plan, gpu)
  assert np.all(np.isfinite(np.asarray(result.plan)))
  assert int(result.iterations) == 10 and np.isfinite(float(np.min(result.losses)))
