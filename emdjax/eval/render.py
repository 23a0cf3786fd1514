"""Headless pictures of executed cloth states (matplotlib 3D meshes, PNG).

The interactive counterpart is ``experiments/view_plan.py --viewer`` (MuJoCo's viewer,
where a display exists); this module needs no display and no OpenGL.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def mesh_triangles(grid: int) -> np.ndarray:
  """[2 (grid-1)^2, 3] vertex indices of the grid's triangles (vertex ix * grid + iy)."""
  ix, iy = np.meshgrid(np.arange(grid - 1), np.arange(grid - 1), indexing="ij")
  a = (ix * grid + iy).ravel()
  b, c, d = a + grid, a + 1, a + grid + 1
  return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def _grid_of(num_vertices: int, what: str) -> int:
  """The side of a square vertex grid of ``num_vertices``, or a ValueError naming ``what``."""
  grid = math.isqrt(num_vertices)
  if grid * grid != num_vertices:
    raise ValueError(f"{what} must hold grid**2 vertices, got {num_vertices}")
  return grid


def _draw_cloth(ax, x: np.ndarray, tris: np.ndarray, centre, half: float, top: float,
                title: str | None, fontsize: int) -> None:
  """Draws one cloth state ``x [V, 3]`` as a mesh on a 3D axis, in a box of ``half``
  metres around ``centre`` (xy) and ``top`` metres high."""
  ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=tris, color="tab:blue",
                  edgecolor="navy", linewidth=0.1, alpha=0.85)
  ax.set_xlim(centre[0] - half, centre[0] + half)
  ax.set_ylim(centre[1] - half, centre[1] + half)
  ax.set_zlim(0, top)
  ax.set_box_aspect((2, 2, max(0.6, 2 * top / (2 * half))))
  ax.view_init(elev=55, azim=-60)
  if title is not None:
    ax.set_title(title, fontsize=fontsize)


def cloth_states(path: str, states: Sequence[np.ndarray], titles: Sequence[str] | None = None,
                 actions: Sequence[np.ndarray] | None = None) -> str:
  """One 3D panel per cloth state ``[V, 3]`` (grid mesh), with the action drawn.

  Args:
    path: output PNG.
    states: vertex states, each ``[V, 3]`` metres with ``V = grid**2``.
    titles: a title per panel.
    actions: per panel, an action ``[6]`` applied from that state (or None).
  """
  tris = mesh_triangles(_grid_of(np.asarray(states[0]).shape[0], "states"))
  fig = plt.figure(figsize=(3.2 * len(states), 3.2))
  for k, x in enumerate(states):
    x = np.asarray(x, np.float64)
    ax = fig.add_subplot(1, len(states), k + 1, projection="3d")
    _draw_cloth(ax, x, tris, (0.0, 0.0), 1.0, 0.3, None if titles is None else titles[k], 8)
    if actions is not None and actions[k] is not None:
      a = np.asarray(actions[k], np.float64)
      for g in (a[0:2], a[2:4]):
        ax.quiver(g[0], g[1], 0.05, a[4], a[5], 0.0, color="red", arrow_length_ratio=0.1)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return path


def executed_trajectory(recordings, world: int = 0):
  """One world's frames across the calls of a closed loop, in one continuous frame.

  Each executed step starts in the network frame of its start state (the previous
  step's world frame shifted back by its displacement), so step ``t``'s frames are
  moved by the displacements of the grasping steps before it.

  Args:
    recordings: ``backends.RecordingSimulator.recorded``, one entry per step.
    world: the world (task) of each call's batch.

  Returns:
    ``(frames [T, V, 3], pinned [T, V] bool, step [T] int)``: positions, the vertices
    held at each frame (none once the step's hands let go) and the step index.
  """
  if not recordings:
    raise ValueError("no recorded steps to show")
  frames, pinned, steps = [], [], []
  shift = np.zeros(3)
  for t, r in enumerate(recordings):
    frames.append(np.asarray(r.frames)[:, world] + shift)
    pinned.append(r.held()[:, world])
    steps.append(np.full(len(frames[-1]), t))
    if r.grasped[world]:
      shift = shift + np.array([r.actions[world, 4], r.actions[world, 5], 0.0])
  return np.concatenate(frames), np.concatenate(pinned), np.concatenate(steps)


def cloth_video(path: str, frames: np.ndarray, titles: Sequence[str] | None = None,
                pinned: np.ndarray | None = None, fps: float = 12.0, dpi: int = 80) -> str:
  """An animation of cloth states ``frames [T, V, 3]`` (GIF, or MP4 where ffmpeg is).

  Args:
    path: output file, ``.gif`` (Pillow, always available with matplotlib) or ``.mp4``.
    frames: positions in metres; ``V = grid**2``.
    titles: one per frame.
    pinned: [T, V] bool, vertices drawn as held (red points) at each frame.
    fps: frames per second of the file (the simulation's own rate is 24).
  """
  from matplotlib import animation  # pylint: disable=g-import-not-at-top
  frames = np.asarray(frames, np.float64)
  if frames.ndim != 3 or frames.shape[-1] != 3 or len(frames) == 0:
    raise ValueError(f"frames must be [T, V, 3] with T >= 1, got {frames.shape}")
  grid = _grid_of(frames.shape[1], "frames")
  if titles is not None and len(titles) != len(frames):
    raise ValueError(f"{len(titles)} titles for {len(frames)} frames")
  if pinned is not None and np.shape(pinned) != frames.shape[:2]:
    raise ValueError(f"pinned must be {frames.shape[:2]}, got {np.shape(pinned)}")
  ext = os.path.splitext(path)[1].lower()
  if ext == ".gif":
    writer = animation.PillowWriter(fps=fps)
  elif ext == ".mp4":
    if not animation.FFMpegWriter.isAvailable():
      raise ValueError(f"writing {path} needs ffmpeg on the PATH; write a .gif instead")
    writer = animation.FFMpegWriter(fps=fps)
  else:
    raise ValueError(f"video path must end in .gif or .mp4, got {path!r}")
  tris = mesh_triangles(grid)
  lo, hi = frames[..., :2].min(axis=(0, 1)), frames[..., :2].max(axis=(0, 1))
  centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2 + 0.1, 0.5)
  top = max(0.3, float(frames[..., 2].max()) + 0.05)
  fig = plt.figure(figsize=(4.5, 4.5))
  ax = fig.add_subplot(projection="3d")

  def draw(k):
    ax.cla()
    x = frames[k]
    _draw_cloth(ax, x, tris, centre, half, top, None if titles is None else titles[k], 9)
    if pinned is not None and np.any(pinned[k]):
      h = x[pinned[k]]
      ax.scatter(h[:, 0], h[:, 1], h[:, 2], color="red", s=12, depthshade=False)
    ax.set_zticks([0.0, round(top, 2)])
    return []

  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  anim = animation.FuncAnimation(fig, draw, frames=len(frames), blit=False)
  anim.save(path, writer=writer, dpi=dpi)
  plt.close(fig)
  return path
