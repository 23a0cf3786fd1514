"""One integer seed per run, split into named, fixed key streams.

Every random number in emdjax comes from ``stream(seed, name)`` followed by
``step_key(key, step)``. Stream ids are fixed integers, so adding a stream never
changes the numbers of the others, and a run resumed at step ``t`` draws exactly the
keys an uninterrupted run draws at ``t`` (checkpoints store the seed and the step,
never keys).

Example::

  k_data = rng.stream(seed, "data")
  k_batch = rng.step_key(rng.stream(seed, "augment"), step)
"""

from __future__ import annotations

import jax
import numpy as np

# Fixed ids: never renumber, only append.
STREAMS: dict[str, int] = {
    "data": 1,  # dataset generation (sequences, grasp points, displacements)
    "init": 2,  # parameter initialization
    "augment": 3,  # training batch sampling and augmentation
    "plan": 4,  # planner initial plans
    "eval": 5,  # evaluation sampling (task selection, augmentation at test time)
    "split": 6,  # assignment of sequences to train/test/validation
}


def _check_seed(seed: int) -> int:
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
    raise TypeError(f"seed must be an integer, got {type(seed).__name__}")
  if not 0 <= int(seed) < 2**31:
    raise ValueError(f"seed must lie in [0, 2**31), got {seed}")
  return int(seed)


def root_key(seed: int) -> jax.Array:
  """The run's root key from its single integer seed."""
  return jax.random.key(_check_seed(seed))


def stream(seed: int, name: str) -> jax.Array:
  """The key of the named stream (one of ``STREAMS``) of a run with ``seed``."""
  if name not in STREAMS:
    raise ValueError(f"unknown key stream {name!r}; known streams: {sorted(STREAMS)}")
  return jax.random.fold_in(root_key(seed), STREAMS[name])


def step_key(key: jax.Array, step: jax.typing.ArrayLike) -> jax.Array:
  """The key for step ``step`` of a stream: ``fold_in(key, step)``; works under jit."""
  return jax.random.fold_in(key, step)


def numpy_rng(seed: int, name: str, *extra: int) -> np.random.Generator:
  """A NumPy generator for host-side work (e.g. data generation) tied to a stream.

  ``extra`` integers (e.g. a chunk index) give independent sub-generators, so chunked
  and resumed work draws the same numbers as one uninterrupted pass.
  """
  if name not in STREAMS:
    raise ValueError(f"unknown key stream {name!r}; known streams: {sorted(STREAMS)}")
  return np.random.default_rng([_check_seed(seed), STREAMS[name], *map(int, extra)])
