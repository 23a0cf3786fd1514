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

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from emdjax.model.config import COMPUTE_DTYPES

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


def cast_inputs(compute_dtype: str, *operands: jax.Array) -> tuple[tuple[jax.Array, ...], Any]:
  """The operands of one matrix product or convolution in ``compute_dtype``, and the
  ``preferred_element_type`` to give that product (``ModelConfig.compute_dtype``).

  ``"float32"``: the operands unchanged and ``None``, so no op is added and the model
  computes exactly what it computed before ``compute_dtype`` existed (float64 under
  x64 too). ``"bfloat16"``: the operands cast to bfloat16 and ``jnp.float32``, so the
  product accumulates and returns float32: what follows (bias, tanh, discretization,
  losses) stays float32, and gradients reach the float32 parameters through the cast
  (rounded to bfloat16 on the way; JAX runs the backward products on the float32
  cotangent with the bfloat16 operands upcast).

  Returns:
    ``(operands, preferred_element_type)``.
  """
  if compute_dtype not in COMPUTE_DTYPES:
    raise ValueError(f"compute_dtype must be one of {COMPUTE_DTYPES}, got {compute_dtype!r}")
  if compute_dtype == "float32":
    return operands, None
  return tuple(jnp.asarray(x).astype(compute_dtype) for x in operands), jnp.float32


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
  compute_dtype: str = "float32"  # operands of the convolution (cast_inputs)

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel, bias = _kernel_and_bias(self, x.shape[-1])
    return conv_gemm(x, kernel, self.strides, self.compute_dtype) + bias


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
  compute_dtype: str = "float32"  # operands of the convolution (cast_inputs)

  def _factors(self, in_shape: Sequence[int]) -> tuple[int, ...]:
    """Up-sampling factor per axis for an input of spatial shape ``in_shape``."""
    return tuple(-(-o // i) for o, i in zip(self.out_shape, in_shape))

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    factors = self._factors(x.shape[1:4])
    if self.has_variable("params", PHASE_WEIGHT):  # prepared (emd.prepare, self.prepared)
      bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
      y = up_conv_gemm(x, None, factors, self.compute_dtype,
                       weight=self.get_variable("params", PHASE_WEIGHT))
    else:
      kernel, bias = _kernel_and_bias(self, x.shape[-1])
      y = self._up_conv(x, kernel, factors)
    y = y[:, :self.out_shape[0], :self.out_shape[1], :self.out_shape[2]]
    return y + bias

  def _up_conv(self, x: jax.Array, kernel: jax.Array, factors: tuple[int, ...]) -> jax.Array:
    if self.mode == "resize" or factors == (1, 1, 1):
      for axis, f in enumerate(factors):
        x = jnp.repeat(x, f, axis=axis + 1)
      return conv_gemm(x, kernel, (1, 1, 1), self.compute_dtype)
    if self.mode == "transpose":
      return up_conv_gemm(x, kernel, factors, self.compute_dtype)
    raise ValueError(f"PeriodicUpConv.mode must be 'transpose' or 'resize', got {self.mode!r}")

  def prepared(self, kernel: jax.Array, in_shape: Sequence[int]) -> jax.Array | None:
    """The GEMM weight ``__call__`` would build from ``kernel`` for an input of spatial
    shape ``in_shape`` (``phase_weight``, in the compute dtype), or None where this
    layer does not multiply by one (not a transposed up-convolution)."""
    factors = self._factors(in_shape)
    if self.mode != "transpose" or factors == (1, 1, 1):
      return None
    (w,), _ = cast_inputs(self.compute_dtype, phase_weight(kernel, factors))
    return w


# The parameter name of a prepared up-convolution's GEMM weight (PeriodicUpConv.prepared;
# it replaces the layer's "kernel", for calls that never train it, e.g. a planner's).
PHASE_WEIGHT = "phase_weight"


def conv_gemm(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
              compute_dtype: str = "float32") -> jax.Array:
  """``PeriodicConv``'s convolution as one matrix product (im2col).

  The periodically padded map is unfolded one axis at a time: the 3 taps along an
  axis are strided slices concatenated along channels, so after x, y and z every
  output voxel holds its 27 x C_in inputs (9 slices and 3 concatenations, not 27
  slices: fewer ops to compile). One GEMM with the kernel reshaped to
  ``[27 C_in, F]`` then replaces the 3D convolution.

  Args:
    x: [N, X, Y, Z, C_in].
    kernel: [3, 3, 3, C_in, F] (``DHWIO``, taps in cross-correlation order).
    strides: per spatial axis.
    compute_dtype: operand dtype (``cast_inputs``); the unfolding runs in it too.

  Returns:
    [N, ceil(X/sx), ceil(Y/sy), ceil(Z/sz), F]: the periodic convolution (equal to XLA's
    ``conv_general_dilated`` of the padded map up to float rounding; the tests' oracle).
  """
  (x, kernel), acc = cast_inputs(compute_dtype, x, kernel)
  out = conv_output_shape(x.shape[1:4], strides)
  cols = periodic_pad(x)
  for axis, (s, o) in enumerate(zip(strides, out)):
    window = [slice(None)] * cols.ndim
    taps = []
    for t in range(KERNEL):
      window[axis + 1] = slice(t, t + s * (o - 1) + 1, s)
      taps.append(cols[tuple(window)])
    cols = jnp.concatenate(taps, axis=-1)  # channels [tap of this axis, earlier ones]
  # Channels are ordered [kz, ky, kx, C_in].
  w = kernel.transpose(2, 1, 0, 3, 4).reshape(-1, kernel.shape[-1])
  return jnp.einsum("nxyzk,kf->nxyzf", cols, w, preferred_element_type=acc)


def _phase_taps(factor: int) -> list[list[tuple[int, int]]]:
  """Per output phase ``p`` of a transposed convolution with one axis' ``factor``:
  the (kernel tap ``k``, input shift ``d``) pairs with ``y[f i + p] += w[k] x[i + d]``.

  Follows from ``PeriodicUpConv``'s dilated form: the dilated map holds ``x[j]`` at
  ``1 + f j``, and output ``o`` reads it at ``o + k``; for ``f = 1`` the shift is
  ``k - 1`` (an ordinary 'SAME' convolution).
  """
  return [[(k, (p + k - 1) // factor) for k in range(KERNEL) if (p + k - 1) % factor == 0]
          for p in range(factor)]


def _axis_table(factor: int) -> tuple[list[int], np.ndarray]:
  """The input shifts of one axis and the 0/1 table ``[shift, phase, tap]`` of which
  kernel tap carries which shift to which output phase (``_phase_taps``)."""
  taps = _phase_taps(factor)
  shifts = sorted({d for pairs in taps for _, d in pairs})
  table = np.zeros((len(shifts), factor, KERNEL), np.float32)
  for p, pairs in enumerate(taps):
    for k, d in pairs:
      table[shifts.index(d), p, k] = 1
  return shifts, table


def _shifted(x: jax.Array, axis: int, d: int) -> jax.Array:
  """``x`` moved by ``-d`` along spatial ``axis`` (so voxel ``i`` holds ``x[i + d]``):
  wrapped in x and y, zero beyond z's ends."""
  if d == 0:
    return x
  if axis < 2:
    return jnp.roll(x, -d, axis=axis + 1)
  n = x.shape[axis + 1]
  pad = [(0, 0)] * x.ndim
  pad[axis + 1] = (max(-d, 0), max(d, 0))
  return jax.lax.slice_in_dim(jnp.pad(x, pad), max(d, 0), max(d, 0) + n, axis=axis + 1)


def _phase_index(factors: tuple[int, ...]) -> np.ndarray:
  """Where ``phase_weight`` takes each block from: ``index[c, b, a, p, q, r]`` is the
  flat kernel tap (``9 i + 3 j + k`` of ``kernel[i, j, k]``) placed at z/y/x shifts
  ``(c, b, a)`` and x/y/z phases ``(p, q, r)``, or 27 (a zero block). Per axis, phase
  ``p`` and shift ``d`` fix the tap (``k = f d - p + 1``), so a block holds one tap at
  most, and every tap lands in exactly one block.
  """
  (_, tx), (_, ty), (_, tz) = (_axis_table(f) for f in factors)
  full = np.einsum("api,bqj,crk->cbapqrijk", tx, ty, tz)
  full = full.reshape(full.shape[:6] + (KERNEL ** 3,))
  if not np.all(full.sum(axis=(0, 1, 2, 3, 4, 5)) == 1) or full.sum(-1).max() > 1:
    raise AssertionError(f"phase table of factors {factors} is not one-to-one")
  return np.where(full.any(-1), full.argmax(-1), KERNEL ** 3)


def phase_weight(kernel: jax.Array, factors: tuple[int, ...]) -> jax.Array:
  """``up_conv_gemm``'s GEMM weight: ``[shifts x C_in, phases x F]`` holding each of
  the 27 kernel taps in its (shift, phase) block (``_axis_table``) and zeros elsewhere.

  Rows are ordered ``[shift z, shift y, shift x, C_in]``, columns ``[px, py, pz, F]``.
  Built by placing the taps, not as an einsum with the 0/1 tables: exactly the same
  weight, but the einsum, compiled for an H100, takes 30 of a C4 training step's 291
  kernel launches (BUILD_NOTES.md, "Kernel launches").
  """
  c_in, feats = kernel.shape[-2:]
  index = _phase_index(tuple(factors))
  taps = kernel.reshape(KERNEL ** 3, c_in, feats)
  zero = jnp.zeros((c_in, feats), kernel.dtype)
  # A stack of static slices (its transpose: slices of the cotangent stacked back):
  # one fusion each way, and linear ops only, so forward-mode AD works too.
  blocks = jnp.stack([taps[t] if t < KERNEL ** 3 else zero for t in index.ravel().tolist()])
  blocks = blocks.reshape(index.shape + (c_in, feats))  # [c, b, a, p, q, r, C, F]
  blocks = blocks.transpose(0, 1, 2, 6, 3, 4, 5, 7)
  return blocks.reshape(-1, int(np.prod(factors)) * feats)


def up_conv_gemm(x: jax.Array, kernel: jax.Array | None, factors: Sequence[int],
                 compute_dtype: str = "float32", weight: jax.Array | None = None) -> jax.Array:
  """``PeriodicUpConv``'s transposed convolution as one GEMM.

  Output voxel ``f i + p`` of a transposed convolution reads the input only at a few
  shifts ``i + d`` (factor 2: shifts 0 and +1; factor 1: -1, 0, +1). The input is
  unfolded over those shifts one axis at a time (as in ``conv_gemm``), and one GEMM
  maps the ``shifts x C_in`` columns to all ``prod(f)`` output phases at once; its
  weight places each kernel tap at its (shift, phase) pair (``_axis_table``) and zeros
  elsewhere (factor (2, 2, 2): 27 of 64 blocks non-zero, 2.4x the transposed
  convolution's FLOPs, in one large GEMM instead of a strided scatter). The phases
  are interleaved into ``[N, fx X, fy Y, fz Z, F]`` (uncropped).

  Args:
    x: [N, X, Y, Z, C_in].
    kernel: [3, 3, 3, C_in, F].
    factors: up-sampling factor per spatial axis.
    compute_dtype: operand dtype (``cast_inputs``); the unfolding runs in it too.
    weight: ``phase_weight(kernel, factors)`` built beforehand (``kernel`` unused), e.g.
      once outside a loop that calls this many times.
  """
  n, sx, sy, sz, _ = x.shape
  tables = [_axis_table(f) for f in factors]
  w = phase_weight(kernel, tuple(factors)) if weight is None else weight
  feats = w.shape[-1] // int(np.prod(factors))
  (cols, w), acc = cast_inputs(compute_dtype, x, w)  # w's entries: kernel taps or 0
  for axis, (shifts, _) in enumerate(tables):
    cols = jnp.concatenate([_shifted(cols, axis, d) for d in shifts], axis=-1)
  y = jnp.einsum("nxyzk,kf->nxyzf", cols, w, preferred_element_type=acc)
  y = y.reshape(n, sx, sy, sz, *factors, feats)
  y = y.transpose(0, 1, 4, 2, 5, 3, 6, 7)
  return y.reshape(n, factors[0] * sx, factors[1] * sy, factors[2] * sz, feats)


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
