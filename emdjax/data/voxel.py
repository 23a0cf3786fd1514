"""Binary voxel states of the cloth: periodic viewport, mesh sampling, occlusion.

Conventions (paper, System Architecture; the model, planner and tests rely on them),
for the default ``VoxelConfig`` (shape ``(32, 32, 16)``, ``half_extent`` 1 m,
``height`` 0.25 m):

- The viewport is 2 x 2 m in x, y and 0.25 m in z. Voxel ``(i, j, k)`` covers
  x in ``[-1 + i * 2/32, -1 + (i + 1) * 2/32)``, y likewise with ``j``, and z in
  ``[k * 0.25/16, (k + 1) * 0.25/16)``: the z voxels are 4 times thinner than the x, y
  ones, which is the paper's "z multiplied by 4" emphasis.
- x and y wrap periodically first: ``x' = (x + 1) mod 2 - 1`` (same for y), so x = 1
  lands in voxel 0 like x = -1.
- z is clamped: z < 0 goes to layer 0 and z >= 0.25 to layer 15.
- A voxel is 1 when one or more points fall in it, else 0 (float32). Non-finite
  points are dropped.

Points are the mesh vertices plus, when ``voxel_config.subdivide = s > 0``, the points of
every grid quad at the bilinear parameters ``(a / (s + 1), b / (s + 1))``,
``a, b = 0..s + 1``: the mesh upsampled to ``(grid - 1) * (s + 1) + 1`` points a side
(original vertices included exactly). When the spacing of those points stays below
the smallest voxel edge (0.0156 m in z), a straight line of them cannot skip a voxel
layer, so walls and slopes of the cloth rasterize without holes and the voxel state
no longer depends on the simulation grid (a 41 x 41 and an 11 x 11 flat cloth give
the same square). ``subdivision_for`` computes the smallest such ``s``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from emdjax.data import config as config_lib


def _grid_size(num_vertices: int) -> int:
  grid = math.isqrt(num_vertices)
  if grid * grid != num_vertices:
    raise ValueError(f"vertices must hold grid**2 vertices (a flexcomp grid), got "
                     f"{num_vertices}")
  return grid


def _check_vertices(vertices: jax.typing.ArrayLike) -> jax.Array:
  vertices = jnp.asarray(vertices)
  if vertices.ndim != 2 or vertices.shape[-1] != 3:
    raise ValueError(f"vertices must have shape [V, 3], got {vertices.shape}")
  return vertices


def subdivision_for(spacing: float, voxel_config: config_lib.VoxelConfig,
                    safety: float = 0.75) -> int:
  """The smallest ``subdivide`` that gives hole-free voxel surfaces.

  Args:
    spacing: rest distance between neighbouring grid vertices, metres (e.g.
      ``SimConfig.spacing``: 1.4 / 40 = 0.035 for the 41 x 41 grid).
    voxel_config: the voxel viewport.
    safety: the sampled points' spacing is at most ``safety`` times the smallest voxel
      edge, leaving room for stretching and for slanted lines.

  Returns:
    The number of extra points per cell edge (2 for the 41 x 41 grid, 11 for 11 x 11).
  """
  if not spacing > 0:
    raise ValueError(f"spacing must be > 0, got {spacing!r}")
  if not 0 < safety <= 1:
    raise ValueError(f"safety must lie in (0, 1], got {safety!r}")
  nx, ny, nz = voxel_config.shape
  h = voxel_config.half_extent
  edge = min(2 * h / nx, 2 * h / ny, voxel_config.height / nz)
  return max(0, math.ceil(spacing / (safety * edge)) - 1)


def _upsample_axis(mesh: jax.Array, axis: int, subdivide: int) -> jax.Array:
  """Linear interpolation along one grid axis; the original rows are kept exactly."""
  n = mesh.shape[axis]
  fine = (n - 1) * (subdivide + 1) + 1
  t = np.arange(fine) / (subdivide + 1)
  lo = np.minimum(np.floor(t).astype(np.int32), n - 2)
  frac = (t - lo).astype(np.float32)
  shape = [1] * mesh.ndim
  shape[axis] = fine
  frac = jnp.asarray(frac).reshape(shape)
  a = jnp.take(mesh, lo, axis=axis)
  b = jnp.take(mesh, lo + 1, axis=axis)
  # (1 - f) * a + f * b is exactly a where f == 0, so grid vertices stay put.
  return (1 - frac) * a + frac * b


def mesh_points(vertices: jax.typing.ArrayLike, subdivide: int) -> jax.Array:
  """The vertices plus ``subdivide`` bilinear points per cell edge of the grid mesh.

  Args:
    vertices: [V, 3] metres, ``V = grid**2``, vertex ``ix * grid + iy``.
    subdivide: extra points per cell edge (static); 0 returns the vertices.

  Returns:
    [P, 3] with ``P = ((grid - 1) * (subdivide + 1) + 1)**2``.
  """
  vertices = _check_vertices(vertices)
  grid = _grid_size(vertices.shape[0])
  if subdivide < 0:
    raise ValueError(f"subdivide must be >= 0, got {subdivide}")
  if subdivide == 0 or grid < 2:
    return vertices
  mesh = vertices.reshape(grid, grid, 3)
  mesh = _upsample_axis(_upsample_axis(mesh, 0, subdivide), 1, subdivide)
  return mesh.reshape(-1, 3)


def voxel_index(points: jax.typing.ArrayLike,
                voxel_config: config_lib.VoxelConfig) -> jax.Array:
  """The voxel ``(i, j, k)`` of each point, with the module's conventions.

  Args:
    points: [P, 3] metres.
    voxel_config: the voxel viewport.

  Returns:
    [P, 3] int32 voxel indices (x, y wrapped periodically, z clamped).
  """
  points = jnp.asarray(points)
  nx, ny, nz = voxel_config.shape
  h = voxel_config.half_extent
  # floor((x + h) * n / 2h) mod n equals floor((x' + h) * n / 2h) for the wrapped x',
  # and the integer mod cannot round to n the way a float mod can for x just below -h.
  i = jnp.floor((points[:, 0] + h) * (nx / (2 * h))).astype(jnp.int32) % nx
  j = jnp.floor((points[:, 1] + h) * (ny / (2 * h))).astype(jnp.int32) % ny
  z = jnp.clip(points[:, 2] * (nz / voxel_config.height), 0, nz - 1)
  k = jnp.floor(z).astype(jnp.int32)
  return jnp.stack([i, j, k], axis=-1)


def voxelize(vertices: jax.typing.ArrayLike,
             voxel_config: config_lib.VoxelConfig = config_lib.VoxelConfig()
             ) -> jax.Array:
  """The binary voxel state of one cloth mesh (conventions: module docstring).

  Args:
    vertices: [V, 3] metres in the state's frame, ``V = grid**2``, vertex
      ``ix * grid + iy``.
    voxel_config: the voxel viewport and ``subdivide`` (static).

  Returns:
    [32, 32, 16] float32 of 0/1 (``voxel_config.shape``).
  """
  points = mesh_points(vertices, voxel_config.subdivide)
  nx, ny, nz = voxel_config.shape
  ijk = voxel_index(points, voxel_config)
  flat = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]
  finite = jnp.all(jnp.isfinite(points), axis=-1)
  flat = jnp.where(finite, flat, nx * ny * nz)  # out of range: dropped below
  voxels = jnp.zeros(nx * ny * nz, jnp.float32).at[flat].set(1.0, mode="drop")
  return voxels.reshape(nx, ny, nz)


def occlude(voxels: jax.typing.ArrayLike) -> jax.Array:
  """The single top-down view (paper, Self-Occlusion).

  Every voxel below the top-most occupied voxel of its z column becomes 1.

  Args:
    voxels: [..., X, Y, Z] of 0/1, z last (e.g. [32, 32, 16]).

  Returns:
    Same shape and dtype: a reverse cumulative max along z.
  """
  voxels = jnp.asarray(voxels)
  if voxels.ndim < 1:
    raise ValueError(f"voxels must have a z axis, got shape {voxels.shape}")
  return jax.lax.cummax(voxels, axis=voxels.ndim - 1, reverse=True)


def observe(vertices: jax.typing.ArrayLike,
            voxel_config: config_lib.VoxelConfig = config_lib.VoxelConfig()
            ) -> jax.Array:
  """What the network sees: ``voxelize``, then ``occlude`` if ``voxel_config.occlusion``.

  Args:
    vertices: [V, 3] metres in the state's frame.
    voxel_config: the voxel viewport (static).

  Returns:
    [32, 32, 16] float32 of 0/1.
  """
  voxels = voxelize(vertices, voxel_config)
  return occlude(voxels) if voxel_config.occlusion else voxels


def occupied_xy(vertices: jax.typing.ArrayLike, points: jax.typing.ArrayLike,
                radius: jax.typing.ArrayLike, period: float | None = None) -> jax.Array:
  """Whether each xy point lies on the cloth: some vertex within ``radius`` in xy.

  This is the simulator's grasp test (a grasp pins the vertices within the pick
  radius), so a point with no vertex within the pick radius is a failure to grasp.

  Args:
    vertices: [V, 3] (or [V, 2]) metres; pass ``mesh_points(...)`` to test against
      the subdivided surface of a coarse grid.
    points: [P, 2] metres, same frame.
    radius: scalar metres (may be traced).
    period: if given (e.g. 2.0, the viewport), xy distances are periodic with it, so a
      point off the cloth is also off its wrapped image in the voxel view.

  Returns:
    [P] bool.
  """
  vertices = jnp.asarray(vertices)
  points = jnp.asarray(points)
  if vertices.ndim != 2 or vertices.shape[-1] not in (2, 3):
    raise ValueError(f"vertices must have shape [V, 3] or [V, 2], got {vertices.shape}")
  if points.ndim != 2 or points.shape[-1] != 2:
    raise ValueError(f"points must have shape [P, 2], got {points.shape}")
  diff = points[:, None, :] - vertices[None, :, :2]
  if period is not None:
    diff = diff - period * jnp.round(diff / period)
  dist2 = jnp.sum(diff * diff, axis=-1)
  return jnp.any(dist2 <= jnp.square(radius), axis=-1)
