r"""Benchmarks; one function per task in ``TASKS``.

Simulation throughput (world-steps/s, vertex-steps/s, first-call compile time,
buffer overflows, peak memory), CPU here and MJX warp on the GPU:
  python experiments/benchmark.py --task=sim --backend=cpu --grid=15,21 --worlds=2,8
  python experiments/benchmark.py --task=sim --backend=mjx --grid=21,31,41 \
      --worlds=256,512,1024 --out=sim_bench.json

``--steps=N`` runs a fixed lift-and-drag of exactly N physics steps per world (no
settling); ``--steps=0`` runs random manipulations from the flat state (the dataset's
first-step mix; each world runs its own length, a batch runs to its longest).
With ``--steps > 0`` there is no settling, so the ``diverged`` column (which includes
"not at rest") counts every world; it is meaningful only with ``--steps=0``.
"""

import json
import os
import resource
import sys
import time

from absl import app
from absl import flags
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from emdjax.sim import backends  # pylint: disable=g-import-not-at-top,wrong-import-position
from emdjax.sim import cloth  # pylint: disable=g-import-not-at-top,wrong-import-position
from emdjax.sim.config import SimConfig  # pylint: disable=g-import-not-at-top,wrong-import-position

_TASK = flags.DEFINE_string("task", "sim", "which benchmark to run")
_OUT = flags.DEFINE_string("out", None, "write the results as JSON here")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "simulator backend")
_GRID = flags.DEFINE_list("grid", ["21"], "grid sizes")
_WORLDS = flags.DEFINE_list("worlds", ["2"], "worlds per batch")
_STEPS = flags.DEFINE_integer("steps", 100, "physics steps per world (0: random manipulations)")
_TIMESTEP = flags.DEFINE_float("timestep", SimConfig.timestep, "physics timestep, s")
_ITERS = flags.DEFINE_integer("solver_iterations", SimConfig.solver_iterations, "solver iterations")
_LS = flags.DEFINE_integer("ls_iterations", SimConfig.ls_iterations, "line-search iterations")
_REPEATS = flags.DEFINE_integer("repeats", 2, "timed calls after the first")
_NTHREAD = flags.DEFINE_integer("nthread", 0, "cpu threads (0: all)")
_NACON = flags.DEFINE_integer("naconmax_per_world", None, "mjx contacts per world")
_NJMAX = flags.DEFINE_integer("njmax", None, "mjx constraint rows per world")
_GRAPH_MIN = flags.DEFINE_integer("xla_gpu_graph_min_graph_size", None,
                                  "XLA GPU compiler option (the MJX warp benchmark uses 1)")
_SEED = flags.DEFINE_integer("seed", 0, "seed of the random manipulations")


def _peak_memory() -> dict:
  out = {"host_max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
  try:
    import jax  # pylint: disable=g-import-not-at-top
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
      out["device_peak_mb"] = stats["peak_bytes_in_use"] / 2**20
  except Exception:  # pylint: disable=broad-except
    pass
  return out


def _workload(config: SimConfig, worlds: int, steps: int, seed: int):
  """Start states and actions for one batch."""
  gen = np.random.default_rng(seed)
  flat = cloth.flat_vertices(config)
  v = config.num_vertices
  pick = gen.integers(0, v, size=(worlds, 2))
  two = gen.random(worlds) < 0.5
  g1 = flat[pick[:, 0], :2]
  g2 = np.where(two[:, None], flat[pick[:, 1], :2], g1)
  if steps > 0:
    # Horizontal travel of exactly `steps` steps (at least the lift), random direction.
    length = max(steps * config.timestep / config.frame_dt * config.speed, config.lift_height)
    angle = gen.uniform(0, 2 * np.pi, worlds)
    disp = length * np.stack([np.cos(angle), np.sin(angle)], axis=1)
  else:
    disp = gen.uniform(-1.4, 1.4, size=(worlds, 2))
  actions = np.concatenate([g1, g2, disp], axis=1)
  return np.broadcast_to(flat, (worlds, v, 3)).copy(), actions


def sim_task() -> list[dict]:
  """World-steps/s per grid and batch size."""
  rows = []
  for grid in map(int, _GRID.value):
    for worlds in map(int, _WORLDS.value):
      config = SimConfig(grid=grid, timestep=_TIMESTEP.value, solver_iterations=_ITERS.value,
                         ls_iterations=_LS.value,
                         settle_frames=0 if _STEPS.value > 0 else SimConfig.settle_frames)
      options = {}
      if _BACKEND.value == "cpu":
        options["nthread"] = _NTHREAD.value
      else:
        options["raise_on_overflow"] = False
        if _NACON.value:
          options["naconmax_per_world"] = _NACON.value
        if _NJMAX.value:
          options["njmax"] = _NJMAX.value
        if _GRAPH_MIN.value is not None:
          options["compiler_options"] = {
              "xla_gpu_graph_min_graph_size": _GRAPH_MIN.value}
      t0 = time.perf_counter()
      sim = backends.make_simulator(config, _BACKEND.value, batch_size=worlds, **options)
      x, a = _workload(config, worlds, _STEPS.value, _SEED.value)
      res = sim.simulate(x, a)
      first = time.perf_counter() - t0
      times, overflow, diverged = [], bool(res.overflow.any()), int(res.diverged.sum())
      for _ in range(_REPEATS.value):
        t = time.perf_counter()
        res = sim.simulate(x, a)
        times.append(time.perf_counter() - t)
        overflow |= bool(res.overflow.any())
      wall = float(np.median(times)) if times else first
      steps = int(res.world_steps.sum())
      padded = int(res.world_steps.max()) * worlds
      row = {
          "backend": _BACKEND.value, "grid": grid, "vertices": config.num_vertices,
          "worlds": worlds, "timestep": config.timestep,
          "solver_iterations": config.solver_iterations, "ls_iterations": config.ls_iterations,
          "steps_per_world": int(res.world_steps.max()), "world_steps": steps,
          "wall_s": wall, "world_steps_per_s": steps / wall,
          "vertex_steps_per_s": steps * config.num_vertices / wall,
          "padded_world_steps_per_s": padded / wall,
          "first_call_s": first, "overflow": overflow, "diverged": diverged,
          "naconmax_per_world": getattr(sim, "naconmax_per_world", None),
          "njmax": getattr(sim, "njmax", None), **_peak_memory(),
      }
      rows.append(row)
      print(json.dumps(row), flush=True)
  return rows


def _table(rows: list[dict]) -> str:
  cols = ["backend", "grid", "worlds", "timestep", "steps_per_world", "world_steps_per_s",
          "vertex_steps_per_s", "first_call_s", "overflow", "diverged"]
  lines = [" | ".join(cols), " | ".join("---" for _ in cols)]
  for r in rows:
    lines.append(" | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c])
                            for c in cols))
  return "\n".join(lines)


TASKS = {"sim": sim_task}


def main(argv):
  del argv
  if _TASK.value not in TASKS:
    raise app.UsageError(f"--task must be one of {sorted(TASKS)}, got {_TASK.value!r}")
  rows = TASKS[_TASK.value]()
  print(_table(rows))
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump({"task": _TASK.value, "command": " ".join(sys.argv), "rows": rows}, f, indent=2)


if __name__ == "__main__":
  app.run(main)
