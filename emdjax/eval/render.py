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


def cloth_states(path: str, states: Sequence[np.ndarray], titles: Sequence[str] | None = None,
                 actions: Sequence[np.ndarray] | None = None) -> str:
  """One 3D panel per cloth state ``[V, 3]`` (grid mesh), with the action drawn.

  Args:
    path: output PNG.
    states: vertex states, each ``[V, 3]`` metres with ``V = grid**2``.
    titles: a title per panel.
    actions: per panel, an action ``[6]`` applied from that state (or None).
  """
  v = np.asarray(states[0]).shape[0]
  grid = math.isqrt(v)
  if grid * grid != v:
    raise ValueError(f"states must hold grid**2 vertices, got {v}")
  tris = mesh_triangles(grid)
  fig = plt.figure(figsize=(3.2 * len(states), 3.2))
  for k, x in enumerate(states):
    x = np.asarray(x, np.float64)
    ax = fig.add_subplot(1, len(states), k + 1, projection="3d")
    ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=tris, color="tab:blue",
                    edgecolor="navy", linewidth=0.1, alpha=0.85)
    if actions is not None and actions[k] is not None:
      a = np.asarray(actions[k], np.float64)
      for g in (a[0:2], a[2:4]):
        ax.quiver(g[0], g[1], 0.05, a[4], a[5], 0.0, color="red", arrow_length_ratio=0.1)
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_zlim(0, 0.3)
    ax.set_box_aspect((2, 2, 0.6))
    ax.view_init(elev=55, azim=-60)
    if titles is not None:
      ax.set_title(titles[k], fontsize=8)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return path
