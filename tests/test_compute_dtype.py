"""Tests of ModelConfig.compute_dtype: bfloat16 operands, float32 everything else."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import configs
from emdjax.model import emd, layers
from emdjax.model.config import ModelConfig
from emdjax.train import losses, trainer

from conftest import TINY_MODEL

TINY = ModelConfig(features=(4, 4, 4, 4, 4, 8), voxel_shape=(8, 8, 4), m_layers=4)
# Larger weights than the paper's init, so that the outputs are far from zero (at
# init they are ~1e-8 and any two dtypes agree) and the comparison means something.
LOUD = dataclasses.replace(TINY, conv_init=0.3, m_init=0.1, action_init=0.3)
PRODUCTS = ("dot_general", "conv_general_dilated")


class Batch(NamedTuple):
  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


def _batch(seed: int = 10, size: int = 8, shape=TINY.voxel_shape) -> Batch:
  k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
  occupancy = lambda k: (jax.random.uniform(k, (size,) + shape) < 0.3).astype(jnp.float32)
  return Batch(occupancy(k1), jax.random.uniform(k3, (size, 6), minval=-1, maxval=1),
               occupancy(k2))


def _bf16(cfg: ModelConfig) -> ModelConfig:
  return dataclasses.replace(cfg, compute_dtype="bfloat16")


def _eqns(jaxpr):
  """Every equation of a (closed) jaxpr, sub-jaxprs (pjit, scan, ...) included."""
  jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
  for eqn in jaxpr.eqns:
    yield eqn
    for value in eqn.params.values():
      for sub in value if isinstance(value, (tuple, list)) else (value,):
        if hasattr(sub, "eqns") or hasattr(getattr(sub, "jaxpr", None), "eqns"):
          yield from _eqns(sub)


def _grad_jaxpr(cfg: ModelConfig):
  params = emd.abstract_params(cfg)
  return jax.make_jaxpr(lambda p, b: losses.loss_grads(p, b, cfg, ("s", "c")))(
      params, _batch(shape=cfg.voxel_shape))


@pytest.mark.parametrize("bad", ["float16", "bf16", "float64", None])
def test_config_rejects_other_dtypes(bad):
  with pytest.raises(ValueError, match="ModelConfig.compute_dtype"):
    ModelConfig(compute_dtype=bad)
  with pytest.raises(ValueError, match="compute_dtype"):
    layers.cast_inputs(bad, jnp.ones(2))


def test_parameters_and_their_dtype_do_not_depend_on_it():
  # Same tree, shapes and float32 dtype: the same checkpoints load into either.
  assert emd.abstract_params(_bf16(configs.experiment("C4").model)) == emd.abstract_params(
      configs.experiment("C4").model)
  params = emd.init(jax.random.key(0), TINY)
  emd.check_params(params, _bf16(TINY))


@pytest.mark.parametrize("upsample", ["transpose", "resize"])
def test_which_ops_run_in_which_dtype(upsample):
  cfg = dataclasses.replace(TINY, upsample=upsample)
  # float32: no bfloat16 value anywhere (cast_inputs adds no op; bitwise equality with
  # the code before compute_dtype existed was checked once, outside the test suite).
  eqns = list(_eqns(_grad_jaxpr(cfg)))
  assert not any(v.aval.dtype == jnp.bfloat16 for e in eqns for v in e.outvars)
  # bfloat16: every forward product of E, M and D takes bfloat16 operands and returns
  # float32 (the backward products read a float32 cotangent); losses and gradients are
  # float32.
  jaxpr = _grad_jaxpr(_bf16(cfg))
  products = [e for e in _eqns(jaxpr) if e.primitive.name in PRODUCTS]
  forward = [e for e in products if all(v.aval.dtype == jnp.bfloat16 for v in e.invars)]
  # Convolutions: 2 x 6 (E on [s_before; s_after], D); M: 3 matmuls.
  assert len(forward) == 2 * len(TINY.features) + TINY.m_layers - 1
  assert all(e.outvars[0].aval.dtype == jnp.float32 for e in products)
  assert all(v.aval.dtype == jnp.float32 for v in jaxpr.jaxpr.outvars)


def test_bf16_forward_is_close_to_float32_and_not_equal():
  cfg = LOUD
  params = emd.init(jax.random.key(0), cfg)
  b = _batch()
  out = {}
  for c in (cfg, _bf16(cfg)):
    predict = jax.jit(jax.vmap(lambda s, a, c=c: emd.predict(params, s, a[None], c)))
    out[c.compute_dtype] = predict(b.s_before, b.action)
  f32, bf16 = out["float32"], out["bfloat16"]
  assert bf16.dtype == jnp.float32
  assert float(jnp.sqrt(jnp.mean(f32 ** 2))) > 0.05  # outputs far from zero
  # Measured (CPU, seeds 0-2): mse(f32, bf16) 4e-7 to 7.5e-6, loss_s
  # differs by 1.4e-5 to 3.1e-5 (of 0.31).
  assert 0 < float(losses.mse(f32, bf16)) < 1e-4
  loss = lambda p: float(losses.mse(p, b.s_after))
  assert abs(loss(f32) - loss(bf16)) < 5e-4


@pytest.mark.slow
def test_bf16_gradient_signs_agree():
  # The Manhattan update reads sign(grad) only. Paper init.
  cfg = TINY
  params = emd.init(jax.random.key(0), cfg)
  grads = {c.compute_dtype: jax.jit(lambda p, c=c: losses.loss_grads(
      p, _batch(), c, ("s", "c"))[1])(params) for c in (cfg, _bf16(cfg))}
  for g32, g16 in zip(grads["float32"], grads["bfloat16"]):
    assert jax.tree.structure(g16) == jax.tree.structure(params)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g16))
    s32 = np.concatenate([np.sign(x).ravel() for x in jax.tree.leaves(g32)])
    s16 = np.concatenate([np.sign(x).ravel() for x in jax.tree.leaves(g16)])
    used = s32 != 0
    # Measured (seeds 0-2): 0.9963-0.9997 (loss_s), 0.9985-1 (loss_c); with
    # LOUD's weights 0.978-0.9997.
    assert used.sum() > 500 and np.mean(s32[used] == s16[used]) > 0.97


@pytest.mark.slow
def test_bf16_training_reduces_the_loss():
  # C4's Manhattan steps on one fixed batch: a sheet moved by one voxel.
  cfg = _bf16(TINY_MODEL)
  train = dataclasses.replace(configs.experiment("C4").train, learning_rate=3e-3)
  sheet = jnp.zeros((8, 8, 4)).at[:3, :3, 0].set(1.0)
  move = jax.random.randint(jax.random.key(0), (16, 2), -1, 2)
  after = jax.vmap(lambda d: jnp.roll(sheet, (d[0], d[1]), axis=(0, 1)))(move)
  batch = Batch(jnp.broadcast_to(sheet, after.shape),
                jnp.concatenate([jnp.zeros((16, 4)), move.astype(jnp.float32)], axis=1), after)
  run = trainer.make_train_steps(cfg, train, lambda data, key: data, 20)
  state, out = run(trainer.init_state(cfg, train), batch)
  loss_s = np.asarray(out["loss_s"])
  # Measured: 0.0352 -> 0.0237 after 19 steps (float32: 0.0352 -> 0.0237 as well).
  assert np.all(np.isfinite(loss_s)) and loss_s[-1] < 0.8 * loss_s[0], loss_s
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.params))
