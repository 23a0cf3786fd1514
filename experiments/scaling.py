r"""Weak-scaling throughput of the three multi-device paths.

For each device count D of ``--counts``, runs D times the one-device work on the
first D local devices and reports the throughput and the weak-scaling efficiency
``rate(D) / (D * rate(1))`` (relative to the first count when it is not 1):

  plan:  ``emdjax.plan.sharded.plan_batch`` of D * --tasks tasks        -> tasks/s
  train: ``emdjax.train.multi.make_multi_train_steps`` of D * --seeds seeds
         (--train_steps steps per call)                                  -> seed-steps/s
  sim:   ``emdjax.sim.sharded.make_simulator(...).simulate`` of D * --worlds worlds
                                                                         -> world-steps/s

Each rate is the best of ``--repeats`` timed calls after one untimed (compiling)
call. The planner runs without early stopping (patience = --plan_iterations) so
every call does the same work.

GPU (the 1, 2, 4, 8 GPU table; goal: efficiency >= 0.8):
  python experiments/scaling.py --counts=1,2,4,8 --features=c4 --tasks=64 --seeds=2 \
      --batch=64 --worlds=512 --sim_backend=mjx --grid=21 --out=scaling_gpu.json

CPU plumbing check (fake devices; not a speed claim on a small machine):
  python experiments/scaling.py --fake_cpu_devices=4 --counts=1,2,4

``--fake_cpu_devices=N`` sets ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
and the CPU platform before JAX starts a backend: nothing here touches a device
before ``main``, after the flags are parsed.
"""

import dataclasses
import json
import os
import sys
import time
from typing import Callable

from absl import app
from absl import flags
import numpy as np

from emdjax import _cli

PATHS = ("plan", "train", "sim")

_COUNTS = flags.DEFINE_list("counts", ["1", "2", "4"], "device counts D to run")
_WHAT = flags.DEFINE_list("what", list(PATHS), f"paths to measure, of {', '.join(PATHS)}")
_FAKE = flags.DEFINE_integer("fake_cpu_devices", 0, "if > 0: run on this many fake CPU "
                             "devices (XLA_FLAGS, set before JAX is imported)")
_OUT = flags.DEFINE_string("out", None, "write the results as JSON here (an existing file "
                           "is refused before any work, unless --overwrite)")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "replace an existing --out file")
_FEATURES = flags.DEFINE_list("features", ["2", "2", "4", "4", "4", "8"],
                              "encoder feature maps, or c4 for the paper's C4 model "
                              "(its voxel shape too)")
_VOXELS = flags.DEFINE_list("voxels", ["8", "8", "4"], "voxel shape X,Y,Z (not with c4)")
_M_LAYERS = flags.DEFINE_integer("m_layers", 2, "manipulator layers (not with c4)")
_TASKS = flags.DEFINE_integer("tasks", 8, "plan: planning tasks per device")
_PLAN_N = flags.DEFINE_integer("plan_n", 2, "plan: plan length")
_PLAN_INSTANCES = flags.DEFINE_integer("plan_instances", 10, "plan: planner instances")
_PLAN_ITERS = flags.DEFINE_integer("plan_iterations", 100, "plan: planner iterations "
                                   "(all of them: no early stop)")
_SEEDS = flags.DEFINE_integer("seeds", 2, "train: training seeds per device")
_TRAIN_STEPS = flags.DEFINE_integer("train_steps", 20, "train: steps per jitted call")
_BATCH = flags.DEFINE_integer("batch", 16, "train: batch size")
_WORLDS = flags.DEFINE_integer("worlds", 4, "sim: simulated worlds per device")
_SIM_BACKEND = flags.DEFINE_enum("sim_backend", "cpu", ["cpu", "mjx"], "sim: backend "
                                 "(cpu: D C MuJoCo simulators sharing the CPU threads)")
_GRID = flags.DEFINE_integer("grid", 5, "sim: cloth grid size")
_REPEATS = flags.DEFINE_integer("repeats", 3, "timed calls after the first (best counts)")


def _positive(flag, value: int) -> int:
  if value < 1:
    raise app.UsageError(f"--{flag.name} must be >= 1, got {value}")
  return value


def _int_list(flag, minimum: int = 1) -> list[int]:
  """The integers of a list flag, each at least ``minimum``.

  Raises:
    app.UsageError: an empty list, a non-integer or a value below ``minimum``.
  """
  if not flag.value:
    raise app.UsageError(f"--{flag.name} must list at least one integer")
  out = []
  for item in flag.value:
    try:
      value = int(item)
    except ValueError:
      raise app.UsageError(f"--{flag.name} must be comma-separated integers, got "
                           f"{item!r} in {','.join(flag.value)!r}") from None
    if value < minimum:
      raise app.UsageError(f"--{flag.name} values must be >= {minimum}, got {value}")
    out.append(value)
  return out


def _setup_jax(fake: int):
  """Sets the fake CPU device count (if any) and imports JAX.

  Returns:
    The ``jax`` module.

  Raises:
    app.UsageError: JAX's backend was started before the flag could take effect.
  """
  if fake:
    flag = f"--xla_force_host_platform_device_count={fake}"
    kept = [f for f in os.environ.get("XLA_FLAGS", "").split()
            if not f.startswith("--xla_force_host_platform_device_count")]
    os.environ["XLA_FLAGS"] = " ".join(kept + [flag])
  import jax  # pylint: disable=g-import-not-at-top
  if fake:
    jax.config.update("jax_platforms", "cpu")
  if fake and len(jax.local_devices()) != fake:
    raise app.UsageError(f"--fake_cpu_devices={fake} did not take effect (JAX has "
                         f"{len(jax.local_devices())} devices: was its backend started "
                         f"before main?)")
  return jax


def _model_config():
  """The model configuration and voxel shape of the flags."""
  from emdjax.model.config import ModelConfig  # pylint: disable=g-import-not-at-top
  if [f.lower() for f in _FEATURES.value] == ["c4"]:
    mc = ModelConfig()
    return mc, tuple(mc.voxel_shape)
  features = tuple(_int_list(_FEATURES))
  voxels = tuple(_int_list(_VOXELS))
  if len(voxels) != 3:
    raise app.UsageError(f"--voxels must be three integers X,Y,Z, got {_VOXELS.value}")
  try:
    mc = ModelConfig(features=features, voxel_shape=voxels,
                     m_layers=_positive(_M_LAYERS, _M_LAYERS.value))
  except ValueError as e:
    raise app.UsageError(f"--features/--voxels/--m_layers: {e}") from None
  return mc, voxels


def _best_time(fn: Callable[[], None], repeats: int) -> tuple[float, float]:
  """(first call seconds, best of ``repeats`` later calls' seconds)."""
  t = time.perf_counter()
  fn()  # compile and warm up
  first = time.perf_counter() - t
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t)
  return first, min(times)


def _plan_rate(jax, mc, voxels, d: int) -> dict:
  """plan_batch of ``d * --tasks`` random tasks on the first ``d`` devices."""
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.plan import sharded  # pylint: disable=g-import-not-at-top
  from emdjax.plan.config import PlanConfig  # pylint: disable=g-import-not-at-top
  devices = jax.local_devices()[:d]
  model = emd.make_model(mc)
  params = emd.init(jax.random.key(0), mc)
  b = d * _TASKS.value
  gen = np.random.default_rng(0)
  starts = (gen.random((b,) + voxels) < 0.2).astype(np.float32)
  goals = (gen.random((b,) + voxels) < 0.2).astype(np.float32)
  keys = jax.random.split(jax.random.key(1), b)
  # No early stop: every call does the same work.
  cfg = PlanConfig(num_instances=_PLAN_INSTANCES.value, max_iterations=_PLAN_ITERS.value,
                   patience=_PLAN_ITERS.value)

  def run():
    jax.block_until_ready(sharded.plan_batch(model, params, starts, goals, _PLAN_N.value,
                                             keys, cfg, devices=devices))

  first, best = _best_time(run, _REPEATS.value)
  return {"rate": b / best, "unit": "tasks/s", "work": b, "first_call_s": first,
          "wall_s": best, "device": devices[0].device_kind}


def _train_rate(jax, mc, voxels, d: int) -> dict:
  """``--train_steps`` steps of ``d * --seeds`` seeds on the first ``d`` devices, each
  batch of a shifted square sheet (synthetic: timing only)."""
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from emdjax import configs, parallel, rng  # pylint: disable=g-import-not-at-top
  from emdjax.train import multi, trainer  # pylint: disable=g-import-not-at-top
  from emdjax.data.augment import Batch  # pylint: disable=g-import-not-at-top
  devices = jax.local_devices()[:d]
  mesh = parallel.make_mesh(devices)
  tc = dataclasses.replace(configs.experiment("C4").train, learning_rate=1e-3)
  sheet = jnp.zeros(voxels).at[:3, :3, 0].set(1.0)
  batch = _BATCH.value

  def sample(sheet, key):
    k_pos, k_move = jax.random.split(key)
    pos = jax.random.randint(k_pos, (batch, 2), 0, voxels[0])
    move = jax.random.randint(k_move, (batch, 2), -1, 2)
    roll = lambda s, m: jnp.roll(s, (m[0], m[1]), axis=(0, 1))
    before = jax.vmap(roll, in_axes=(None, 0))(sheet, pos)
    after = jax.vmap(roll)(before, move)
    grasp = pos / voxels[0]
    act = jnp.concatenate([grasp, grasp, move.astype(jnp.float32)], 1)
    return Batch(before, act, after)

  seeds = list(range(d * _SEEDS.value))
  states = jax.tree.map(
      lambda *x: np.stack(jax.device_get(x)),
      *[trainer.init_state(mc, dataclasses.replace(tc, seed=s)) for s in seeds])
  keys = jnp.stack([rng.stream(s, "augment") for s in seeds])
  states, keys = parallel.shard_leading((states, keys), mesh)
  data = jax.device_put(sheet, parallel.replicated(mesh))
  steps = multi.make_multi_train_steps(mc, tc, sample, _TRAIN_STEPS.value, mesh)
  holder = [states]

  def run():
    holder[0], losses = steps(holder[0], keys, data)  # states are donated
    jax.block_until_ready(losses)

  first, best = _best_time(run, _REPEATS.value)
  work = len(seeds) * _TRAIN_STEPS.value
  return {"rate": work / best, "unit": "seed-steps/s", "work": work, "first_call_s": first,
          "wall_s": best, "device": devices[0].device_kind}


def _sim_rate(jax, mc, voxels, d: int) -> dict:
  """One lift-and-drag of ``d * --worlds`` flat cloths split over ``d`` simulators."""
  del mc, voxels
  from emdjax.sim import cloth, sharded  # pylint: disable=g-import-not-at-top
  from emdjax.sim.config import SimConfig  # pylint: disable=g-import-not-at-top
  cfg = SimConfig(grid=_GRID.value, settle_frames=4)
  b = d * _WORLDS.value
  if _SIM_BACKEND.value == "cpu":
    # One device: exactly one C MuJoCo simulator (no split).
    sim = sharded.make_simulator(cfg, "cpu", devices=d if d > 1 else None)
    device = f"C MuJoCo ({os.cpu_count()} CPUs)"
  else:
    devices = jax.local_devices()[:d]
    sim = sharded.make_simulator(cfg, "mjx", batch_size=b, devices=devices)
    device = devices[0].device_kind
  flat = cloth.flat_vertices(cfg)
  gen = np.random.default_rng(0)
  grasp = flat[gen.integers(0, cfg.num_vertices, b), :2]
  actions = np.concatenate([grasp, grasp, np.tile([[0.3, 0.0]], (b, 1))], axis=1)
  vertices = np.broadcast_to(flat, (b,) + flat.shape).copy()
  steps = [0]

  def run():
    steps[0] = int(sim.simulate(vertices, actions).world_steps.sum())

  first, best = _best_time(run, _REPEATS.value)
  return {"rate": steps[0] / best, "unit": "world-steps/s", "work": steps[0],
          "first_call_s": first, "wall_s": best, "device": device}


RATES = {"plan": _plan_rate, "train": _train_rate, "sim": _sim_rate}


def _table(rows: list[dict]) -> str:
  cols = ["path", "devices", "rate", "unit", "efficiency", "device", "first_call_s"]
  lines = [" | ".join(cols), " | ".join("---" for _ in cols)]
  for r in rows:
    lines.append(" | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c])
                            for c in cols))
  return "\n".join(lines)


def _checks():
  if _FAKE.value < 0:
    raise app.UsageError(f"--fake_cpu_devices must be >= 0, got {_FAKE.value}")
  _int_list(_COUNTS)
  what = [w.strip() for w in _WHAT.value]
  bad = [w for w in what if w not in RATES]
  if not what or bad:
    raise app.UsageError(f"--what must list paths of {', '.join(PATHS)}, got "
                         f"{','.join(_WHAT.value)!r}")
  for flag in (_TASKS, _PLAN_N, _PLAN_INSTANCES, _PLAN_ITERS, _SEEDS, _TRAIN_STEPS, _BATCH,
               _WORLDS, _GRID, _REPEATS):
    _positive(flag, flag.value)
  _model_config()
  if _OUT.value:
    _cli.new_outputs([_OUT.value], _OVERWRITE.value)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
  counts = _int_list(_COUNTS)
  what = [w.strip() for w in _WHAT.value]
  jax = _setup_jax(_FAKE.value)
  available = len(jax.local_devices())
  # The cpu sim backend's "devices" are C MuJoCo simulators, not JAX devices.
  needs_jax = [w for w in what if w != "sim" or _SIM_BACKEND.value == "mjx"]
  if needs_jax and max(counts) > available:
    raise app.UsageError(f"--counts asks for {max(counts)} devices but only {available} "
                         f"are available ({jax.local_devices()[0].platform}; "
                         f"--fake_cpu_devices=N fakes N CPU devices)")
  mc, voxels = _model_config()
  print(f"devices: {jax.local_devices()}  ({jax.local_devices()[0].device_kind})",
        flush=True)
  rows = []
  for path in what:
    base = None
    for d in counts:
      out = RATES[path](jax, mc, voxels, d)
      rate, unit = out.pop("rate"), out.pop("unit")
      base = base or (rate, d)  # efficiency relative to the first count
      row = {"path": path, "devices": d, "rate": rate, "unit": unit,
             "efficiency": rate * base[1] / (d * base[0]), **out}
      rows.append(row)
      print(json.dumps(row), flush=True)
  print(_table(rows))
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump({"command": " ".join(sys.argv), "counts": counts,
                 "devices": [str(x) for x in jax.local_devices()], "rows": rows}, f,
                indent=2)


if __name__ == "__main__":
  _cli.run(main, _checks)
