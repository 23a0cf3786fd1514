"""Tests of emdjax.data.augment: geometry, failure examples, the batch sampler."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import perf
from emdjax.data import augment
from emdjax.data import config
from emdjax.data import dataset
from emdjax.data import voxel

GRID = 5
VC = config.VoxelConfig(subdivide=2)
# One jitted sampler for the tests, so equal configs and shapes compile once.
SAMPLE = jax.jit(augment.sample_batch, static_argnums=(2, 3))


def _fake_split(num_seq, grid=GRID, length=3, seed=0):
  """State k of every sequence: a square cloth of side 1.2 - 0.2 k at z = 0.03 (k + 1).

  Layer floor(64 z) = 1, 3, 5, 7 for k = 0..3 identifies the step in the voxels, and
  s_after always differs from s_before. Grasp points are vertices of the state before.
  """
  rng = np.random.default_rng(seed)
  u = np.linspace(-0.5, 0.5, grid)
  uu, vv = np.meshgrid(u, u, indexing="ij")
  states = []
  for k in range(length + 1):
    side = 1.2 - 0.2 * k
    states.append(np.stack([side * uu.ravel(), side * vv.ravel(),
                            np.full(grid * grid, 0.03 * (k + 1))], -1))
  vertices = np.broadcast_to(np.stack(states), (num_seq, length + 1, grid * grid, 3))
  vertices = vertices + rng.normal(0, 0.002, vertices.shape) * np.array([1, 1, 0])
  g = rng.integers(0, grid * grid, (num_seq, length, 2))
  hands = rng.integers(1, 3, (num_seq, length))
  g = np.where(hands[..., None] == 1, g[..., :1], g)
  before = vertices[:, :-1]
  g1 = np.take_along_axis(before, g[..., 0, None, None], axis=2)[..., 0, :2]
  g2 = np.take_along_axis(before, g[..., 1, None, None], axis=2)[..., 0, :2]
  d = rng.uniform(-1.4, 1.4, (num_seq, length, 2))
  actions = np.concatenate([g1, g2, d], -1)
  return dataset.Split(jnp.asarray(vertices, jnp.float32),
                       jnp.asarray(actions, jnp.float32), jnp.asarray(hands, jnp.int32))


def _layer(voxels):
  """The top occupied layer of each voxel state [..., 32, 32, 16] -> [...]."""
  occupied = np.asarray(voxels).any(axis=(-3, -2))
  return 15 - np.argmax(occupied[..., ::-1], axis=-1)


# ---------------------------------------------------------------------------- geometry


def test_transform_matches_matrix():
  rng = np.random.default_rng(0)
  points = rng.normal(size=(7, 3)).astype(np.float32)
  angle = 0.7
  rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
  for mirror in (False, True):
    m = rot @ np.diag([1.0, -1.0 if mirror else 1.0])
    got = np.asarray(augment.transform_xy(points, angle, mirror))
    np.testing.assert_allclose(got[:, :2], points[:, :2] @ m.T, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got[:, 2], points[:, 2])


def test_per_state_angles_broadcast():
  rng = np.random.default_rng(9)
  states = rng.normal(size=(4, 2, 9, 3)).astype(np.float32)
  actions = rng.normal(size=(4, 3, 6)).astype(np.float32)
  angles = rng.uniform(0, 6, 4)
  flips = np.array([True, False, True, False])
  got_s = augment.transform_xy(states, angles[:, None, None], flips[:, None, None])
  got_a = augment.transform_action(actions, angles[:, None], flips[:, None])
  for k in range(4):
    s, a = augment.rotate_mirror(states[k], actions[k], angles[k], flips[k])
    np.testing.assert_allclose(got_s[k], s, atol=1e-6)
    np.testing.assert_allclose(got_a[k], a, atol=1e-6)


def test_full_turn_and_double_mirror_are_identities():
  rng = np.random.default_rng(1)
  vertices = rng.uniform(-1, 1, (25, 3)).astype(np.float32)
  action = rng.uniform(-1, 1, (6,)).astype(np.float32)
  v, a = augment.rotate_mirror(vertices, action, 2 * math.pi, False)
  np.testing.assert_allclose(v, vertices, atol=1e-5)
  np.testing.assert_allclose(a, action, atol=1e-5)
  v, a = augment.rotate_mirror(vertices, action, 0.0, True)
  v, a = augment.rotate_mirror(v, a, 0.0, True)
  np.testing.assert_array_equal(v, vertices)
  np.testing.assert_array_equal(a, action)
  # Mirror, rotate by t, mirror again = rotate by -t.
  v, _ = augment.rotate_mirror(vertices, action, 0.0, True)
  v, _ = augment.rotate_mirror(v, action, 1.1, False)
  v, _ = augment.rotate_mirror(v, action, 0.0, True)
  np.testing.assert_allclose(v, augment.transform_xy(vertices, -1.1, False), atol=1e-6)


def test_transform_commutes_with_frame_shift():
  # World scene: a cloth P, displaced by d and deformed: Q = P + d + bump(P). Stored
  # after state: Q - d (frame shifted by d). The rotated world scene is T P, T Q,
  # displacement T d; its stored after state must be T Q - T d.
  rng = np.random.default_rng(2)
  p = np.concatenate([rng.uniform(-0.7, 0.7, (36, 2)), np.full((36, 1), 0.03)], -1)
  d = np.array([0.4, -0.9])
  q = p + np.array([*d, 0.0]) + np.stack([0.1 * np.sin(3 * p[:, 1]),
                                          0.05 * p[:, 0] ** 2, 0.1 * p[:, 0] ** 2], -1)
  g = p[[3, 17], :2]
  action = np.array([*g[0], *g[1], *d], np.float32)
  stored_after = (q - np.array([*d, 0.0])).astype(np.float32)
  for angle, mirror in [(0.9, False), (2.4, True), (-1.3, True)]:
    states, a = augment.rotate_mirror(np.stack([p, stored_after]).astype(np.float32),
                                      action, angle, mirror)
    t = lambda x: np.asarray(augment.transform_xy(np.asarray(x, np.float32), angle, mirror))
    world_after = t(q)
    t_d = t(np.array([[*d, 0.0]]))[0]
    np.testing.assert_allclose(states[1], world_after - t_d, atol=1e-5)
    np.testing.assert_allclose(states[0], t(p), atol=1e-6)
    np.testing.assert_allclose(a[4:], t_d[:2], atol=1e-6)
    # The grasp points stay on the rotated cloth's vertices.
    np.testing.assert_allclose(a[:2], t(p)[3, :2], atol=1e-6)


def test_quarter_turn_and_mirror_permute_voxels():
  rng = np.random.default_rng(3)
  # Points off voxel boundaries (half-open intervals flip under a rotation).
  cells = rng.integers(0, 32, (400, 2))
  xy = -1 + (cells + rng.uniform(0.1, 0.9, (400, 2))) * (2 / 32)
  points = np.concatenate([xy, rng.uniform(0, 0.25, (400, 1))], -1).astype(np.float32)
  vc = config.VoxelConfig(subdivide=0)
  base = np.asarray(voxel.voxelize(points, vc))
  turned = voxel.voxelize(augment.transform_xy(points, math.pi / 2, False), vc)
  np.testing.assert_array_equal(turned, np.rot90(base, 1, axes=(0, 1)))
  mirrored = voxel.voxelize(augment.transform_xy(points, 0.0, True), vc)
  np.testing.assert_array_equal(mirrored, base[:, ::-1])


def test_swap_grasps():
  a = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
  np.testing.assert_array_equal(augment.swap_grasps(a), [3, 4, 1, 2, 5, 6])
  np.testing.assert_array_equal(augment.swap_grasps(augment.swap_grasps(a)), a)
  with pytest.raises(ValueError, match="action"):
    augment.swap_grasps(jnp.zeros(5))


def test_failure_action_is_off_the_cloth():
  split = _fake_split(4)
  ac = config.AugmentConfig()
  keys = jax.random.split(jax.random.key(0), 64)
  vertices = split.vertices[0, 0]
  for hands in (1, 2):
    actions = jax.vmap(lambda k: augment.failure_action(
        k, vertices, split.actions[0, 0], hands, VC, ac))(keys)
    points = voxel.mesh_points(vertices, VC.subdivide)
    for g in (actions[:, :2], actions[:, 2:4]):
      assert not np.any(voxel.occupied_xy(points, g, ac.off_cloth_radius, period=2.0))
      assert np.all(np.abs(g) <= 1)
    np.testing.assert_array_equal(actions[:, 4:], np.broadcast_to(split.actions[0, 0, 4:],
                                                                  (64, 2)))
    assert np.array_equal(actions[:, :2], actions[:, 2:4]) == (hands == 1)


@pytest.mark.parametrize("search", ["loop", "all"])
def test_off_cloth_point_is_the_first_candidate_off_the_cloth(search):
  # NumPy reference of the documented rule, on the same candidates, for both searches.
  split = _fake_split(1)
  ac = config.AugmentConfig(num_candidates=8)
  pc = perf.resolve(candidate_search=search)
  vertices = np.asarray(split.vertices[0, 0])
  points = np.asarray(voxel.mesh_points(vertices, VC.subdivide))
  for seed in range(6):
    key = jax.random.key(seed)
    candidates = np.asarray(jax.random.uniform(key, (8, 2), minval=-1.0, maxval=1.0))
    on = np.asarray(voxel.occupied_xy(points, candidates, ac.off_cloth_radius, period=2.0))
    got = np.asarray(augment.off_cloth_point(key, vertices, VC, ac, perf=pc))
    if not on.all():
      np.testing.assert_array_equal(got, candidates[np.argmin(on)])
  # All candidates on the cloth: the farthest one is taken.
  # A 2.4 m cloth covers the whole periodic viewport; 8 subdivisions keep every
  # point within 0.03 m of the sampled mesh.
  big = np.asarray(_fake_split(1, grid=9)[0][0, 0]) * np.array([2.0, 2.0, 1.0], np.float32)
  vc8 = config.VoxelConfig(subdivide=8)
  ac1 = config.AugmentConfig(num_candidates=4)
  key = jax.random.key(0)
  candidates = np.asarray(jax.random.uniform(key, (4, 2), minval=-1.0, maxval=1.0))
  pts = np.asarray(voxel.mesh_points(big, vc8.subdivide))[:, :2]
  d = candidates[:, None] - pts[None]
  d = d - 2 * np.round(d / 2)
  dist = (d ** 2).sum(-1).min(1)
  assert np.all(dist <= ac1.off_cloth_radius ** 2)
  np.testing.assert_array_equal(augment.off_cloth_point(key, big, vc8, ac1, perf=pc),
                                candidates[np.argmax(dist)])


def test_candidate_searches_give_the_same_batches():
  # "loop" and "all" differ in how they test candidates, not in what they pick; many
  # failure rows (the whole batch) exercise the pick on many states and keys.
  split = _fake_split(6)
  batches = []
  ac = config.AugmentConfig(batch_size=8, failures_per_batch=8)
  f = jax.jit(augment.sample_batch, static_argnums=(2, 3), static_argnames="perf")
  for search in ("loop", "all"):
    pc = perf.resolve(candidate_search=search)
    batches.append([f(jax.random.key(s), split, VC, ac, perf=pc) for s in range(5)])
  jax.tree.map(np.testing.assert_array_equal, *batches)
  with pytest.raises(ValueError, match="PerfConfig.candidate_search"):
    perf.resolve(candidate_search="some")


# ---------------------------------------------------------------------------- sampler


def test_batch_shapes_and_determinism():
  split = _fake_split(10)
  ac = config.AugmentConfig()
  a = SAMPLE(jax.random.key(1), split, VC, ac)
  b = SAMPLE(jax.random.key(1), split, VC, ac)
  c = SAMPLE(jax.random.key(2), split, VC, ac)
  assert a.s_before.shape == a.s_after.shape == (16, 32, 32, 16)
  assert a.action.shape == (16, 6)
  assert all(x.dtype == jnp.float32 for x in a)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)
  assert not np.array_equal(a.action, c.action)
  # New keys and a new split of the same shape do not retrace.
  size = SAMPLE._cache_size()
  SAMPLE(jax.random.key(3), _fake_split(10, seed=1), VC, ac)
  assert SAMPLE._cache_size() == size


def test_jit_equals_eager():
  split = _fake_split(10)
  ac = config.AugmentConfig()
  jitted = SAMPLE(jax.random.key(1), split, VC, ac)
  eager = augment.sample_batch(jax.random.key(1), split, VC, ac)
  for x, y in zip(jitted, eager):
    np.testing.assert_allclose(x, y, atol=1e-6)


def test_sample_batch_does_not_retrace():
  split = _fake_split(10)
  traces = []

  def f(key, split):
    traces.append(1)
    return augment.sample_batch(key, split, VC, config.AugmentConfig(failures_per_batch=3))

  f = jax.jit(f)
  for step in range(3):
    jax.block_until_ready(f(jax.random.fold_in(jax.random.key(0), step), split))
  assert len(traces) == 1


def test_failure_rows_copy_the_state_before():
  split = _fake_split(10)
  ac = config.AugmentConfig(failures_per_batch=3)
  batch = SAMPLE(jax.random.key(3), split, VC, ac)
  same = np.all(np.asarray(batch.s_before) == np.asarray(batch.s_after), axis=(1, 2, 3))
  np.testing.assert_array_equal(same, [False] * 13 + [True] * 3)
  # Outside failure rows the outcome is the next state (two layers up).
  np.testing.assert_array_equal(_layer(batch.s_after[:13]), _layer(batch.s_before[:13]) + 2)
  off = SAMPLE(jax.random.key(3), split, VC, config.AugmentConfig(failures=False))
  assert not np.any(np.all(np.asarray(off.s_before) == np.asarray(off.s_after),
                           axis=(1, 2, 3)))


def test_no_augmentation_reproduces_the_dataset():
  split = _fake_split(10)
  ac = config.AugmentConfig(rotate=False, mirror=False, swap=False, failures=False)
  batch = SAMPLE(jax.random.key(4), split, VC, ac)
  table = np.asarray(split.actions).reshape(-1, 6)
  for a in np.asarray(batch.action):
    assert np.any(np.all(table == a, axis=1))


def _many_batches(split, ac, num):
  keys = jax.random.split(jax.random.key(5), num)
  return jax.jit(jax.vmap(lambda k: augment.sample_batch(k, split, VC, ac)))(keys)


def test_step_weights_and_failure_count_in_distribution():
  # 300 batches of 16: 4800 steps. Each fraction is within 5 binomial standard errors
  # (sqrt(p (1 - p) / n) <= 0.0072 here), a false alarm rate below 1e-6 per check.
  split = _fake_split(20)
  ac = config.AugmentConfig()
  batches = _many_batches(split, ac, 300)
  steps = ((_layer(batches.s_before) - 1) // 2).ravel()
  n = steps.size
  for k, p in enumerate(ac.step_probs):
    assert abs(np.mean(steps == k) - p) < 5 * math.sqrt(p * (1 - p) / n), k
  same = np.all(np.asarray(batches.s_before) == np.asarray(batches.s_after), axis=(2, 3, 4))
  np.testing.assert_array_equal(same.sum(axis=1), 2)  # exactly 2 per batch of 16


def test_rotation_mirror_swap_in_distribution():
  # The first action's displacement has angle a; augmented, its angle is uniform.
  split = _fake_split(1)
  ac = config.AugmentConfig(failures=False, step_probs=(1.0, 0.0, 0.0))
  batches = _many_batches(split, ac, 250)  # 4000 rows, all of step 0 of sequence 0
  action = np.asarray(batches.action).reshape(-1, 6)
  a0 = np.asarray(split.actions[0, 0])
  # Lengths are kept; angles spread uniformly over 8 bins (p = 1/8, 5 sigma).
  np.testing.assert_allclose(np.linalg.norm(action[:, 4:], axis=1),
                             np.linalg.norm(a0[4:]), rtol=1e-5)
  angles = np.arctan2(action[:, 5], action[:, 4]) % (2 * math.pi)
  counts = np.histogram(angles, bins=8, range=(0, 2 * math.pi))[0]
  n, p = len(angles), 1 / 8
  assert np.all(np.abs(counts / n - p) < 5 * math.sqrt(p * (1 - p) / n)), counts
  # The sign of the cross product g1 - g2 x d flips exactly when mirrored or swapped.
  g = action[:, :2] - action[:, 2:4]
  d = action[:, 4:]
  if np.linalg.norm(a0[:2] - a0[2:4]) > 1e-3:
    cross = g[:, 0] * d[:, 1] - g[:, 1] * d[:, 0]
    cross0 = (a0[0] - a0[2]) * a0[5] - (a0[1] - a0[3]) * a0[4]
    flipped = np.mean(np.sign(cross) != np.sign(cross0))
    # Mirror and swap each flip the sign with probability 1/2, independently, so the
    # net flip rate is 1/2 too.
    assert abs(flipped - 0.5) < 5 * math.sqrt(0.25 / n)


def test_mirror_and_swap_rates():
  split = _fake_split(1)
  n_batches = 250
  ac = config.AugmentConfig(rotate=False, swap=False, failures=False,
                            step_probs=(1.0, 0.0, 0.0))
  action = np.asarray(_many_batches(split, ac, n_batches).action).reshape(-1, 6)
  a0 = np.asarray(split.actions[0, 0])
  n = len(action)
  mirrored = np.isclose(action[:, 5], -a0[5])
  assert np.all(mirrored | np.isclose(action[:, 5], a0[5]))
  assert abs(mirrored.mean() - 0.5) < 5 * math.sqrt(0.25 / n)
  ac = config.AugmentConfig(rotate=False, mirror=False, failures=False,
                            step_probs=(1.0, 0.0, 0.0))
  action = np.asarray(_many_batches(split, ac, n_batches).action).reshape(-1, 6)
  swapped = np.all(action == augment.swap_grasps(a0), axis=1)
  assert np.all(swapped | np.all(action == a0, axis=1))
  if not np.array_equal(a0[:2], a0[2:4]):
    assert abs(swapped.mean() - 0.5) < 5 * math.sqrt(0.25 / n)


def test_step_probs_must_match_the_sequence_length():
  split = _fake_split(3, length=2)
  with pytest.raises(ValueError, match="step_probs"):
    augment.sample_batch(jax.random.key(0), split, VC, config.AugmentConfig())
  bad = dataset.Split(split.vertices, split.actions[:, :1], split.hands)
  with pytest.raises(ValueError, match="split.actions"):
    augment.sample_batch(jax.random.key(0), bad, VC, config.AugmentConfig())


# ---------------------------------------------------------------------------- walking


def test_examples_walk_the_split_in_chunks():
  split = _fake_split(3)
  total = augment.num_examples(split)
  assert total == 9
  walk = jax.jit(augment.examples, static_argnums=(1, 3))
  chunks = [walk(split, VC, start, 4) for start in (0, 4, 8)]
  valid = np.concatenate([c[1] for c in chunks])
  np.testing.assert_array_equal(valid, [True] * 9 + [False] * 3)
  actions = np.concatenate([c[0].action for c in chunks])[:9]
  np.testing.assert_array_equal(actions, np.asarray(split.actions).reshape(9, 6))
  s_before = np.concatenate([c[0].s_before for c in chunks])[:9]
  np.testing.assert_array_equal(_layer(s_before), [1, 3, 5] * 3)
  assert walk._cache_size() == 1


def test_augmented_examples_do_not_depend_on_chunking():
  split = _fake_split(4)
  ac = config.AugmentConfig()
  walk = jax.jit(augment.augmented_examples, static_argnums=(2, 3, 5))
  key = jax.random.key(7)
  whole, _ = walk(key, split, VC, ac, 0, 12)
  parts = [walk(key, split, VC, ac, s, 3)[0] for s in (0, 3, 6, 9)]
  for field in range(3):
    np.testing.assert_allclose(np.concatenate([p[field] for p in parts]), whole[field],
                               atol=1e-6)
  # Never failure examples; rotation changes actions but keeps displacement lengths.
  assert not np.any(np.all(np.asarray(whole.s_before) == np.asarray(whole.s_after),
                           axis=(1, 2, 3)))
  np.testing.assert_allclose(np.linalg.norm(whole.action[:, 4:], axis=1),
                             np.linalg.norm(np.asarray(split.actions).reshape(12, 6)[:, 4:],
                                            axis=1), rtol=1e-5)


def test_occlusion_reaches_the_batches():
  split = _fake_split(3)
  plain, _ = augment.examples(split, VC, 0, 4)
  occluded, _ = augment.examples(split, config.VoxelConfig(subdivide=2, occlusion=True),
                                 0, 4)
  for a, b in zip((plain.s_before, plain.s_after), (occluded.s_before, occluded.s_after)):
    np.testing.assert_array_equal(b, voxel.occlude(a))
    assert float(b.sum()) > float(a.sum())
