"""Figures like the paper's (matplotlib, Agg backend, PNG files).

- ``topdown``: a voxel state seen from above, mean over z (Figure 3).
- ``prediction_rows``: input, target, reconstruction, prediction (Figure 6).
- ``plan_rows``: start, goal, each planned step's prediction and the executed outcome,
  with grasp points and displacement drawn (Figure 7).
- ``search_progress``: the loss of every search instance per iteration (Figure 8).
- ``training_curves``: training and validation losses over steps.
"""

from __future__ import annotations

import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# Voxel viewport (matches emdjax.data.voxel): x, y in [-1, 1).
_EXTENT = (-1.0, 1.0, -1.0, 1.0)


def topdown(voxels) -> np.ndarray:
  """[X, Y, Z] voxels -> [Y, X] image of the mean over z (rows are y, for imshow)."""
  v = np.clip(np.asarray(voxels, np.float32), 0.0, 1.0)
  if v.ndim != 3:
    raise ValueError(f"topdown expects [X, Y, Z] voxels, got shape {v.shape}")
  return v.mean(axis=2).T


def _show(ax, voxels, title: str | None = None):
  ax.imshow(topdown(voxels), origin="lower", extent=_EXTENT, cmap="viridis", vmin=0.0,
            vmax=0.5, interpolation="nearest")
  ax.set_xticks([])
  ax.set_yticks([])
  if title:
    ax.set_title(title, fontsize=8)


def _draw_action(ax, action):
  a = np.asarray(action, np.float32)
  g = a[:4].reshape(2, 2)
  d = a[4:6]
  for k, (gx, gy) in enumerate(g):
    ax.plot([gx], [gy], "o", color="magenta" if k == 0 else "red", markersize=4)
    ax.arrow(gx, gy, d[0], d[1], color="white", width=0.005, head_width=0.05,
             length_includes_head=True, alpha=0.8)
  ax.set_xlim(-1, 1)
  ax.set_ylim(-1, 1)


def _save(fig, path) -> str:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return str(path)


def prediction_rows(path, inputs, targets, reconstructions, predictions, actions,
                    errors: Sequence[float] | None = None) -> str:
  """One row per example: input (with action), target, D(E(s_i+1)), D(M(E(s_i), m_i))."""
  k = len(inputs)
  fig, axes = plt.subplots(k, 4, figsize=(6.4, 1.7 * k), squeeze=False)
  for i in range(k):
    _show(axes[i, 0], inputs[i], "input s_i" if i == 0 else None)
    _draw_action(axes[i, 0], actions[i])
    _show(axes[i, 1], targets[i], "target s_i+1" if i == 0 else None)
    _show(axes[i, 2], reconstructions[i], "D(E(s_i+1))" if i == 0 else None)
    title = "D(M(E(s_i),m_i))" if i == 0 else None
    _show(axes[i, 3], predictions[i], title)
    if errors is not None:
      axes[i, 3].text(1.05, 0.5, f"{errors[i]:.4f}", transform=axes[i, 3].transAxes,
                      fontsize=7, va="center")
  return _save(fig, path)


def plan_rows(path, starts, goals, plans, predicted_steps, achieved, errors=None) -> str:
  """One row per task: start, goal, each step's prediction (with action), outcome.

  Args:
    starts, goals, achieved: sequences of [X, Y, Z] voxel states.
    plans: sequence of [n, 6] actions (executed ones).
    predicted_steps: sequence of [n, X, Y, Z] predicted states per step.
  """
  k = len(starts)
  n = max(len(p) for p in plans)
  fig, axes = plt.subplots(k, n + 3, figsize=(1.6 * (n + 3), 1.7 * k), squeeze=False)
  for i in range(k):
    _show(axes[i, 0], starts[i], "start" if i == 0 else None)
    _show(axes[i, 1], goals[i], "goal" if i == 0 else None)
    for s in range(n):
      ax = axes[i, 2 + s]
      if s < len(plans[i]):
        _show(ax, predicted_steps[i][s], f"step {s + 1} (pred.)" if i == 0 else None)
        _draw_action(ax, plans[i][s])
      else:
        ax.axis("off")
    _show(axes[i, n + 2], achieved[i], "executed" if i == 0 else None)
    if errors is not None:
      axes[i, n + 2].text(1.05, 0.5, f"{errors[i]:.4f}", transform=axes[i, n + 2].transAxes,
                          fontsize=7, va="center")
  return _save(fig, path)


def search_progress(path, losses, title: str = "plan search") -> str:
  """Loss of every search instance per iteration ([I, T]; NaN after early stop)."""
  losses = np.asarray(losses, np.float64)
  fig, ax = plt.subplots(figsize=(5, 3))
  for i, row in enumerate(losses):
    ax.plot(row, lw=1, alpha=0.8, label=f"instance {i}" if i < 10 else None)
  ax.set_yscale("log")
  ax.set_xlabel("iteration")
  ax.set_ylabel("planning loss")
  ax.set_title(title, fontsize=9)
  return _save(fig, path)


def training_curves(path, records: Sequence[dict]) -> str:
  """Training (per logged step) and validation losses from the trainer's JSONL records."""
  fig, ax = plt.subplots(figsize=(5.5, 3.2))
  for key, style in (("loss_s", "-"), ("loss_c", "--"), ("loss_r", ":")):
    pts = [(r["step"], r[key]) for r in records if key in r and r.get("kind") == "train"]
    if pts:
      s, v = zip(*pts)
      ax.plot(s, v, style, lw=1, label=f"train {key}")
  val = [(r["step"], r["val_loss_s"]) for r in records if "val_loss_s" in r]
  if val:
    s, v = zip(*val)
    ax.plot(s, v, "o-", ms=3, label="validation loss_s")
  ax.set_yscale("log")
  ax.set_xlabel("step")
  ax.legend(fontsize=7)
  return _save(fig, path)
