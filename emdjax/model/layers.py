"""Building blocks of the EM*D net: periodic 3D (up-)convolutions and discretization.

Voxel maps are channels-last, ``[N, X, Y, Z, C]`` inside the modules (the public
functions of ``emd.py`` take unbatched ``[X, Y, Z]`` voxels and add ``N = 1``; under
``jax.vmap`` the convolution's batching rule folds the mapped axis into ``N``, so a
vmapped encoder runs one batched convolution, not a loop).

x and y are periodic (paper, System Architecture: the voxel space wraps around), so
every convolution pads them with the content of the opposite edges and corners; z is
not periodic (the table is below, free space above), so it is zero-padded.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_DIMS = ("NDHWC", "DHWIO", "NDHWC")
KERNEL = 3  # Table 1: 3x3x3 in every layer of E and D


def uniform(scale: float):
  """Initializer drawing from U[-scale, scale] (the paper's weight initialization)."""

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -scale, scale)

  return init


def periodic_pad(x: jax.typing.ArrayLike, width: int = 1) -> jax.Array:
  """Pads x and y periodically and z with zeros.

  Args:
    x: [..., X, Y, Z, C] voxel map(s).
    width: border width on each side of each spatial axis.

  Returns:
    [..., X + 2 width, Y + 2 width, Z + 2 width, C]: the x and y borders hold the
    opposite edges (and the corners the opposite corners), the z border zeros.
  """
  x = jnp.asarray(x)
  if x.ndim < 4:
    raise ValueError(f"periodic_pad: x must have shape [..., X, Y, Z, C], got {x.shape}")
  lead = [(0, 0)] * (x.ndim - 4)
  x = jnp.pad(x, lead + [(width, width), (width, width), (0, 0), (0, 0)], mode="wrap")
  return jnp.pad(x, lead + [(0, 0), (0, 0), (width, width), (0, 0)])


def discretize(x: jax.typing.ArrayLike, resolution: int) -> jax.Array:
  """``round(resolution * x) / resolution`` with the gradient passed straight through.

  Paper eq. (4); the backward pass is the identity (Van den Oord et al., 2017).
  """
  x = jnp.asarray(x)
  return x + jax.lax.stop_gradient(jnp.round(resolution * x) / resolution - x)


def conv_output_shape(shape: Sequence[int], strides: Sequence[int]) -> tuple[int, ...]:
  """Spatial shape after a width-1-padded 3x3x3 convolution: ``ceil(n / stride)``."""
  return tuple(-(-n // s) for n, s in zip(shape, strides))


def _kernel_and_bias(module: nn.Module, in_features: int) -> tuple[jax.Array, jax.Array]:
  """A 3x3x3 kernel ``U[-init_scale, init_scale]`` and a zero bias of ``module``."""
  kernel = module.param("kernel", uniform(module.init_scale),
                        (KERNEL,) * 3 + (in_features, module.features))
  bias = module.param("bias", nn.initializers.zeros, (module.features,), jnp.float32)
  return kernel, bias


class PeriodicConv(nn.Module):
  """3x3x3 convolution, periodic in x and y, zero-padded in z ('SAME' sizes).

  Input ``[N, X, Y, Z, C_in]``, output ``[N, ceil(X/sx), ceil(Y/sy), ceil(Z/sz), F]``.
  """

  features: int
  strides: tuple[int, int, int] = (1, 1, 1)
  init_scale: float = 0.05

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel, bias = _kernel_and_bias(self, x.shape[-1])
    y = jax.lax.conv_general_dilated(periodic_pad(x), kernel, self.strides, "VALID",
                                     dimension_numbers=_DIMS)
    return y + bias


class PeriodicUpConv(nn.Module):
  """3x3x3 up-convolution to ``out_shape``, periodic in x and y, zero-padded in z.

  ``mode="transpose"``: a transposed convolution (zeros inserted between voxels,
  then the kernel), whose overlap wraps around in x and y: the input is extended by
  its first voxel on the high side of x and y before the zeros are inserted, which is
  exactly the periodic border the dilated map needs. ``mode="resize"``: voxels are
  repeated, then a periodic stride-1 convolution (resize-convolution). Both have the
  same parameters. Up-sampling factors are ``ceil(out / in)`` per axis; a larger
  result is cropped to ``out_shape``.

  Input ``[N, X, Y, Z, C_in]``, output ``[N, *out_shape, F]``.
  """

  features: int
  out_shape: tuple[int, int, int]
  mode: str = "transpose"
  init_scale: float = 0.05

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel, bias = _kernel_and_bias(self, x.shape[-1])
    factors = tuple(-(-o // i) for o, i in zip(self.out_shape, x.shape[1:4]))
    if self.mode == "resize" or factors == (1, 1, 1):
      for axis, f in enumerate(factors):
        x = jnp.repeat(x, f, axis=axis + 1)
      y = jax.lax.conv_general_dilated(periodic_pad(x), kernel, (1, 1, 1), "VALID",
                                       dimension_numbers=_DIMS)
    elif self.mode == "transpose":
      # Factor f turns n voxels into f (n - 1) + 1 dilated entries; f n outputs of a
      # VALID 3-kernel need f n + 2. z: zero pad (1, f), as a 'SAME' transposed
      # convolution. x, y with f > 1: append the first voxel (wrap) before dilation,
      # then pad (1, 0): the low border is the wrapped trailing zero. x, y with f = 1:
      # the ordinary wrapped border.
      wrap = [(0, 0)] + [(0, 1) if f > 1 else (1, 1) for f in factors[:2]] + [(0, 0)] * 2
      x = jnp.pad(x, wrap, mode="wrap")
      pads = [(1, 0) if f > 1 else (0, 0) for f in factors[:2]] + [(1, factors[2])]
      y = jax.lax.conv_general_dilated(x, kernel, (1, 1, 1), pads, lhs_dilation=factors,
                                       dimension_numbers=_DIMS)
    else:
      raise ValueError(f"PeriodicUpConv.mode must be 'transpose' or 'resize', got {self.mode!r}")
    y = y[:, :self.out_shape[0], :self.out_shape[1], :self.out_shape[2]]
    return y + bias


def encoder_shapes(voxel_shape: Sequence[int], num_layers: int) -> list[tuple[int, ...]]:
  """Spatial shapes before and after each encoder layer: ``num_layers + 1`` entries."""
  shapes = [tuple(voxel_shape)]
  for layer in range(num_layers):
    shapes.append(conv_output_shape(shapes[-1], encoder_strides(layer)))
  return shapes


def encoder_strides(layer: int) -> tuple[int, int, int]:
  """Table 1: 2x2x1 on the first encoder layer, 2x2x2 on all others."""
  return (2, 2, 1) if layer == 0 else (2, 2, 2)


def np_periodic_pad(x: np.ndarray, width: int = 1) -> np.ndarray:
  """NumPy reference of ``periodic_pad`` for one unbatched map ``[X, Y, Z, C]``."""
  x = np.pad(x, [(width, width), (width, width), (0, 0), (0, 0)], mode="wrap")
  return np.pad(x, [(0, 0), (0, 0), (width, width), (0, 0)])
