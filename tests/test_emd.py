"""Tests of emdjax.model.emd: shapes, parameter counts, pass-through, the EM^nD chain."""

import dataclasses
import functools

import jax
import jax.test_util
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import configs
from emdjax.model import emd
from emdjax.model.config import ModelConfig

import lax_oracle

TINY = ModelConfig(features=(4, 4, 4, 4, 4, 8), voxel_shape=(8, 8, 4), m_layers=4)


@functools.lru_cache(maxsize=None)
def _params(cfg: ModelConfig):
  # Initialization compiles one threefry per parameter (slow on a small CPU): reuse.
  return jax.jit(emd.init, static_argnums=1)(jax.random.key(0), cfg)


def _zero_params(cfg: ModelConfig):
  return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), emd.abstract_params(cfg))


def _expected_counts(cfg: ModelConfig) -> dict[str, int]:
  conv = lambda i, o: 27 * i * o + o
  enc_in = (1,) + cfg.features[:-1]
  encoder = sum(conv(i, o) for i, o in zip(enc_in, cfg.features))
  dec_out = tuple(reversed(cfg.features[:-1])) + (1,)
  dec_in = (cfg.features[-1],) + dec_out[:-1]
  decoder = sum(conv(i, o) for i, o in zip(dec_in, dec_out))
  size, a = cfg.latent_size, cfg.action_size
  man = 0
  num = cfg.m_layers - 1
  for k in range(num):
    width_in = size if k == 0 else 2 * size
    width_out = size if k == num - 1 else 2 * size
    man += width_in * width_out + width_out
    if k == 0 or cfg.action_every_layer:
      man += a * width_out
  return {"encoder": encoder, "manipulator": man, "decoder": decoder}


# Table 1 sizes: E and D are the same for all; M depends on C0 (action once), C2 (5 layers).
PAPER_COUNTS = {"C0": 8_403_456, "C1": 8_449_536, "C2": 3_170_816, "C3": 8_449_536,
                "C4": 8_449_536, "C5": 8_449_536, "C6": 8_449_536, "C7": 8_449_536,
                "C4-occ": 8_449_536}


@pytest.mark.parametrize("name", [n for n in configs.EXPERIMENTS if n != "C4-small"])
def test_param_counts_per_configuration(name):
  cfg = configs.experiment(name).model
  params = emd.abstract_params(cfg)
  counts = {m: emd.param_count(params[m]) for m in emd.MODULES}
  assert counts == _expected_counts(cfg)
  assert counts["encoder"] == 4_729_696 and counts["decoder"] == 4_729_185
  assert counts["manipulator"] == PAPER_COUNTS[name]
  # Table 1 widths: input 512 + 6, hidden 512 + 512 (+ 6), output 512.
  man = params["manipulator"]
  assert man["state_0"]["kernel"].shape == (512, 1024)
  assert man["action_0"]["kernel"].shape == (6, 1024)
  last = cfg.m_layers - 2
  assert man[f"state_{last}"]["kernel"].shape == (1024, 512)
  assert ("action_1" in man) == cfg.action_every_layer


def test_small_configuration_counts():
  # C4-small (beyond the paper): half of C4's encoder maps, latent 224; counted by hand
  # from the layer shapes (the formula above is checked against Table 1 for the rest).
  cfg = configs.experiment("C4-small").model
  params = emd.abstract_params(cfg)
  counts = {m: emd.param_count(params[m]) for m in emd.MODULES}
  assert counts == _expected_counts(cfg)
  # M: 10 layers, latent 224, hidden 448: 224*448 + 7*448*448 + 448*224, plus biases,
  # plus 6 action weights into each of the 9 updated layers.
  man = 224 * 448 + 7 * 448 * 448 + 448 * 224 + 8 * 448 + 224 + 6 * (8 * 448 + 224)
  assert counts["manipulator"] == man == 1_632_288
  assert sum(counts.values()) == 3_776_609


def test_real_size_shapes():
  cfg = configs.experiment("C4").model
  params = emd.abstract_params(cfg)
  voxels = jax.ShapeDtypeStruct((32, 32, 16), jnp.float32)
  actions = jax.ShapeDtypeStruct((3, 6), jnp.float32)
  assert jax.eval_shape(lambda p, v: emd.encode(p, v, cfg), params, voxels).shape == (512,)
  out = jax.eval_shape(lambda p, v, a: emd.predict(p, v, a, cfg), params, voxels, actions)
  assert out.shape == (32, 32, 16) and out.dtype == jnp.float32
  latents = jax.eval_shape(lambda p, a: emd.rollout(p, jnp.zeros(512), a, cfg), params, actions)
  assert latents.shape == (3, 512)


def test_encoder_output_is_discretized_tanh():
  params = _params(TINY)
  voxels = jnp.zeros(TINY.voxel_shape).at[2:5, 1:7, 0].set(1.0)
  latent = emd.encode(params, voxels, TINY)
  raw = emd.encode(params, voxels, dataclasses.replace(TINY, discretize=False))
  np.testing.assert_array_equal(latent, jnp.round(raw * 16) / 16)
  assert jnp.all(jnp.abs(raw) < 1) and jnp.any(raw != 0)


def test_init_ranges():
  cfg = dataclasses.replace(TINY, features=(4, 4, 4, 4, 4, 64))
  params = _params(cfg)
  man = params["manipulator"]
  for k in range(cfg.m_layers - 1):
    w = np.asarray(man[f"state_{k}"]["kernel"])
    assert 0.0009 < np.abs(w).max() <= 0.001
    np.testing.assert_array_equal(man[f"state_{k}"]["bias"], 0)
    a = np.asarray(man[f"action_{k}"]["kernel"])
    assert 0.04 < np.abs(a).max() <= 0.05
  w = np.asarray(params["encoder"]["conv_1"]["kernel"])
  assert 0.045 < np.abs(w).max() <= 0.05


@pytest.mark.parametrize("every", [True, False])
def test_manipulator_passes_input_through_with_zero_weights(every):
  cfg = dataclasses.replace(TINY, action_every_layer=every)
  zero = _zero_params(cfg)
  latent = jnp.round(jax.random.uniform(jax.random.key(1), (8,), minval=-1, maxval=1) * 16) / 16
  action = jax.random.normal(jax.random.key(2), (6,))
  np.testing.assert_array_equal(emd.manipulate(zero, latent, action, cfg), latent)
  cont = dataclasses.replace(cfg, discretize=False)
  x = jax.random.normal(jax.random.key(3), (8,))
  np.testing.assert_array_equal(emd.manipulate(zero, x, action, cont), x)


def test_no_residual_has_no_pass_through():
  cfg = dataclasses.replace(TINY, residual=False)
  zero = _zero_params(cfg)
  out = emd.manipulate(zero, jnp.full((8,), 0.5), jnp.ones(6), cfg)
  np.testing.assert_array_equal(out, 0)


def test_action_changes_output_and_discretization_toggle():
  params = _params(TINY)
  latent = jnp.zeros(8)
  a = emd.manipulate(params, latent, jnp.ones(6), dataclasses.replace(TINY, discretize=False))
  b = emd.manipulate(params, latent, -jnp.ones(6), dataclasses.replace(TINY, discretize=False))
  assert not np.allclose(a, b)
  c = emd.manipulate(params, latent, jnp.ones(6), TINY)
  np.testing.assert_array_equal(c, jnp.round(a * 16) / 16)


def test_rollout_and_predict_equal_explicit_loop():
  params = _params(TINY)
  voxels = (jax.random.uniform(jax.random.key(1), TINY.voxel_shape) < 0.2).astype(jnp.float32)
  actions = jax.random.normal(jax.random.key(2), (3, 6))
  latent = emd.encode(params, voxels, TINY)
  want, c = [], latent
  for a in actions:
    c = emd.manipulate(params, c, a, TINY)
    want.append(c)
  np.testing.assert_allclose(emd.rollout(params, latent, actions, TINY), jnp.stack(want),
                             atol=1e-6)
  np.testing.assert_allclose(emd.predict(params, voxels, actions, TINY),
                             emd.decode(params, want[-1], TINY), atol=1e-6)
  np.testing.assert_allclose(emd.predict(params, voxels, jnp.zeros((0, 6)), TINY),
                             emd.decode(params, latent, TINY), atol=1e-6)
  model = emd.make_model(TINY)
  np.testing.assert_array_equal(model.decode(params, model.manipulate(
      params, model.encode(params, voxels), actions[0])),
                                emd.decode(params, want[0], TINY))


def test_vmap_equals_loop_and_is_one_batched_convolution():
  cfg, op = TINY, "dot_general"
  params = _params(TINY)
  voxels = (jax.random.uniform(jax.random.key(1), (5,) + TINY.voxel_shape) < 0.2).astype(
      jnp.float32)
  batched = jax.vmap(emd.encode, in_axes=(None, 0, None))(params, voxels, cfg)
  for i in range(5):
    np.testing.assert_allclose(batched[i], emd.encode(params, voxels[i], cfg), atol=1e-6)
  jaxpr = jax.make_jaxpr(lambda v: jax.vmap(emd.encode, in_axes=(None, 0, None))(
      params, v, cfg))(voxels)
  convs = [e for e in jaxpr.eqns if e.primitive.name == op]
  assert len(convs) == len(TINY.features)  # one per layer, over the whole batch
  assert all(e.outvars[0].aval.shape[0] == 5 for e in convs)
  assert not any(e.primitive.name in ("while", "scan") for e in jaxpr.eqns)


def test_gemm_convolutions_give_the_model_of_xla_convolutions():
  params = _params(TINY)
  voxels = (jax.random.uniform(jax.random.key(2), TINY.voxel_shape) < 0.3).astype(jnp.float32)
  actions = jax.random.uniform(jax.random.key(3), (2, 6), minval=-1, maxval=1)
  gemm = emd.predict(params, voxels, actions, TINY)
  with lax_oracle.layers_by_lax():
    xla = emd.predict(params, voxels, actions, TINY)
  assert not np.array_equal(gemm, xla)  # the oracle ran
  np.testing.assert_allclose(gemm, xla, atol=1e-5)


def test_jit_compiles_once():
  traces = []

  @jax.jit
  def f(params, voxels, actions):
    traces.append(1)
    return emd.predict(params, voxels, actions, TINY)

  params = _params(TINY)
  f(params, jnp.zeros(TINY.voxel_shape), jnp.zeros((2, 6)))
  f(params, jnp.ones(TINY.voxel_shape), jnp.ones((2, 6)))
  assert len(traces) == 1


@pytest.mark.slow
def test_chain_gradients_float64():
  with jax.enable_x64(True):
    cfg = dataclasses.replace(TINY, discretize=False)
    params = jax.tree.map(lambda x: x.astype(jnp.float64),
                          _params(TINY))
    voxels = (jax.random.uniform(jax.random.key(1), cfg.voxel_shape) < 0.3).astype(jnp.float64)
    actions = jax.random.normal(jax.random.key(2), (2, 6), jnp.float64)
    target = jnp.roll(voxels, 1, axis=0)

    def loss(params, actions):
      return jnp.mean((emd.predict(params, voxels, actions, cfg) - target) ** 2)

    jax.test_util.check_grads(jax.jit(loss), (params, actions), order=1, modes=("rev",),
                              atol=1e-6, rtol=1e-4)


def test_check_params_names_the_mismatch():
  params = _params(TINY)
  emd.check_params(params, TINY)
  with pytest.raises(ValueError, match="missing"):
    emd.check_params(params, dataclasses.replace(TINY, m_layers=5))
  with pytest.raises(ValueError, match="shape"):
    emd.check_params(params, dataclasses.replace(TINY, features=(4, 4, 4, 4, 4, 16)))


def test_bad_inputs_name_the_argument():
  params = _params(TINY)
  with pytest.raises(ValueError, match="voxels must have shape"):
    emd.encode(params, jnp.zeros((2,) + TINY.voxel_shape), TINY)
  with pytest.raises(ValueError, match="action must have shape"):
    emd.manipulate(params, jnp.zeros(8), jnp.zeros(5), TINY)
  with pytest.raises(ValueError, match="actions must have shape"):
    emd.rollout(params, jnp.zeros(8), jnp.zeros(6), TINY)
  with pytest.raises(ValueError, match="upsample"):
    ModelConfig(upsample="bilinear")
  with pytest.raises(ValueError, match="voxel_shape"):
    ModelConfig(voxel_shape=(32, 32))


def test_make_model_equal_for_equal_configs():
  # Equal models are one static argument to jit: no recompilation per make_model call.
  a, b = emd.make_model(ModelConfig()), emd.make_model(ModelConfig())
  assert a == b and hash(a) == hash(b)
  assert a != emd.make_model(ModelConfig(discretize=False))


@pytest.mark.parametrize("name,dtype", [
    ("C4", "float32"), ("C0", "float32"), ("C1", "float32"),
    pytest.param("C4", "bfloat16", marks=pytest.mark.slow)])
def test_prepare_gives_the_same_manipulation_and_action_gradient(name, dtype):
  base = configs.experiment(name).model
  cfg = dataclasses.replace(TINY, action_every_layer=base.action_every_layer,
                            residual=base.residual, compute_dtype=dtype)
  params = _params(dataclasses.replace(cfg, compute_dtype="float32"))
  prepared = emd.prepare(params, cfg)
  # The encoder passes through; M's transitions are stacked, the contraction padded
  # to a multiple of 32 with zero rows, in the compute dtype; the decoder's GEMM
  # up-convolutions (TINY: the last three, factor 2) carry their GEMM weights.
  assert prepared["encoder"] is params["encoder"]
  dec = prepared["decoder"]
  assert [sorted(dec[f"upconv_{k}"]) for k in range(6)] == (
      [["bias", "kernel"]] * 3 + [["bias", "phase_weight"]] * 3)
  w = dec["upconv_5"]["phase_weight"]
  # factors (2, 2, 1): shifts 2 x 2 x 3 of 4 input features, phases 2 x 2 x 1 of 1.
  assert w.dtype == jnp.dtype(dtype) and w.shape == (12 * 4, 4 * 1)
  transitions = prepared["manipulator"]["prepared_transitions"]
  assert len(transitions) == cfg.m_layers - 1
  size = cfg.latent_size
  for k, (kernel, bias) in enumerate(transitions):
    rows = (size if k == 0 else 2 * size) + (6 if k == 0 or cfg.action_every_layer else 0)
    assert kernel.shape[0] % 32 == 0 and rows <= kernel.shape[0] < rows + 32
    assert kernel.dtype == jnp.dtype(dtype) and bias.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(kernel[rows:], np.float32), 0.0)
  assert emd.prepare(prepared, cfg) is prepared  # already prepared: unchanged
  latent = jax.random.uniform(jax.random.key(3), (size,), minval=-1, maxval=1)
  action = jax.random.uniform(jax.random.key(4), (6,), minval=-1, maxval=1)
  raw = dataclasses.replace(cfg, discretize=False)
  for c in (cfg, raw):
    np.testing.assert_allclose(emd.manipulate(prepared, latent, action, c),
                               emd.manipulate(params, latent, action, c), atol=1e-6)
  loss = lambda p, a: jnp.sum(jnp.sin(emd.manipulate(p, latent, a, raw)))
  np.testing.assert_allclose(jax.grad(loss, 1)(prepared, action),
                             jax.grad(loss, 1)(params, action), rtol=1e-5, atol=1e-6)
  model = emd.make_model(cfg)
  np.testing.assert_allclose(model.manipulate(model.prepare(params), latent, action),
                             model.manipulate(params, latent, action), atol=1e-6)
  # The decoder's weights hold the same numbers, placed: the same voxels and latent
  # gradients (both modes, as the voxel planner takes them), bit for bit.
  np.testing.assert_array_equal(emd.decode(prepared, latent, cfg),
                                emd.decode(params, latent, cfg))
  voxel_loss = lambda p, z: jnp.sum(jnp.sin(emd.decode(p, z, cfg)))
  np.testing.assert_array_equal(jax.grad(voxel_loss, 1)(prepared, latent),
                                jax.grad(voxel_loss, 1)(params, latent))
  np.testing.assert_array_equal(
      jax.jvp(lambda z: voxel_loss(prepared, z), (latent,), (action.sum() + latent,))[1],
      jax.jvp(lambda z: voxel_loss(params, z), (latent,), (action.sum() + latent,))[1])
