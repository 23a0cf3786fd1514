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
