"""Tests of emdjax.data.tasks (planning subsequences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax.data import augment
from emdjax.data import dataset
from emdjax.data import tasks


def _split(num_seq, grid=3, length=3, seed=0):
  rng = np.random.default_rng(seed)
  vertices = rng.uniform(-0.7, 0.7, (num_seq, length + 1, grid * grid, 3))
  actions = rng.uniform(-1, 1, (num_seq, length, 6))
  hands = rng.integers(1, 3, (num_seq, length))
  return dataset.Split(jnp.asarray(vertices, jnp.float32), jnp.asarray(actions, jnp.float32),
                       jnp.asarray(hands, jnp.int32))


def test_kinds_are_non_overlapping_and_sized():
  split = _split(40)
  out = tasks.planning_tasks(split, per_kind=5, key=jax.random.key(0))
  assert list(out) == list(tasks.KINDS)
  seen = set()
  for (n, i), t in out.items():
    assert t.start_vertices.shape == (5, 9, 3) and t.goal_vertices.shape == (5, 9, 3)
    assert t.actions.shape == (5, n, 6) and t.seq_index.shape == (5,)
    s = set(np.asarray(t.seq_index).tolist())
    assert len(s) == 5 and not s & seen
    seen |= s


def test_without_transform_tasks_are_the_subsequences():
  split = _split(12)
  out = tasks.planning_tasks(split, per_kind=2, key=jax.random.key(1), rotate=False,
                             mirror=False)
  for (n, i), t in out.items():
    seq = np.asarray(t.seq_index)
    np.testing.assert_array_equal(t.start_vertices, np.asarray(split.vertices)[seq, i])
    np.testing.assert_array_equal(t.goal_vertices, np.asarray(split.vertices)[seq, i + n])
    np.testing.assert_array_equal(t.actions, np.asarray(split.actions)[seq, i:i + n])


def test_one_transform_per_sequence():
  split = _split(12)
  out = tasks.planning_tasks(split, per_kind=2, key=jax.random.key(2))
  verts, acts = np.asarray(split.vertices), np.asarray(split.actions)
  for (n, i), t in out.items():
    for k, s in enumerate(np.asarray(t.seq_index)):
      # Recover the 2 x 2 map from the start state, then check goal and actions.
      m, *_ = np.linalg.lstsq(verts[s, i, :, :2], np.asarray(t.start_vertices[k, :, :2]),
                              rcond=None)
      np.testing.assert_allclose(m.T @ m, np.eye(2), atol=1e-4)  # orthogonal
      np.testing.assert_allclose(np.asarray(t.goal_vertices[k, :, :2]),
                                 verts[s, i + n, :, :2] @ m, atol=1e-4)
      np.testing.assert_allclose(np.asarray(t.actions[k]).reshape(n, 3, 2),
                                 acts[s, i:i + n].reshape(n, 3, 2) @ m, atol=1e-4)
      np.testing.assert_array_equal(t.goal_vertices[k, :, 2], verts[s, i + n, :, 2])


def test_same_key_same_tasks_and_sequence_keeps_its_transform():
  split = _split(30)
  a = tasks.planning_tasks(split, per_kind=3, key=jax.random.key(3))
  b = tasks.planning_tasks(split, per_kind=3, key=jax.random.key(3))
  for kind in a:
    for x, y in zip(a[kind], b[kind]):
      np.testing.assert_array_equal(x, y)
  # A different block size regroups sequences but keeps each sequence's transform.
  c = tasks.planning_tasks(split, kinds=((1, 0),), per_kind=30, key=jax.random.key(3))[(1, 0)]
  t = a[(1, 0)]
  for k, s in enumerate(np.asarray(t.seq_index)):
    j = int(np.nonzero(np.asarray(c.seq_index) == s)[0][0])
    np.testing.assert_array_equal(c.start_vertices[j], t.start_vertices[k])


def test_small_split_reduces_per_kind_and_empty_is_an_error():
  split = _split(14)
  with pytest.warns(UserWarning, match="2 tasks per kind"):
    out = tasks.planning_tasks(split, per_kind=100, key=jax.random.key(4))
  assert all(len(t.seq_index) == 2 for t in out.values())
  with pytest.raises(ValueError, match="5 sequences"):
    tasks.planning_tasks(_split(5), key=jax.random.key(4))


@pytest.mark.parametrize("kinds", [((1, 3),), ((0, 0),), ((1, 0), (1, 0)), ((1,),), ()])
def test_bad_kinds_are_named(kinds):
  with pytest.raises(ValueError, match="kinds"):
    tasks.planning_tasks(_split(10), kinds=kinds, key=jax.random.key(5))


def test_rotation_helper_is_the_augment_one():
  # The sim-side test (a rotated action gives the rotated outcome) uses this on
  # NumPy [V, 3] arrays.
  v = np.random.default_rng(6).normal(size=(9, 3)).astype(np.float32)
  out = np.asarray(augment.transform_xy(v, np.pi / 2, False))
  np.testing.assert_allclose(out, np.stack([-v[:, 1], v[:, 0], v[:, 2]], -1), atol=1e-6)


def test_parse_kinds_names_bad_specs():
  assert tasks.parse_kinds(["1-0", "2-1", "3-0"]) == ((1, 0), (2, 1), (3, 0))
  for bad in (["1"], ["a-b"], ["1-0-2"], []):
    with pytest.raises(ValueError, match="must be n-i pairs"):
      tasks.parse_kinds(bad)
  with pytest.raises(ValueError, match=r"\[\(4, 0\)\] are not Table 4 types"):
    tasks.parse_kinds(["1-0", "4-0"])
