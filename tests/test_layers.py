"""Tests of emdjax.model.layers: periodic padding, (up-)convolutions, discretization."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax.model import layers

import lax_oracle


def test_periodic_pad_matches_numpy_wrap_in_xy_and_zeros_in_z():
  x = np.random.default_rng(0).normal(size=(5, 6, 3, 2)).astype(np.float32)
  got = np.asarray(layers.periodic_pad(x))
  want = np.pad(np.pad(x, [(1, 1), (1, 1), (0, 0), (0, 0)], mode="wrap"),
                [(0, 0), (0, 0), (1, 1), (0, 0)])
  np.testing.assert_array_equal(got, want)
  np.testing.assert_array_equal(got, layers.np_periodic_pad(x))
  # Corners come from the opposite corners.
  assert got[0, 0, 1, 0] == x[-1, -1, 0, 0] and got[-1, -1, 1, 1] == x[0, 0, 0, 1]
  batched = np.asarray(layers.periodic_pad(np.stack([x, 2 * x])))
  np.testing.assert_array_equal(batched[1], 2 * want)


def test_periodic_pad_rejects_low_rank():
  with pytest.raises(ValueError, match="x must have shape"):
    layers.periodic_pad(jnp.zeros((4, 4, 4)))


def test_discretize_values_and_straight_through_gradient():
  x = jnp.array([0.0, 0.03, 0.04, -0.5, 0.97, 1 / 16])
  np.testing.assert_allclose(layers.discretize(x, 16), np.round(16 * np.asarray(x)) / 16)
  w = jnp.arange(1.0, 7.0)
  g = jax.grad(lambda x: jnp.sum(layers.discretize(x, 16) * w))(x)
  np.testing.assert_array_equal(g, w)


def _apply(module, x, key=0):
  params = module.init(jax.random.key(key), x)
  return params, module.apply(params, x)


def _np_conv_periodic(x, kernel, bias):
  """Stride-1 'SAME' 3D convolution, periodic in x, y, zero in z. x [X, Y, Z, C]."""
  padded = layers.np_periodic_pad(x)
  X, Y, Z, _ = x.shape
  out = np.zeros((X, Y, Z, kernel.shape[-1]))
  for a in range(3):
    for b in range(3):
      for c in range(3):
        out += padded[a:a + X, b:b + Y, c:c + Z] @ kernel[a, b, c]
  return out + bias


def test_periodic_conv_matches_numpy_reference_and_strides():
  x = np.random.default_rng(1).normal(size=(1, 6, 4, 5, 3)).astype(np.float32)
  conv = layers.PeriodicConv(features=2, strides=(1, 1, 1))
  params, y = _apply(conv, x)
  p = params["params"]
  want = _np_conv_periodic(x[0], np.asarray(p["kernel"]), np.asarray(p["bias"]))
  np.testing.assert_allclose(y[0], want, rtol=1e-5, atol=1e-5)
  strided = layers.PeriodicConv(features=2, strides=(2, 2, 1))
  y2 = strided.apply(params, x)
  assert y2.shape == (1, 3, 2, 5, 2)
  np.testing.assert_allclose(y2[0], want[::2, ::2, :], rtol=1e-5, atol=1e-5)


def test_periodic_conv_commutes_with_xy_rolls():
  x = np.random.default_rng(2).normal(size=(1, 8, 8, 4, 2)).astype(np.float32)
  conv = layers.PeriodicConv(features=3, strides=(2, 2, 2))
  params, y = _apply(conv, x)
  y_rolled = conv.apply(params, np.roll(x, (2, -4), axis=(1, 2)))
  np.testing.assert_allclose(y_rolled, np.roll(y, (1, -2), axis=(1, 2)), rtol=1e-5, atol=1e-5)


def _np_transposed_periodic(x, kernel, bias, factors, out_shape):
  """Scatter form: input voxel i adds w[t] to output f i + 1 - t (wrapped in x, y,
  dropped outside in z)."""
  X, Y, Z, _ = x.shape
  fx, fy, fz = factors
  big = (fx * X, fy * Y, fz * Z)
  out = np.zeros(big + (kernel.shape[-1],))
  for a in range(3):
    for b in range(3):
      for c in range(3):
        contrib = x @ kernel[a, b, c]
        for i in range(X):
          for j in range(Y):
            for k in range(Z):
              oi, oj, ok = fx * i + 1 - a, fy * j + 1 - b, fz * k + 1 - c
              if fx == 1:
                oi = i + 1 - a
              if fy == 1:
                oj = j + 1 - b
              if fz == 1:
                ok = k + 1 - c
              if 0 <= ok < big[2]:
                out[oi % big[0], oj % big[1], ok] += contrib[i, j, k]
  out = out[:out_shape[0], :out_shape[1], :out_shape[2]]
  return out + bias


@pytest.mark.parametrize("in_shape,out_shape", [((3, 2, 2), (6, 4, 4)), ((2, 2, 3), (4, 4, 3)),
                                                ((1, 1, 1), (1, 1, 1))])
def test_transposed_upconv_matches_periodic_scatter_reference(in_shape, out_shape):
  x = np.random.default_rng(3).normal(size=(1,) + in_shape + (2,)).astype(np.float32)
  up = layers.PeriodicUpConv(features=3, out_shape=out_shape, mode="transpose")
  params, y = _apply(up, x)
  assert y.shape == (1,) + out_shape + (3,)
  p = params["params"]
  factors = tuple(-(-o // i) for o, i in zip(out_shape, in_shape))
  if factors == (1, 1, 1):
    want = _np_conv_periodic(x[0], np.asarray(p["kernel"]), np.asarray(p["bias"]))
  else:
    want = _np_transposed_periodic(x[0], np.asarray(p["kernel"]), np.asarray(p["bias"]),
                                   factors, out_shape)
  np.testing.assert_allclose(y[0], want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["transpose", "resize"])
def test_upconv_commutes_with_xy_rolls(mode):
  x = np.random.default_rng(4).normal(size=(1, 4, 4, 2, 2)).astype(np.float32)
  up = layers.PeriodicUpConv(features=2, out_shape=(8, 8, 4), mode=mode)
  params, y = _apply(up, x)
  y_rolled = up.apply(params, np.roll(x, (1, 3), axis=(1, 2)))
  np.testing.assert_allclose(y_rolled, np.roll(y, (2, 6), axis=(1, 2)), rtol=1e-5, atol=1e-5)


def test_resize_upconv_is_repeat_then_periodic_conv():
  x = np.random.default_rng(5).normal(size=(1, 2, 3, 2, 2)).astype(np.float32)
  up = layers.PeriodicUpConv(features=2, out_shape=(4, 6, 4), mode="resize")
  params, y = _apply(up, x)
  p = params["params"]
  rep = np.repeat(np.repeat(np.repeat(x[0], 2, 0), 2, 1), 2, 2)
  want = _np_conv_periodic(rep, np.asarray(p["kernel"]), np.asarray(p["bias"]))
  np.testing.assert_allclose(y[0], want, rtol=1e-5, atol=1e-5)


def test_init_ranges_and_zero_bias():
  x = jnp.zeros((1, 4, 4, 4, 8))
  params = layers.PeriodicConv(features=16, init_scale=0.05).init(jax.random.key(0), x)
  k = np.asarray(params["params"]["kernel"])
  assert k.shape == (3, 3, 3, 8, 16)
  assert np.abs(k).max() <= 0.05 and np.abs(k).max() > 0.045
  np.testing.assert_array_equal(params["params"]["bias"], 0)


def test_encoder_shapes_are_the_papers():
  assert layers.encoder_shapes((32, 32, 16), 6) == [
      (32, 32, 16), (16, 16, 16), (8, 8, 8), (4, 4, 4), (2, 2, 2), (1, 1, 1), (1, 1, 1)]


def _float64(module, x):
  """(params, x) of ``module`` in float64."""
  params = jax.tree.map(lambda t: t.astype(jnp.float64), module.init(jax.random.key(0), x))
  return params, jnp.asarray(x, jnp.float64)


@pytest.mark.parametrize("shape,strides", [((8, 8, 4), (2, 2, 1)), ((4, 6, 4), (2, 2, 2)),
                                           ((5, 3, 3), (1, 1, 1)), ((5, 7, 3), (2, 2, 2))])
def test_gemm_conv_equals_xla_conv(shape, strides):
  x = np.random.default_rng(6).normal(size=(2,) + shape + (3,)).astype(np.float32)
  with jax.enable_x64(True):
    conv = layers.PeriodicConv(4, strides)
    params, x = _float64(conv, x)
    p = params["params"]
    got, want = conv.apply(params, x), lax_oracle.conv(x, p["kernel"], strides) + p["bias"]
    assert got.shape == want.shape == (2,) + layers.conv_output_shape(shape, strides) + (4,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["transpose", "resize"])
@pytest.mark.parametrize("in_shape,out_shape", [((1, 1, 1), (2, 2, 2)), ((4, 4, 4), (8, 8, 4)),
                                                ((3, 2, 5), (6, 4, 10)), ((3, 3, 3), (5, 6, 3)),
                                                ((2, 2, 2), (2, 2, 2))])
def test_gemm_upconv_equals_xla_upconv(mode, in_shape, out_shape):
  x = np.random.default_rng(7).normal(size=(2,) + in_shape + (2,)).astype(np.float32)
  with jax.enable_x64(True):
    up = layers.PeriodicUpConv(3, out_shape, mode)
    params, x = _float64(up, x)
    p = params["params"]
    got, want = up.apply(params, x), lax_oracle.up_conv(x, p["kernel"], out_shape, mode) + p["bias"]
    assert got.shape == want.shape == (2,) + out_shape + (3,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_gemm_conv_gradients_equal_xla():
  x = np.random.default_rng(8).normal(size=(1, 4, 4, 2, 2)).astype(np.float32)
  conv = layers.PeriodicConv(3, (2, 2, 2))
  up = layers.PeriodicUpConv(2, (4, 4, 2), "transpose")
  p = {"c": conv.init(jax.random.key(1), x),
       "u": up.init(jax.random.key(2), np.zeros((1, 2, 2, 1, 3), np.float32))}

  def gemm(p, x):
    return up.apply(p["u"], conv.apply(p["c"], x))

  def lax(p, x):
    c, u = p["c"]["params"], p["u"]["params"]
    h = lax_oracle.conv(x, c["kernel"], (2, 2, 2)) + c["bias"]
    return lax_oracle.up_conv(h, u["kernel"], (4, 4, 2), "transpose") + u["bias"]

  grads = {name: jax.grad(lambda p, x, f=f: jnp.sum(jnp.sin(f(p, x))), argnums=(0, 1))(p, x)
           for name, f in (("xla", lax), ("gemm", gemm))}
  for a, b in zip(jax.tree.leaves(grads["xla"]), jax.tree.leaves(grads["gemm"])):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _phase_weight_einsum(kernel, factors):
  """The GEMM weight of up_conv_gemm as the einsum with the 0/1 tables (a second,
  independent build of it)."""
  (_, tx), (_, ty), (_, tz) = (layers._axis_table(f) for f in factors)
  w = jnp.einsum("api,bqj,crk,ijkCF->cbaCpqrF", tx, ty, tz, kernel)
  return w.reshape(-1, int(np.prod(factors)) * kernel.shape[-1])


@pytest.mark.parametrize("factors", [(2, 2, 2), (2, 2, 1), (1, 1, 1), (1, 2, 2)])
def test_phase_weight_equals_table_einsum_with_both_derivatives(factors):
  kernel = jax.random.normal(jax.random.key(3), (3, 3, 3, 4, 5))
  got = layers.phase_weight(kernel, factors)
  want = _phase_weight_einsum(kernel, factors)
  np.testing.assert_array_equal(got, want)
  # Each tap sits in exactly one block: 27 C_in x F non-zero blocks of the weight.
  assert int(jnp.count_nonzero(got)) == kernel.size
  probe = jax.random.normal(jax.random.key(4), got.shape)
  grad = lambda f: jax.grad(lambda k: jnp.sum(jnp.sin(f(k, factors)) * probe))(kernel)
  np.testing.assert_array_equal(grad(layers.phase_weight), grad(_phase_weight_einsum))
  tangent = jax.random.normal(jax.random.key(5), kernel.shape)
  np.testing.assert_array_equal(jax.jvp(lambda k: layers.phase_weight(k, factors), (kernel,),
                                        (tangent,))[1],
                                _phase_weight_einsum(tangent, factors))
