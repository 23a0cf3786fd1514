"""Hand-built differentiable stand-ins for the EM*D model, shared by the planner tests.

The latent lives in the first ``L`` voxels, so goals with a known latent are easy to
build; the default M is ``R c + tanh(A a)``, injective in the action when ``A`` has
full column rank.
"""

from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np


class ToyModel(NamedTuple):
  encode: Callable
  manipulate: Callable
  decode: Callable


def affine_tanh(params, latent, action):
  """M(c, a) = R c + tanh(A a)."""
  return params["R"] @ latent + jnp.tanh(params["A"] @ action)


def latent_in_voxels(latent_size: int, voxel_shape: tuple[int, int, int],
                     manipulate: Callable = affine_tanh) -> ToyModel:
  """E reads the first ``latent_size`` voxels, D writes the latent back there."""

  def encode(params, voxels):
    del params
    return voxels.reshape(-1)[:latent_size]

  def decode(params, latent):
    del params
    flat = jnp.zeros(int(np.prod(voxel_shape)), latent.dtype).at[:latent_size].set(latent)
    return flat.reshape(voxel_shape)

  return ToyModel(encode, manipulate, decode)


CLOTH_HALF = 0.3  # the toy vertex cloth spans [-0.3, 0.3]^2


def flat_cloth(cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
  """A flat square vertex cloud (13 x 13, 5 cm spacing) at height 3 cm."""
  g = np.linspace(-CLOTH_HALF, CLOTH_HALF, 13)
  x, y = np.meshgrid(g + cx, g + cy, indexing="ij")
  return np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.03)], axis=1).astype(np.float32)


def observe(vertices) -> np.ndarray:
  """Binary occupancy [32, 32, 16] of the 2 x 2 x 0.25 m viewport, periodic in x, y."""
  v = np.asarray(vertices)
  ix = np.floor((v[:, 0] + 1.0) * 16.0).astype(int) % 32
  iy = np.floor((v[:, 1] + 1.0) * 16.0).astype(int) % 32
  iz = np.clip(np.floor(v[:, 2] / 0.25 * 16.0).astype(int), 0, 15)
  voxels = np.zeros((32, 32, 16), np.float32)
  voxels[ix, iy, iz] = 1.0
  return voxels
