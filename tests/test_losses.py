"""Tests of emdjax.train.losses: the losses, their routing and one-pass gradients."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import configs
from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.train import losses

TINY = ModelConfig(features=(4, 4, 4, 4, 4, 8), voxel_shape=(8, 8, 4), m_layers=3,
                   discretize=False)


class Batch(NamedTuple):
  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


def _batch(b=3):
  k1, k2, k3 = jax.random.split(jax.random.key(7), 3)
  s = (jax.random.uniform(k1, (b,) + TINY.voxel_shape) < 0.3).astype(jnp.float32)
  return Batch(s, jax.random.normal(k2, (b, 6)), jnp.roll(s, 1, axis=1))


@pytest.fixture(scope="module")
def params():
  return jax.jit(emd.init, static_argnums=1)(jax.random.key(0), TINY)


def test_binary_error_hand_example():
  pred = jnp.array([0.2, 0.6, -0.3, 1.4])
  target = jnp.array([0.0, 0.0, 1.0, 1.0])
  np.testing.assert_allclose(losses.binary_error(pred, target), 0.5)


def test_masks_per_configuration():
  assert losses.loss_names(configs.experiment("C4").train) == ("s", "c")
  assert losses.loss_names(configs.experiment("C5").train) == ("s",)
  assert losses.loss_names(configs.experiment("C6").train) == ("s", "r")
  m = losses.masks(("s", "c", "r"))
  assert m[0] == {"encoder": True, "manipulator": True, "decoder": True}
  assert m[1] == {"encoder": False, "manipulator": True, "decoder": False}
  assert m[2] == {"encoder": True, "manipulator": False, "decoder": True}
  with pytest.raises(ValueError, match="unknown loss 'x'"):
    losses.masks(("x",))


def _mean(fn, params, batch, *fields):
  return jnp.mean(jax.vmap(lambda *a: fn(params, *a, TINY))(*(getattr(batch, f) for f in fields)))


def _close(a, b):
  jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-7), a, b)


@pytest.mark.parametrize("names", [("s", "c"), ("s", "r")])
def test_loss_grads_equal_separate_gradients(params, names):
  batch = _batch()
  got, grads = jax.jit(losses.loss_grads, static_argnums=(2, 3))(params, batch, TINY, names)
  fields = ("s_before", "action", "s_after")
  # The references run jitted: op by op, their compiles take a minute.
  ref_s = jax.jit(lambda p: _mean(losses.loss_s, p, batch, *fields))
  np.testing.assert_allclose(got["loss_s"], ref_s(params), rtol=1e-5)
  _close(grads[0], jax.jit(jax.grad(ref_s))(params))
  if names[1] == "c":
    ref_c = jax.jit(lambda p: _mean(losses.loss_c, p, batch, *fields))
    np.testing.assert_allclose(got["loss_c"], ref_c(params), rtol=1e-5)
    _close(grads[1]["manipulator"], jax.jit(jax.grad(ref_c))(params)["manipulator"])
  else:
    ref_r = jax.jit(lambda p: _mean(losses.loss_r, p, batch, "s_before", "s_after"))
    np.testing.assert_allclose(got["loss_r"], ref_r(params), rtol=1e-5)
    g = jax.jit(jax.grad(ref_r))(params)
    _close({k: grads[1][k] for k in ("encoder", "decoder")},
           {k: g[k] for k in ("encoder", "decoder")})
    # loss_r does not depend on M.
    jax.tree.map(lambda x: np.testing.assert_array_equal(x, 0), g["manipulator"])


def test_loss_grads_straight_through_with_discretization(params):
  cfg = dataclasses.replace(TINY, discretize=True)
  _, grads = jax.jit(losses.loss_grads, static_argnums=(2, 3))(params, _batch(), cfg, ("s",))
  assert all(bool(jnp.any(g != 0)) for g in jax.tree.leaves(grads[0]["encoder"])[:2])


def test_example_metrics_consistent(params):
  batch = _batch(2)
  args = (params, batch.s_before[0], batch.action[0], batch.s_after[0], TINY)
  m = jax.jit(losses.example_metrics, static_argnums=4)(*args)
  np.testing.assert_allclose(m["pred_mse"], jax.jit(losses.loss_s, static_argnums=4)(*args),
                             rtol=1e-6)
  assert set(m) == {"loss_c", "rec_before_mse", "rec_before_binary", "rec_after_mse",
                    "rec_after_binary", "pred_mse", "pred_binary"}


def test_loss_grads_bad_arguments(params):
  with pytest.raises(ValueError, match="names must be"):
    losses.loss_grads(params, _batch(), TINY, ("c",))
  bad = Batch(jnp.zeros((2, 8, 8, 4)), jnp.zeros((3, 6)), jnp.zeros((2, 8, 8, 4)))
  with pytest.raises(ValueError, match="batch must hold"):
    losses.loss_grads(params, bad, TINY, ("s",))
