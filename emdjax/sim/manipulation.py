"""The manipulation format, grasp selection, and the lift/move/release/settle schedule.

An action is 6 floats ``(g1x, g1y, g2x, g2y, dx, dy)`` in metres, in the frame of the
current state (paper, Task Design): two grasp points and one shared horizontal
displacement. A one-handed manipulation has ``g2 == g1`` (both hands at one point,
physically the same as one hand).

Grasping pins every cloth vertex whose xy distance to a grasp point is at most
``pick_radius`` (all layers of a folded cloth). With ``SimConfig.grasp_snap`` a grasp
point first moves to its nearest vertex in xy when that lies within ``snap_radius``
(half a flat grid cell's diagonal), so any point on a coarse cloth grasps the cloth
under it; a point at a vertex (every generator grasp) stays where it is. A grasp point
that finds no vertex grasps nothing; when neither does, the cloth stays put.

Motion (paper, Data Generation): both hands start where they grasp and move
identically, so each pinned vertex keeps its offset to its hand and follows
``start + hand_offset(t)``. The vertical offset grows at ``speed`` m/frame up to
``lift_height`` (relative to the start height, so a grasp on a folded stack lifts
the stack by ``lift_height``); the horizontal offset grows along ``(dx, dy)`` at
``speed`` m/frame, simultaneously, until it reaches the displacement. The hands then
release at the height they reached, and the cloth settles for ``settle_frames``
frames. Time is continuous: the schedule is sampled at every physics step, so the
timestep need not divide the frame length.
"""

from __future__ import annotations

import math

import numpy as np

from emdjax.sim.config import SimConfig

ACTION_SIZE = 6


def check_actions(actions, batch: int | None = None, name: str = "actions") -> np.ndarray:
  """Validates a batch of actions and returns it as float64 ``[B, 6]``.

  Raises:
    ValueError: naming ``name`` when the shape is not ``[B, 6]`` (or ``[batch, 6]``)
      or a value is not finite.
  """
  a = np.asarray(actions, dtype=np.float64)
  if a.ndim != 2 or a.shape[1] != ACTION_SIZE:
    raise ValueError(f"{name} must have shape [B, {ACTION_SIZE}] "
                     f"(g1x, g1y, g2x, g2y, dx, dy), got {a.shape}")
  if batch is not None and a.shape[0] != batch:
    raise ValueError(f"{name} has {a.shape[0]} rows, expected {batch}")
  if not np.all(np.isfinite(a)):
    bad = np.argwhere(~np.isfinite(a))[0]
    raise ValueError(f"{name} must be finite; {name}[{bad[0]}, {bad[1]}] = {a[tuple(bad)]}")
  return a


def check_vertices(vertices, num_vertices: int, name: str = "vertices") -> np.ndarray:
  """Validates a batch of states and returns it as float64 ``[B, V, 3]``.

  Raises:
    ValueError: naming ``name`` on a wrong shape or a non-finite value.
  """
  x = np.asarray(vertices, dtype=np.float64)
  if x.ndim != 3 or x.shape[1:] != (num_vertices, 3):
    raise ValueError(f"{name} must have shape [B, {num_vertices}, 3], got {x.shape}")
  if not np.all(np.isfinite(x)):
    raise ValueError(f"{name} must be finite")
  return x


def snap_points(vertices: np.ndarray, points: np.ndarray, snap_radius: float) -> np.ndarray:
  """Moves each point to its nearest vertex in xy if that lies within ``snap_radius``.

  Args:
    vertices: [B, V, 3] metres.
    points: [B, 2] metres, same frame.
    snap_radius: metres; 0 leaves every point where it is.

  Returns:
    [B, 2], the snapped points (the others unchanged).
  """
  xy = vertices[..., :2]
  d = np.linalg.norm(xy - points[:, None, :], axis=-1)
  nearest = np.argmin(d, axis=1)
  near_xy = np.take_along_axis(xy, nearest[:, None, None], axis=1)[:, 0]
  close = np.take_along_axis(d, nearest[:, None], axis=1)[:, 0] <= snap_radius
  return np.where(close[:, None], near_xy, points)


def unwrap_grasps(vertices: np.ndarray, actions: np.ndarray, period: float) -> np.ndarray:
  """Moves each grasp point to its periodic image nearest the cloth.

  The network's voxel view wraps x and y with ``period`` (the viewport, 2 m by
  default), the table does not: a cloth that drifted past the viewport's edge is seen
  (and grasped by a planner) at its wrapped image. Each grasp point ``g`` moves by the
  multiple of ``period`` (per axis) that puts it nearest, in xy, to the vertex closest
  to it in the periodic metric, so a grasp on the wrapped view grasps the cloth there.
  A point already nearest to the cloth (every generator grasp) stays where it is; the
  displacement is unchanged.

  Args:
    vertices: [B, V, 3] metres, the frame of the actions.
    actions: [B, 6] ``(g1x, g1y, g2x, g2y, dx, dy)``.
    period: metres, > 0.

  Returns:
    [B, 6] float64 actions.
  """
  if not (np.isfinite(period) and period > 0):
    raise ValueError(f"period must be a finite number > 0, got {period!r}")
  xy = np.asarray(vertices, np.float64)[..., :2]
  out = np.array(actions, np.float64)
  for h in (0, 2):
    g = out[:, h:h + 2]
    diff = xy - g[:, None, :]  # [B, V, 2]
    wrapped = diff - period * np.round(diff / period)
    nearest = np.argmin(np.sum(np.square(wrapped), axis=-1), axis=1)
    take = lambda a: np.take_along_axis(a, nearest[:, None, None], axis=1)[:, 0]
    out[:, h:h + 2] = g + (take(diff) - take(wrapped))  # a multiple of period per axis
  return out


def grasp_mask(vertices: np.ndarray, actions: np.ndarray, pick_radius: float,
               snap_radius: float = 0.0) -> np.ndarray:
  """Which vertices each action pins.

  Args:
    vertices: [B, V, 3] metres, the frame of the actions.
    actions: [B, 6] ``(g1x, g1y, g2x, g2y, dx, dy)``.
    pick_radius: metres; xy distance within which a grasp point pins a vertex.
    snap_radius: metres; a grasp point first moves to its nearest vertex within this
      xy distance (``snap_points``; 0: no snapping).

  Returns:
    [B, V] bool, True for vertices within ``pick_radius`` of either (snapped) grasp
    point.
  """
  xy = vertices[..., :2]
  mask = np.zeros(xy.shape[:2], bool)
  for g in (actions[:, 0:2], actions[:, 2:4]):
    if snap_radius > 0:
      g = snap_points(vertices, g, snap_radius)
    mask |= np.linalg.norm(xy - g[:, None, :], axis=-1) <= pick_radius
  return mask


def move_time(displacement_norm, config: SimConfig):
  """Seconds from grasp to release: the longer of the lift and the move."""
  frames = np.maximum(displacement_norm, config.lift_height) / config.speed
  return frames * config.frame_dt


def num_move_steps(displacement_norm, config: SimConfig) -> np.ndarray:
  """Physics steps with the hands holding the cloth, ``ceil(move_time / timestep)``."""
  t = move_time(np.asarray(displacement_norm, dtype=np.float64), config)
  return np.ceil(t / config.timestep - 1e-9).astype(np.int64)


def steps_per_frame(config: SimConfig) -> int:
  """Physics steps in one frame, ``frame_dt / timestep`` rounded up."""
  return int(math.ceil(config.frame_dt / config.timestep - 1e-9))


def num_settle_steps(config: SimConfig) -> int:
  """Physics steps after release: ``settle_frames`` frames, rounded up."""
  return int(math.ceil(config.settle_frames * config.frame_dt / config.timestep - 1e-9))


def num_frames(displacement_norm, config: SimConfig) -> np.ndarray:
  """Animation frames of a manipulation (move + settle), for grouping by duration."""
  t = move_time(np.asarray(displacement_norm, dtype=np.float64), config)
  return np.ceil(t / config.frame_dt - 1e-9).astype(np.int64) + config.settle_frames


def hand_offset(t, displacement, config: SimConfig, xp=np):
  """Offset of every hand from its start at time ``t`` seconds after grasping.

  Args:
    t: [...] seconds (clipped to the move time by the caller's schedule).
    displacement: [..., 2] metres, ``(dx, dy)``.
    config: the motion parameters.
    xp: ``numpy`` or ``jax.numpy`` (the MJX backend evaluates this under jit).

  Returns:
    [..., 3] metres.
  """
  frames = t / config.frame_dt
  travelled = config.speed * frames
  norm = xp.sqrt(xp.sum(displacement * displacement, axis=-1))
  horizontal = xp.minimum(travelled, norm)
  unit = displacement / xp.maximum(norm, 1e-12)[..., None]
  vertical = xp.minimum(travelled, config.lift_height) + xp.zeros_like(horizontal)
  horizontal = horizontal + xp.zeros_like(vertical)
  return xp.concatenate([unit * horizontal[..., None], vertical[..., None]], axis=-1)


def pin_targets(step, displacement, config: SimConfig, xp=np):
  """Hand offset at physics step ``step`` and the velocity that reaches the next one.

  The velocity is the finite difference to the next step's offset, so that a pinned
  vertex advanced by the integrator lands on the schedule.

  Args:
    step: [...] int, physics step index (0 = grasp).
    displacement: [..., 2] metres.

  Returns:
    (offset [..., 3] metres, velocity [..., 3] m/s).
  """
  dt = config.timestep
  t0 = step * dt
  now = hand_offset(t0, displacement, config, xp)
  nxt = hand_offset(t0 + dt, displacement, config, xp)
  return now, (nxt - now) / dt
