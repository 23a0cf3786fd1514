"""The C MuJoCo backend: ``CpuSimulator`` and the recording of trajectories.

``CpuSimulator`` steps the worlds of a batch with ``mujoco.batch.Batch`` (one
``mj_step`` per world per call, on a thread pool), following ``make_schedule``;
``CpuSimulator.trajectory`` also records the cloth while it moves (a ``Recording``),
and ``RecordingSimulator`` keeps the recording of every ``simulate`` call.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import mujoco
import mujoco.batch  # noqa: F401  (registers mujoco.batch)

import numpy as np

from emdjax.sim import cloth
from emdjax.sim import manipulation as manip
from emdjax.sim.config import SimConfig
from emdjax.sim.schedule import Schedule, SimResult, checked_result, make_schedule


class CpuSimulator:
  """C MuJoCo, worlds stepped on ``nthread`` threads by ``mujoco.batch.Batch``."""

  backend = "cpu"

  def __init__(self, config: SimConfig, batch_size: int | None = None, nthread: int = 0):
    if nthread < 0:
      raise ValueError(f"nthread must be >= 0 (0: all CPUs), got {nthread}")
    self.config = config
    self.batch_size = batch_size
    self.nthread = nthread or (os.cpu_count() or 1)
    self.model = cloth.build_model(config)
    self.rest = cloth.vertex_rest_positions(self.model, config)

  def simulate(self, vertices, actions) -> SimResult:
    """See ``Simulator.simulate``; any batch size (``batch_size`` is a hint only)."""
    return self._simulate(make_schedule(self.config, vertices, actions), 0)[0]

  def trajectory(self, vertices, actions, every: int | None = None
                 ) -> tuple[SimResult, "Recording"]:
    """``simulate``, also recording the cloth while it moves (for videos and viewers).

    Args:
      vertices: [B, V, 3] start states (at rest), world frame.
      actions: [B, 6].
      every: physics steps between recorded frames (default: one animation frame,
        ``manipulation.steps_per_frame``).

    Returns:
      ``(result, recording)``: ``result`` equals ``simulate``'s bit for bit;
      ``recording.frames [T, B, V, 3]`` holds the positions at physics steps
      ``recording.steps`` = 0, every, 2 every, ... and the last step of the longest
      world (a finished world holds its settled state, one that grasps nothing its
      input).
    """
    every = manip.steps_per_frame(self.config) if every is None else every
    if not (isinstance(every, (int, np.integer)) and every >= 1):
      raise ValueError(f"every must be an integer >= 1 (physics steps), got {every!r}")
    plan = make_schedule(self.config, vertices, actions)
    result, frames, steps = self._simulate(plan, int(every))
    return result, Recording(np.stack(frames), np.asarray(steps), plan.pinned,
                             np.where(plan.grasped, plan.move_steps, 0), plan.actions,
                             result.grasped)

  def _simulate(self, plan: Schedule, every: int):
    """The batch's simulation; with ``every > 0`` also its frames and their step
    indices (see ``trajectory``)."""
    c = self.config
    b, v = plan.pinned.shape
    out = plan.vertices.copy()
    frames, steps = ([out.copy()], [0]) if every else (None, None)
    speeds = np.zeros(b)
    failed = np.zeros(b, bool)
    steps_done = np.zeros(b, np.int64)
    todo = np.nonzero(plan.grasped)[0]
    if todo.size:
      batch = mujoco.batch.Batch(self.model, nsim=todo.size,
                                 nthread=min(self.nthread, todo.size))
      batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE.value)
      qpos, qvel = batch.bind("qpos"), batch.bind("qvel")
      positions = lambda: np.asarray(qpos).reshape(todo.size, v, 3) + self.rest
      start = plan.vertices[todo] - self.rest  # [n, V, 3] qpos of the start state
      qpos[:] = start.reshape(todo.size, -1)
      qvel[:] = 0.0
      pinned = plan.pinned[todo]
      move = plan.move_steps[todo]
      total = plan.total_steps[todo]
      disp = plan.actions[todo, 4:6]
      alive = np.ones(todo.size, bool)
      last = int(total.max())
      for k in range(last):
        moving = np.nonzero((k < move) & alive)[0]
        if moving.size:
          offset, vel = manip.pin_targets(k, disp[moving], c)
          q = qpos[moving].reshape(moving.size, v, 3)
          w = qvel[moving].reshape(moving.size, v, 3)
          m = pinned[moving]
          q = np.where(m[..., None], start[moving] + offset[:, None], q)
          w = np.where(m[..., None], np.broadcast_to(vel[:, None], w.shape), w)
          qpos[moving] = q.reshape(moving.size, -1)
          qvel[moving] = w.reshape(moving.size, -1)
        active = np.nonzero((k < total) & alive)[0]
        try:
          batch.step(ids=active)
        except mujoco.batch.SimulationError as e:
          alive[e.ids] = False
        steps_done[todo[active]] += 1
        if every and ((k + 1) % every == 0 or k + 1 == last):
          frame = out.copy()
          frame[todo] = positions()
          frames.append(frame)
          steps.append(k + 1)
      failed[todo] = ~alive
      out[todo] = positions()
      speeds[todo] = np.linalg.norm(np.asarray(qvel).reshape(todo.size, v, 3), axis=-1).max(1)
    result = checked_result(c, plan, out, speeds, failed, np.zeros(b, bool), steps_done)
    return result, frames, steps


class Recording(NamedTuple):
  """One recorded batch of manipulations (``CpuSimulator.trajectory``).

  frames: [T, B, V, 3] float64 world-frame positions.
  steps: [T] int, the physics step of each frame (0: the start state).
  pinned: [B, V] bool, the grasped vertices.
  move_steps: [B] int, steps with the hands holding (0 when nothing is grasped).
  actions: [B, 6] as simulated.
  grasped: [B] bool.
  """

  frames: np.ndarray
  steps: np.ndarray
  pinned: np.ndarray
  move_steps: np.ndarray
  actions: np.ndarray
  grasped: np.ndarray

  def held(self) -> np.ndarray:
    """[T, B, V] bool: the vertices in the hands at each frame."""
    holding = self.steps[:, None] < self.move_steps[None, :]  # [T, B]
    return holding[..., None] & self.pinned[None]


class RecordingSimulator:
  """Wraps a ``CpuSimulator``: ``simulate`` as usual, keeping every call's frames.

  ``make_batch_step_fn(RecordingSimulator(sim))`` executes plans exactly as the
  wrapped simulator does and leaves in ``recorded`` one ``Recording`` per call, with
  the actions as simulated (after the step's grasp unwrapping), for
  ``emdjax.eval.render.cloth_video`` or a viewer.
  """

  def __init__(self, simulator: CpuSimulator, every: int | None = None):
    if not hasattr(simulator, "trajectory"):
      raise TypeError(f"{type(simulator).__name__} cannot record trajectories "
                      "(use the cpu backend)")
    self.simulator = simulator
    self.config = simulator.config
    self.backend = simulator.backend
    self.every = every
    self.recorded: list[Recording] = []

  def simulate(self, vertices, actions) -> SimResult:
    result, recording = self.simulator.trajectory(vertices, actions, self.every)
    self.recorded.append(recording)
    return result
