"""Error measures of the paper (Results sections) and their summaries."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def mse(prediction: jax.typing.ArrayLike, target: jax.typing.ArrayLike) -> jax.Array:
  """Mean squared error over the voxels of one state; prediction clipped to [0, 1].

  Args:
    prediction: [X, Y, Z] decoder output.
    target: [X, Y, Z] binary voxels.
  """
  p = jnp.clip(jnp.asarray(prediction, jnp.float32), 0.0, 1.0)
  return jnp.mean((p - jnp.asarray(target, jnp.float32)) ** 2)


def binary_error(prediction: jax.typing.ArrayLike, target: jax.typing.ArrayLike) -> jax.Array:
  """The paper's binary score: round both to {0, 1}, mean absolute difference.

  For two binary states this equals their MSE (paper, Results-Planning).
  """
  p = jnp.round(jnp.clip(jnp.asarray(prediction, jnp.float32), 0.0, 1.0))
  t = jnp.round(jnp.clip(jnp.asarray(target, jnp.float32), 0.0, 1.0))
  return jnp.mean(jnp.abs(p - t))


def summarize(values) -> dict[str, float]:
  """Mean, standard deviation (population, as the paper's tables), median and count."""
  x = np.asarray(values, dtype=np.float64).reshape(-1)
  if x.size == 0:
    raise ValueError("summarize() needs at least one value")
  if not np.all(np.isfinite(x)):
    raise ValueError(f"summarize() got {int(np.sum(~np.isfinite(x)))} non-finite values")
  return {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)),
          "n": int(x.size)}
