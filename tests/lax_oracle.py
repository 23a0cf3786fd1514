"""XLA's convolutions as the oracle the model's GEMM convolutions are tested against:
``conv`` and ``up_conv`` compute ``layers.PeriodicConv`` and ``layers.PeriodicUpConv``
(without bias) with ``lax.conv_general_dilated``; ``layers_by_lax`` runs a whole model
with them in place of the GEMMs."""

import contextlib

import flax.linen as nn
import jax
import jax.numpy as jnp

from emdjax.model import layers

_DIMS = ("NDHWC", "DHWIO", "NDHWC")


def conv(x, kernel, strides):
  """The oracle of ``PeriodicConv``: XLA's convolution of the periodically padded map."""
  return jax.lax.conv_general_dilated(layers.periodic_pad(x), kernel, strides, "VALID",
                                      dimension_numbers=_DIMS)


def up_conv(x, kernel, out_shape, mode):
  """The oracle of ``PeriodicUpConv`` (no bias): XLA's transposed convolution, its
  overlap wrapped in x and y, or repeated voxels then ``conv``; cropped."""
  factors = tuple(-(-o // i) for o, i in zip(out_shape, x.shape[1:4]))
  if mode == "resize" or factors == (1, 1, 1):
    for axis, f in enumerate(factors):
      x = jnp.repeat(x, f, axis=axis + 1)
    y = conv(x, kernel, (1, 1, 1))
  else:
    # Factor f turns n voxels into f (n - 1) + 1 dilated entries; f n outputs of a
    # VALID 3-kernel need f n + 2. z: zero pad (1, f). x, y with f > 1: append the
    # first voxel (wrap) before dilation, then pad (1, 0); with f = 1: the ordinary
    # wrapped border.
    wrap = [(0, 0)] + [(0, 1) if f > 1 else (1, 1) for f in factors[:2]] + [(0, 0)] * 2
    x = jnp.pad(x, wrap, mode="wrap")
    pads = [(1, 0) if f > 1 else (0, 0) for f in factors[:2]] + [(1, factors[2])]
    y = jax.lax.conv_general_dilated(x, kernel, (1, 1, 1), pads, lhs_dilation=factors,
                                     dimension_numbers=_DIMS)
  return y[:, :out_shape[0], :out_shape[1], :out_shape[2]]


def _interceptor(next_fun, args, kwargs, context):
  module = context.module
  if context.method_name != "__call__" or not isinstance(
      module, (layers.PeriodicConv, layers.PeriodicUpConv)):
    return next_fun(*args, **kwargs)
  (x,) = args
  kernel = module.get_variable("params", "kernel")
  bias = module.get_variable("params", "bias")
  if isinstance(module, layers.PeriodicConv):
    return conv(x, kernel, module.strides) + bias
  return up_conv(x, kernel, module.out_shape, module.mode) + bias


@contextlib.contextmanager
def layers_by_lax():
  """Within it, every ``PeriodicConv`` and ``PeriodicUpConv`` applied (from unprepared
  parameters) computes by ``conv`` / ``up_conv``."""
  with nn.intercept_methods(_interceptor):
    yield
