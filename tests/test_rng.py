"""Tests of the seed streams."""

import jax
import numpy as np
import pytest

from emdjax import rng


def _bits(key):
  return np.asarray(jax.random.key_data(key))


def test_same_seed_same_numbers():
  a = jax.random.uniform(rng.stream(7, "data"), (5,))
  b = jax.random.uniform(rng.stream(7, "data"), (5,))
  np.testing.assert_array_equal(a, b)


def test_streams_differ():
  keys = [_bits(rng.stream(3, name)) for name in rng.STREAMS]
  assert len({k.tobytes() for k in keys}) == len(keys)


def test_seeds_differ():
  assert not np.array_equal(_bits(rng.stream(0, "init")), _bits(rng.stream(1, "init")))


def test_stream_ids_fixed():
  # Renumbering a stream would silently change every stored run's numbers.
  assert rng.STREAMS == {"data": 1, "init": 2, "augment": 3, "plan": 4, "eval": 5, "split": 6}


def test_resumed_step_draws_same_key():
  base = rng.stream(11, "augment")
  uninterrupted = [_bits(rng.step_key(base, t)) for t in range(10)]
  # A resumed run rebuilds the stream from the seed and starts at step 6.
  resumed = [_bits(rng.step_key(rng.stream(11, "augment"), t)) for t in range(6, 10)]
  for a, b in zip(uninterrupted[6:], resumed):
    np.testing.assert_array_equal(a, b)
  assert len({u.tobytes() for u in uninterrupted}) == 10


def test_step_key_under_jit_equals_eager():
  base = rng.stream(2, "plan")
  jitted = jax.jit(rng.step_key)(base, 5)
  np.testing.assert_array_equal(_bits(jitted), _bits(rng.step_key(base, 5)))


def test_numpy_rng_reproducible_and_chunked():
  a = rng.numpy_rng(4, "data", 3).normal(size=4)
  b = rng.numpy_rng(4, "data", 3).normal(size=4)
  c = rng.numpy_rng(4, "data", 2).normal(size=4)
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, c)


@pytest.mark.parametrize("bad", [-1, 2**31, 1.5, True, "3"])
def test_bad_seed(bad):
  with pytest.raises((TypeError, ValueError), match="seed"):
    rng.stream(bad, "data")


def test_unknown_stream():
  with pytest.raises(ValueError, match="unknown key stream 'dat'"):
    rng.stream(0, "dat")
