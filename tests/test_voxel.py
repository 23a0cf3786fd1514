"""Tests of emdjax.data.voxel against plain NumPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax.data import config
from emdjax.data import voxel

VC0 = config.VoxelConfig(subdivide=0)


def _reference_voxelize(points):
  """The module docstring's conventions, literally, in float64."""
  points = np.asarray(points, np.float64)
  out = np.zeros((32, 32, 16), np.float32)
  for x, y, z in points:
    xw = (x + 1) % 2 - 1
    yw = (y + 1) % 2 - 1
    i = int(np.floor((xw + 1) / (2 / 32)))
    j = int(np.floor((yw + 1) / (2 / 32)))
    k = 0 if z < 0 else 15 if z >= 0.25 else int(np.floor(z / (0.25 / 16)))
    out[i, j, k] = 1
  return out


def _reference_occlude(voxels):
  out = np.array(voxels)
  for i in range(out.shape[0]):
    for j in range(out.shape[1]):
      occupied = np.nonzero(out[i, j])[0]
      if occupied.size:
        out[i, j, :occupied.max() + 1] = 1
  return out


def _flat_cloth(grid, half=0.7, z=0.03):
  x = np.linspace(-half, half, grid)
  xx, yy = np.meshgrid(x, x, indexing="ij")  # vertex ix * grid + iy
  return np.stack([xx.ravel(), yy.ravel(), np.full(grid * grid, z)], -1).astype(np.float32)


def _pad_square(points):
  """Repeats the first point up to a square count (voxelize wants a grid)."""
  points = np.asarray(points, np.float32)
  side = int(np.ceil(np.sqrt(len(points))))
  pad = np.repeat(points[:1], side * side - len(points), axis=0)
  return np.concatenate([points, pad])


def test_random_points_match_reference():
  # A 2**-10 lattice: every value and every step of the index arithmetic is exact in
  # float32, and about 1 in 64 coordinates lies exactly on a voxel boundary.
  rng = np.random.default_rng(0)
  n = 40 * 40
  xy = rng.integers(-3 * 1024, 3 * 1024, (n, 2)) / 1024
  z = rng.integers(-100, 400, (n, 1)) / 1024
  points = np.concatenate([xy, z], -1).astype(np.float32)
  np.testing.assert_array_equal(voxel.voxelize(points, VC0), _reference_voxelize(points))


def test_edge_case_points_match_reference():
  edges = [
      (1.0, 1.0, 0.0), (-1.0, -1.0, 0.0), (1.0, -1.0, 0.1),  # exactly at +-1
      (-1 + 2 / 32, 0.5, 0.0), (0.0, -1 + 5 * 2 / 32, 0.0), (0.0, 0.0, 0.25 / 16),
      (0.5, 0.5, -0.2), (0.5, 0.5, -1e-6),  # below the floor -> layer 0
      (0.2, 0.1, 0.25), (0.2, 0.2, 3.0),  # at or above the top -> layer 15
      (3.0, 0.0, 0.0), (-1.03125, 0.0, 0.0), (2.96875, -4.5, 0.05),  # wrapped
      (0.999, -0.999, 0.2499), (-1 - 1e-7, 0.3, 0.0),  # just inside / below -1
  ]
  points = _pad_square(edges)
  got = np.asarray(voxel.voxelize(points, VC0))
  np.testing.assert_array_equal(got, _reference_voxelize(points))
  # Spelled out for a few, independent of the reference.
  assert got[0, 0, 0] == 1 and got[16, 16, 1] == 1 and got[24, 24, 0] == 1
  assert got[19, 19, 15] == 1 and got[19, 17, 15] == 1


def test_x_just_below_minus_one_stays_in_range():
  # (x + 1) mod 2 can round to 2.0 in float32 for x just below -1; the index wraps.
  points = _pad_square([(-1 - 1e-8, -1 - 1e-8, 0.0), (np.nextafter(np.float32(-1), -2),
                                                       0.0, 0.0)])
  got = np.asarray(voxel.voxelize(points, VC0))
  assert got.sum() >= 1 and got[:, :, 0].sum() == got.sum()


def test_flat_cloth_is_a_filled_square():
  # z = 0.03 m is layer floor(0.03 * 64) = 1 under the stated z convention.
  got = np.asarray(voxel.voxelize(_flat_cloth(41), config.VoxelConfig()))
  expected = np.zeros((32, 32, 16), np.float32)
  # x in [-0.7, 0.7] -> i from floor(0.3 * 16) = 4 to floor(1.7 * 16) = 27.
  expected[4:28, 4:28, 1] = 1
  np.testing.assert_array_equal(got, expected)


def test_coarse_grid_with_subdivision_gives_the_same_square():
  fine = voxel.voxelize(_flat_cloth(41), config.VoxelConfig())
  s = voxel.subdivision_for(1.4 / 10, config.VoxelConfig())
  coarse = voxel.voxelize(_flat_cloth(11), config.VoxelConfig(subdivide=s))
  np.testing.assert_array_equal(coarse, fine)
  # Without subdivision the 0.14 m spacing leaves holes between voxel columns.
  holes = voxel.voxelize(_flat_cloth(11), VC0)
  assert float(holes.sum()) < float(fine.sum())


def _wall(grid):
  """A cloth against a wall: flat at z = 0 for x < 0, then vertical up to 0.21 m.

  The corner (arc length 0.49 of 0.7) is a vertex of both the 41 and the 11 grid.
  """
  s = np.linspace(0.0, 0.7, grid)  # arc length along the cloth
  y = np.linspace(-0.35, 0.35, grid)
  ss, yy = np.meshgrid(s, y, indexing="ij")
  x = np.minimum(ss - 0.49, 0.0)
  z = np.maximum(ss - 0.49, 0.0)
  return np.stack([x.ravel(), yy.ravel(), z.ravel()], -1).astype(np.float32)


@pytest.mark.parametrize("grid", [41, 11])
def test_vertical_wall_has_no_holes_with_subdivision(grid):
  spacing = 0.7 / (grid - 1)
  vc = config.VoxelConfig(subdivide=voxel.subdivision_for(spacing, config.VoxelConfig()))
  got = np.asarray(voxel.voxelize(_wall(grid), vc))
  column = got[16, 16]  # x = 0 (the wall), y = 0
  np.testing.assert_array_equal(column[:14], 1)  # z in [0, 0.21] -> layers 0..13
  np.testing.assert_array_equal(column[14:], 0)
  # The bare grid (0.0175 m or 0.07 m spacing > 0.0156 m layers) skips layers.
  assert voxel.voxelize(_wall(grid), VC0)[16, 16, :14].sum() < 14


def test_subdivision_for():
  vc = config.VoxelConfig()
  assert voxel.subdivision_for(0.035, vc) == 2  # the 41 x 41 grid of a 1.4 m cloth
  assert voxel.subdivision_for(0.14, vc) == 11
  assert voxel.subdivision_for(0.001, vc) == 0
  with pytest.raises(ValueError, match="spacing"):
    voxel.subdivision_for(0.0, vc)


def test_mesh_points_keep_vertices_and_interpolate():
  rng = np.random.default_rng(1)
  vertices = rng.normal(size=(16, 3)).astype(np.float32)  # 4 x 4 grid
  points = np.asarray(voxel.mesh_points(vertices, 2)).reshape(10, 10, 3)
  mesh = vertices.reshape(4, 4, 3)
  np.testing.assert_array_equal(points[::3, ::3], mesh)
  # Bilinear point at parameters (1/3, 2/3) in quad (1, 2).
  u, w = 1 / 3, 2 / 3
  expected = ((1 - u) * (1 - w) * mesh[1, 2] + (1 - u) * w * mesh[1, 3] +
              u * (1 - w) * mesh[2, 2] + u * w * mesh[2, 3])
  np.testing.assert_allclose(points[4, 8], expected, rtol=1e-5, atol=1e-6)


def test_non_square_vertex_count_is_an_error():
  with pytest.raises(ValueError, match="vertices"):
    voxel.voxelize(np.zeros((10, 3), np.float32))
  with pytest.raises(ValueError, match="vertices"):
    voxel.voxelize(np.zeros((16, 2), np.float32))


def test_non_finite_points_are_dropped():
  points = _pad_square([(0.0, 0.0, 0.0), (np.nan, 0.5, 0.0), (0.5, np.inf, 0.0)])
  got = np.asarray(voxel.voxelize(points, VC0))
  assert got.sum() == 1 and got[16, 16, 0] == 1


def test_occlude_matches_reference():
  rng = np.random.default_rng(2)
  voxels = (rng.random((32, 32, 16)) < 0.05).astype(np.float32)
  got = voxel.occlude(voxels)
  np.testing.assert_array_equal(got, _reference_occlude(voxels))
  np.testing.assert_array_equal(voxel.occlude(got), got)  # idempotent
  batched = voxel.occlude(np.stack([voxels, voxels[::-1]]))
  np.testing.assert_array_equal(batched[1], _reference_occlude(voxels[::-1]))


def test_observe_applies_occlusion_by_config():
  cloth = _flat_cloth(41, z=0.1)  # layer 6
  plain = voxel.observe(cloth, config.VoxelConfig())
  occluded = voxel.observe(cloth, config.VoxelConfig(occlusion=True))
  assert float(plain[10, 10].sum()) == 1
  np.testing.assert_array_equal(occluded[10, 10], [1] * 7 + [0] * 9)
  np.testing.assert_array_equal(occluded, _reference_occlude(plain))


def test_jit_and_vmap_match_eager():
  rng = np.random.default_rng(3)
  states = (_flat_cloth(11)[None] + rng.normal(0, 0.1, (4, 121, 3))).astype(np.float32)
  vc = config.VoxelConfig(subdivide=3, occlusion=True)
  eager = np.stack([voxel.observe(s, vc) for s in states])
  jitted = jax.jit(jax.vmap(lambda s: voxel.observe(s, vc)))(states)
  np.testing.assert_array_equal(jitted, eager)
  assert jitted.dtype == jnp.float32 and jitted.shape == (4, 32, 32, 16)


def test_occupied_xy_matches_reference():
  rng = np.random.default_rng(4)
  vertices = rng.uniform(-0.5, 0.5, (25, 3)).astype(np.float32)
  points = rng.uniform(-1, 1, (50, 2)).astype(np.float32)
  d = np.linalg.norm(points[:, None] - vertices[None, :, :2], axis=-1)
  np.testing.assert_array_equal(voxel.occupied_xy(vertices, points, 0.1),
                                (d <= 0.1).any(-1))
  # Periodic: a point at x = 0.98 is near a vertex at x = -0.98 in the wrapped view.
  v = np.array([[-0.98, 0.0, 0.0]], np.float32)
  p = np.array([[0.98, 0.0]], np.float32)
  assert not voxel.occupied_xy(v, p, 0.05)[0]
  assert voxel.occupied_xy(v, p, 0.05, period=2.0)[0]
  with pytest.raises(ValueError, match="points"):
    voxel.occupied_xy(v, np.zeros((3,), np.float32), 0.1)
