"""Simulator throughput (``experiments/benchmark.py --task=sim``).

World-steps/s, vertex-steps/s, first-call compile time, buffer overflows and peak
memory per grid, batch size and (MJX) CUDA graph mode. With ``steps > 0`` every world
runs a fixed lift-and-drag of exactly that many physics steps (no settling, so the
``diverged`` column, which includes "not at rest", counts every world); with
``steps = 0`` random manipulations from the start state (the dataset's first-step
mix; each world runs its own length, a batch runs to its longest).
"""

from __future__ import annotations

import itertools
import json
import time
from typing import Sequence

import numpy as np

from emdjax.bench import common
from emdjax.data import dataset
from emdjax.sim import backends, cloth
from emdjax.sim.config import SimConfig


def _start_states(config: SimConfig, worlds: int, gen: np.random.Generator,
                  start_data: str | None, start_state: int) -> np.ndarray:
  """[worlds, V, 3] start states: the flat cloth, or stored states of ``start_data``."""
  v = config.num_vertices
  if start_data is None:
    return np.broadcast_to(cloth.flat_vertices(config), (worlds, v, 3)).copy()
  stored = dataset.finished_vertices(start_data)
  if stored.shape[2] != v:
    raise ValueError(f"--start_data {start_data!r} holds {stored.shape[2]} vertices per "
                     f"state, the {config.grid} x {config.grid} cloth has {v}")
  if not 0 <= start_state < stored.shape[1]:
    raise ValueError(f"--start_state must be in [0, {stored.shape[1] - 1}], got "
                     f"{start_state}")
  rows = gen.choice(stored.shape[0], size=worlds, replace=worlds > stored.shape[0])
  return np.asarray(stored[np.sort(rows), start_state], np.float64)


def _workload(config: SimConfig, worlds: int, steps: int, seed: int,
              start_data: str | None = None, start_state: int = 1):
  """Start states and actions for one batch."""
  gen = np.random.default_rng(seed)
  v = config.num_vertices
  start = _start_states(config, worlds, gen, start_data, start_state)
  pick = gen.integers(0, v, size=(worlds, 2))
  two = gen.random(worlds) < 0.5
  idx = np.arange(worlds)
  g1 = start[idx, pick[:, 0], :2]
  g2 = np.where(two[:, None], start[idx, pick[:, 1], :2], g1)
  if steps > 0:
    # Horizontal travel of exactly `steps` steps (at least the lift), random direction.
    length = max(steps * config.timestep / config.frame_dt * config.speed, config.lift_height)
    angle = gen.uniform(0, 2 * np.pi, worlds)
    disp = length * np.stack([np.cos(angle), np.sin(angle)], axis=1)
  else:
    disp = gen.uniform(-1.4, 1.4, size=(worlds, 2))
  actions = np.concatenate([g1, g2, disp], axis=1)
  return start, actions


def _divergence_breakdown(sim, res) -> dict:
  """Why the last call's worlds diverged, and (MJX) how many had an EPA contact
  dropped, overall and among the diverged ones (is EPA behind the rest-check
  failures?)."""
  reasons = backends.divergence_reasons(sim.config, res.vertices, res.max_speed,
                                        res.failed, res.overflow)
  out = {"diverged_reasons": {k: int(v.sum()) for k, v in reasons.items() if v.any()}}
  moved = res.max_speed[res.grasped]
  if moved.size:  # fastest vertex at the end (the rest check compares it to rest_speed)
    out["end_speed_m_s"] = {q: float(np.percentile(moved, p))
                            for q, p in (("p50", 50), ("p90", 90), ("max", 100))}
  epa = getattr(sim, "last_epa_horizon", None)
  if epa is not None and len(epa) == len(res.diverged):
    out["epa_worlds"] = int(epa.sum())
    out["diverged_with_epa"] = int((epa & res.diverged).sum())
  return out


def sim_task(*, backend: str, grids: Sequence[str], worlds: Sequence[str], steps: int,
             timestep: float, rest_speed: float, solver_iterations: int,
             ls_iterations: int, repeats: int, nthread: int,
             naconmax_per_world: int | None, njmax: int | None,
             graph_min_graph_size: int | None, seed: int, start_data: str | None,
             start_state: int, slots: int | None,
             graph_modes: Sequence[str]) -> list[dict]:
  """World-steps/s per grid and batch size.

  Args:
    backend: "cpu" (C MuJoCo) or "mjx" (MJX warp).
    grids, worlds: grid sizes and worlds per batch (integers as strings), one row per
      combination (and per graph mode).
    steps: physics steps per world, 0 for random manipulations.
    timestep, rest_speed, solver_iterations, ls_iterations: of the ``SimConfig``.
    repeats: timed calls after the first (the row has their median).
    nthread: cpu threads (0: all).
    naconmax_per_world, njmax: mjx buffer sizes (None or 0: the backend's).
    graph_min_graph_size: mjx, the ``xla_gpu_graph_min_graph_size`` compiler option.
    seed: of the workload.
    start_data, start_state: start from state ``start_state`` of this dataset's
      sequences (grasp points at random vertices) instead of the flat cloth.
    slots: mjx simulator slots (None: one per world).
    graph_modes: mjx CUDA graph modes, "default" or names of
      ``emdjax.sim.backends.GRAPH_MODES``.
  """
  rows = []
  modes = [None if m == "default" else m for m in graph_modes]
  if backend == "cpu":
    modes = [None]
  for grid, num_worlds, mode in itertools.product(map(int, grids), map(int, worlds), modes):
    config = SimConfig(grid=grid, timestep=timestep, rest_speed=rest_speed,
                       solver_iterations=solver_iterations,
                       ls_iterations=ls_iterations,
                       settle_frames=0 if steps > 0 else SimConfig.settle_frames)
    options = {}
    if backend == "cpu":
      options["nthread"] = nthread
    else:
      options["raise_on_overflow"] = False
      if naconmax_per_world:
        options["naconmax_per_world"] = naconmax_per_world
      if njmax:
        options["njmax"] = njmax
      if mode is not None:
        options["graph_mode"] = mode
      if graph_min_graph_size is not None:
        options["compiler_options"] = {
            "xla_gpu_graph_min_graph_size": graph_min_graph_size}
    t0 = time.perf_counter()
    batch = slots if backend == "mjx" and slots else num_worlds
    sim = backends.make_simulator(config, backend, batch_size=batch, **options)
    x, a = _workload(config, num_worlds, steps, seed, start_data, start_state)
    res = sim.simulate(x, a)
    first = time.perf_counter() - t0
    times, overflow, diverged = [], bool(res.overflow.any()), int(res.diverged.sum())
    for _ in range(repeats):
      t = time.perf_counter()
      res = sim.simulate(x, a)
      times.append(time.perf_counter() - t)
      overflow |= bool(res.overflow.any())
    wall = float(np.median(times)) if times else first
    world_steps = int(res.world_steps.sum())
    # Slot-steps if every slot ran until the longest manipulation (slots == worlds).
    padded = int(res.world_steps.max()) * num_worlds
    row = {
        "backend": backend, "grid": grid, "vertices": config.num_vertices,
        "worlds": num_worlds, "slots": batch, "graph_mode": mode or "default",
        "start": f"state {start_state} of {start_data}" if start_data else "flat",
        "timestep": config.timestep, "rest_speed": config.rest_speed,
        "solver_iterations": config.solver_iterations, "ls_iterations": config.ls_iterations,
        "steps_per_world": int(res.world_steps.max()), "world_steps": world_steps,
        "wall_s": wall, "world_steps_per_s": world_steps / wall,
        "vertex_steps_per_s": world_steps * config.num_vertices / wall,
        "padded_world_steps_per_s": padded / wall,
        "first_call_s": first, "overflow": overflow, "diverged": diverged,
        **_divergence_breakdown(sim, res),
        "naconmax_per_world": getattr(sim, "naconmax_per_world", None),
        "njmax": getattr(sim, "njmax", None), "oom_shrinks": getattr(sim, "shrinks", 0),
        "buffer_peaks": getattr(sim, "peak_usage", None), **common.peak_memory(),
    }
    rows.append(row)
    print(json.dumps(row), flush=True)
  return rows
