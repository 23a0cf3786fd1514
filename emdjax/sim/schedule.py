"""The simulation schedule both backends run, and what a simulation returns.

* ``make_schedule``: each world's ``Schedule`` for a batch of start states and
  actions (host side, NumPy): the pinned vertices, whether anything is grasped, the
  steps the hands hold (``num_move_steps`` of ``emdjax.sim.manipulation``) and the
  total steps (``num_move_steps + num_settle_steps``; 0 when nothing is grasped). A
  backend steps each world exactly its own ``total_steps``.
* ``checked_result``: the ``SimResult`` of a backend's settled states; a world that
  grasped nothing keeps its input, and ``divergence_reasons`` flags diverged ones.
* ``Simulator``: what a backend provides.
* ``shift_to_next_frame``: a settled state in the network frame of the next state.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from emdjax.sim import manipulation as manip
from emdjax.sim.config import SimConfig


class SimResult(NamedTuple):
  """Outcome of one batch of manipulations.

  vertices: [B, V, 3] float64 metres, settled positions, world frame of the input.
  grasped: [B] bool, some vertex was pinned.
  diverged: [B] bool, non-finite, outside ``max_abs_coord``, not at rest
    (``max_speed > rest_speed``) after settling, or a MuJoCo error / buffer overflow.
  max_speed: [B] float64 m/s, fastest vertex at the end.
  world_steps: [B] int64, physics steps simulated for each world.
  overflow: [B] bool, an MJX contact/constraint buffer overflowed (always False on
    the CPU backend, whose buffers grow).
  failed: [B] bool, MuJoCo reported an error for the world (C backend).
  ``divergence_reasons(config, vertices, max_speed, failed, overflow)`` says which
  check flagged a diverged world.
  """

  vertices: np.ndarray
  grasped: np.ndarray
  diverged: np.ndarray
  max_speed: np.ndarray
  world_steps: np.ndarray
  overflow: np.ndarray
  failed: np.ndarray


class Simulator(Protocol):
  """What both backends provide."""

  config: SimConfig
  backend: str

  def simulate(self, vertices, actions) -> SimResult:
    """Runs ``actions [B, 6]`` from ``vertices [B, V, 3]`` (at rest)."""


class Schedule(NamedTuple):
  """Per-world schedule derived from inputs (host side, ``make_schedule``)."""

  vertices: np.ndarray  # [B, V, 3] float64
  actions: np.ndarray  # [B, 6]
  pinned: np.ndarray  # [B, V] bool
  grasped: np.ndarray  # [B] bool
  move_steps: np.ndarray  # [B] int64
  total_steps: np.ndarray  # [B] int64, 0 when nothing is grasped


def make_schedule(config: SimConfig, vertices, actions) -> Schedule:
  """The ``Schedule`` of ``actions [B, 6]`` from ``vertices [B, V, 3]`` (both checked)."""
  x = manip.check_vertices(vertices, config.num_vertices)
  a = manip.check_actions(actions, batch=x.shape[0])
  pinned = manip.grasp_mask(x, a, config.pick_radius, config.snap_radius)
  grasped = pinned.any(axis=1)
  move = manip.num_move_steps(np.linalg.norm(a[:, 4:6], axis=1), config)
  total = np.where(grasped, move + manip.num_settle_steps(config), 0)
  return Schedule(x, a, pinned, grasped, move, total)


def world_schedule(schedule: Schedule, w: int) -> Schedule:
  """World ``w`` of ``schedule`` (each field without its batch axis)."""
  return Schedule(*(f[w] for f in schedule))


DIVERGENCE_REASONS = ("non_finite", "outside", "not_at_rest", "sim_error", "overflow")


def divergence_reasons(config: SimConfig, vertices: np.ndarray, speeds: np.ndarray,
                       failed: np.ndarray, overflow: np.ndarray) -> dict[str, np.ndarray]:
  """Per world ``[B]`` bool, why a settled state counts as diverged.

  Keys ``DIVERGENCE_REASONS``: non-finite positions or speed; a vertex outside
  ``max_abs_coord``; fastest vertex above ``rest_speed`` after settling (finite states
  only); a MuJoCo error (``failed``); an MJX buffer overflow. A world may have several.
  """
  finite = np.all(np.isfinite(vertices), axis=(1, 2)) & np.isfinite(speeds)
  inside = np.all(np.abs(np.nan_to_num(vertices, nan=np.inf)) <= config.max_abs_coord,
                  axis=(1, 2))
  return {"non_finite": ~finite, "outside": finite & ~inside,
          "not_at_rest": finite & (np.nan_to_num(speeds, nan=np.inf) > config.rest_speed),
          "sim_error": np.asarray(failed, bool), "overflow": np.asarray(overflow, bool)}


def checked_result(config: SimConfig, schedule: Schedule, vertices: np.ndarray,
                   speeds: np.ndarray, failed: np.ndarray, overflow: np.ndarray,
                   world_steps: np.ndarray) -> SimResult:
  """The ``SimResult`` of a backend's settled ``vertices`` and ``speeds``: puts back
  ungrasped inputs and flags divergence."""
  vertices = np.where(schedule.grasped[:, None, None], vertices, schedule.vertices)
  speeds = np.where(schedule.grasped, speeds, 0.0)
  reasons = divergence_reasons(config, vertices, speeds, failed, overflow)
  diverged = np.any(np.stack(list(reasons.values())), axis=0)
  return SimResult(vertices, schedule.grasped, diverged, speeds, world_steps, overflow,
                   failed)


def shift_to_next_frame(settled: np.ndarray, actions: np.ndarray,
                        grasped: np.ndarray) -> np.ndarray:
  """Network frame of the next state: ``settled - (dx, dy, 0)`` when grasped.

  Args:
    settled: [B, V, 3] world-frame (current frame) settled positions.
    actions: [B, 6].
    grasped: [B] bool.

  Returns:
    [B, V, 3] positions in the frame of the next state.
  """
  shift = np.zeros((len(actions), 1, 3))
  shift[:, 0, :2] = np.where(grasped[:, None], actions[:, 4:6], 0.0)
  return settled - shift

