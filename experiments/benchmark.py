r"""Benchmarks: speed measurements of the simulator, training and the planner.

One task per ``--task`` (``TASKS``), each in its module of ``emdjax.bench``; this
launcher defines the flags, checks them and writes the rows.

Simulation throughput (world-steps/s, vertex-steps/s, first-call compile time,
buffer overflows, peak memory), CPU here and MJX warp on the GPU:
  python experiments/benchmark.py --task=sim --backend=cpu --grid=15,21 --worlds=2,8
  python experiments/benchmark.py --task=sim --backend=mjx --grid=21,31,41 \
      --worlds=256,512,1024 --out=sim_bench.json

``--steps=N`` runs a fixed lift-and-drag of exactly N physics steps per world (no
settling); ``--steps=0`` runs random manipulations from the flat state (the dataset's
first-step mix; each world runs its own length, a batch runs to its longest).
Kernel launches per training step and planner iteration, read from the compiled
programs (no timing; ``--target=h100`` compiles for an H100 without one, in the
environment of ``scripts/setup_aot_env.sh``):
  python experiments/benchmark.py --task=kernels --target=local --grid=21

With ``--steps > 0`` there is no settling, so the ``diverged`` column (which includes
"not at rest") counts every world; it is meaningful only with ``--steps=0``.
"""

from __future__ import annotations

import dataclasses
import sys

from absl import app
from absl import flags

# The sim config is plain Python; each task's module is imported when the task runs,
# and only the sim task's imports MuJoCo, so the others run where it is not installed.
from emdjax import _cli
from emdjax.bench import common
from emdjax.eval import tables
from emdjax.sim.config import SimConfig

_TASK = flags.DEFINE_string("task", "sim", "which benchmark to run")
_OUT = flags.DEFINE_string("out", None, "write the results as JSON here (an existing file "
                           "is refused before any work, unless --overwrite)")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "replace an existing --out file")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "simulator backend")
_GRID = flags.DEFINE_list("grid", ["21"], "grid sizes")
_WORLDS = flags.DEFINE_list("worlds", ["2"], "worlds per batch")
_STEPS = flags.DEFINE_integer("steps", 100, "physics steps per world (0: random manipulations)")
_TIMESTEP = flags.DEFINE_float("timestep", SimConfig.timestep, "physics timestep, s")
_REST = flags.DEFINE_float("rest_speed", SimConfig.rest_speed, "sim: the rest check's "
                           "threshold, m/s (rows count the worlds above it as diverged)")
_ITERS = flags.DEFINE_integer("solver_iterations", SimConfig.solver_iterations, "solver iterations")
_LS = flags.DEFINE_integer("ls_iterations", SimConfig.ls_iterations, "line-search iterations")
_REPEATS = flags.DEFINE_integer("repeats", 2, "timed calls after the first")
_NTHREAD = flags.DEFINE_integer("nthread", 0, "cpu threads (0: all)")
_NACON = flags.DEFINE_integer("naconmax_per_world", None, "mjx contacts per world")
_NJMAX = flags.DEFINE_integer("njmax", None, "mjx constraint rows per world")
_GRAPH_MIN = flags.DEFINE_integer("xla_gpu_graph_min_graph_size", None,
                                  "XLA GPU compiler option (the MJX warp benchmark uses 1)")
_SEED = flags.DEFINE_integer("seed", 0, "seed of the random manipulations")
_START_DATA = flags.DEFINE_string(
    "start_data", None, "sim: start the manipulations from stored states of this dataset "
    "(complete or not, e.g. a cut-off generation) instead of the flat cloth; grasp points "
    "at random vertices of each state")
_START_STATE = flags.DEFINE_integer("start_state", 1, "sim, with --start_data: which state "
                                    "of the stored sequences (0 flat, 1-2 folded)")
_SLOTS = flags.DEFINE_integer(
    "slots", None, "sim, mjx: simulator slots (batch_size; refilled as manipulations "
    "finish); default: one per world")
_GRAPH_MODE = flags.DEFINE_list(
    "graph_mode", ["default"], "sim, mjx: CUDA graph modes to time, 'default' (MJX's "
    "choice) or names of emdjax.sim.backends.GRAPH_MODES")
_CONFIG = flags.DEFINE_string("config", "C4", "train/plan: paper configuration")
_WORKDIR = flags.DEFINE_string("workdir", None, "plan: trained run to plan with (default: "
                               "random init)")
_BATCH = flags.DEFINE_integer("batch_size", 16, "train: batch size")
_STEPS_PER_CALL = flags.DEFINE_list("steps_per_call", ["100"], "train: steps per jitted call "
                                    "(PerfConfig.steps_per_call)")
_PLAN_LENGTHS = flags.DEFINE_list("plan_lengths", ["1", "2", "3"], "plan: plan lengths")
_PLAN_BATCH = flags.DEFINE_list("plan_batch", ["64", "256"], "plan: tasks per plan_batch call")
_MODE = flags.DEFINE_enum("mode", None, ["latent", "voxel"], "plan: planner mode "
                          "(default: the configuration's)")
_PLAN_BUDGETS = flags.DEFINE_list("plan_budgets", [], "plan: search budgets "
                                  "INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL] to time "
                                  "(default: the config's, the paper's 10x100, with "
                                  "--plan_patience)")
_PARTS_K = flags.DEFINE_integer("parts_calls", 50, "train_parts: chained calls per timing")
_PATIENCE = flags.DEFINE_integer("plan_patience", None, "plan: stagnation patience (default: "
                                 "the configuration's; = max iterations times a full search)")
_CHECK_EVERY = flags.DEFINE_list("plan_check_every", [], "plan: PerfConfig.check_every "
                                  "values to time (iterations per while-loop trip, i.e. "
                                  "per device->host stop test; default: perf.resolve's)")
_GRAD_MODE = flags.DEFINE_list("grad_mode", ["reverse", "forward"], "plan: action-gradient "
                                "modes to time (PerfConfig.grad_mode)")
_SEEDS = flags.DEFINE_list("seeds", ["1"], "train: seeds trained side by side on the "
                            "first device (emdjax.train.multi; 1 = trainer.train's step)")
_SAMPLE_AHEAD = flags.DEFINE_list("sample_ahead", ["0"], "train/train_parts: PerfConfig."
                                   "sample_ahead values of the whole-step rows (0: each "
                                   "step samples its own batch)")
_FLAT_PARAMS = flags.DEFINE_list("flat_params", ["auto"], "train/kernels: PerfConfig."
                                 "flat_params values of the rows (1: the steps carry the "
                                 "parameters as one flat vector; 0: as the tree; auto: "
                                 "by the platform, the target's for kernels)")
_FOLD_BIASES = flags.DEFINE_list("fold_biases", ["1"], "train/kernels: PerfConfig."
                                  "fold_biases values of the rows (1, the default: M's "
                                  "biases are rows of its stacked kernels; acts only "
                                  "with flat_params)")
_CANDIDATE_SEARCH = flags.DEFINE_list("candidate_search", ["auto"], "train: PerfConfig."
                                      "candidate_search values of the rows (how the "
                                      "failure rows' off-cloth points are found: loop, "
                                      "all, auto: perf.resolve's)")
_COMPUTE_DTYPE = flags.DEFINE_list("compute_dtype", ["float32"], "train/train_parts/plan: "
                                   "ModelConfig.compute_dtype values to time")
_FEATURES = flags.DEFINE_list("features", None, "train/train_parts/plan/kernels: encoder "
                              "feature maps replacing the configuration's (a small model, "
                              "e.g. 2,2,2,2,2,4; rows name it)")
_M_LAYERS = flags.DEFINE_integer("m_layers", None, "train/train_parts/plan/kernels: layers "
                                 "of M replacing the configuration's (rows name it)")
_PREPARE = flags.DEFINE_list("prepare", ["1"], "plan/kernels: 1 = the planner stacks M's "
                             "kernels once before its loop (emd.prepare, the default), "
                             "0 = in every iteration")
_TARGET = flags.DEFINE_enum("target", "local", ["local", "h100"], "kernels: compile for "
                            "this machine's backend, or deviceless for an H100 (needs "
                            "scripts/setup_aot_env.sh's environment)")


def _experiment():
  """The --config experiment with --features and --m_layers applied; its name says so."""
  from emdjax import configs  # pylint: disable=g-import-not-at-top
  e = configs.experiment(_CONFIG.value)
  sizes = {}
  if _FEATURES.value:
    sizes["features"] = _cli.int_list(_FEATURES.value, "features")
  if _M_LAYERS.value is not None:
    sizes["m_layers"] = _M_LAYERS.value
  if not sizes:
    return e
  name = e.name + "".join(f" {k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"
                          for k, v in sizes.items())
  return dataclasses.replace(e, name=name, model=dataclasses.replace(e.model, **sizes))


def _step_settings():
  """The training-step flags (train, train_parts, kernels)."""
  from emdjax.bench import train  # pylint: disable=g-import-not-at-top
  return train.StepSettings(
      steps_per_call=_STEPS_PER_CALL.value,
      compute_dtype=_COMPUTE_DTYPE.value, sample_ahead=_SAMPLE_AHEAD.value,
      candidate_search=_CANDIDATE_SEARCH.value, flat_params=_FLAT_PARAMS.value,
      fold_biases=_FOLD_BIASES.value, seeds=_SEEDS.value)


def _plan_sweep():
  """The planner flags swept (plan, kernels)."""
  from emdjax.bench import plan  # pylint: disable=g-import-not-at-top
  return plan.PlanSweep(
      lengths=_PLAN_LENGTHS.value, budgets=_PLAN_BUDGETS.value,
      check_every=_CHECK_EVERY.value, grad_modes=_GRAD_MODE.value,
      compute_dtypes=_COMPUTE_DTYPE.value, prepare=_PREPARE.value)


def sim_task() -> list[dict]:
  """World-steps/s per grid and batch size (``emdjax.bench.sim``)."""
  from emdjax.bench import sim  # pylint: disable=g-import-not-at-top
  return sim.sim_task(
      backend=_BACKEND.value, grids=_GRID.value, worlds=_WORLDS.value, steps=_STEPS.value,
      timestep=_TIMESTEP.value, rest_speed=_REST.value, solver_iterations=_ITERS.value,
      ls_iterations=_LS.value, repeats=_REPEATS.value, nthread=_NTHREAD.value,
      naconmax_per_world=_NACON.value, njmax=_NJMAX.value,
      graph_min_graph_size=_GRAPH_MIN.value, seed=_SEED.value,
      start_data=_START_DATA.value, start_state=_START_STATE.value, slots=_SLOTS.value,
      graph_modes=_GRAPH_MODE.value)


def train_task() -> list[dict]:
  """Train steps/s and batch-sampling time (``emdjax.bench.train``)."""
  from emdjax.bench import train  # pylint: disable=g-import-not-at-top
  return train.train_task(_experiment(), grids=_GRID.value, batch_size=_BATCH.value,
                          seed=_SEED.value, repeats=_REPEATS.value, steps=_step_settings())


def train_parts_task() -> list[dict]:
  """Where a training step's time goes (``emdjax.bench.train``)."""
  from emdjax.bench import train  # pylint: disable=g-import-not-at-top
  return train.train_parts_task(_experiment(), grid=int(_GRID.value[0]),
                                batch_size=_BATCH.value, seed=_SEED.value,
                                repeats=_REPEATS.value, calls=_PARTS_K.value,
                                steps=_step_settings())


def plan_task() -> list[dict]:
  """Plan latency and plan_batch throughput (``emdjax.bench.plan``)."""
  from emdjax.bench import plan  # pylint: disable=g-import-not-at-top
  return plan.plan_task(_experiment(), workdir=_WORKDIR.value, mode=_MODE.value,
                        patience=_PATIENCE.value, seed=_SEED.value, repeats=_REPEATS.value,
                        batch_sizes=_PLAN_BATCH.value, sweep=_plan_sweep())


def kernels_task() -> list[dict]:
  """Kernel launches per training step and planner iteration (``emdjax.bench.kernels``)."""
  from emdjax.bench import kernels  # pylint: disable=g-import-not-at-top
  return kernels.kernels_task(_experiment(), target=_TARGET.value, grids=_GRID.value,
                              batch_size=_BATCH.value, mode=_MODE.value,
                              steps=_step_settings(), sweep=_plan_sweep())


TASKS = {"sim": sim_task, "train": train_task, "train_parts": train_parts_task,
         "plan": plan_task, "kernels": kernels_task}


def _checks():
  if _TASK.value not in TASKS:
    _cli.refuse(f"--task must be one of {sorted(TASKS)}, got {_TASK.value!r}")
  if _OUT.value:
    _cli.new_outputs([_OUT.value], _OVERWRITE.value)
  if _TASK.value != "sim":
    _experiment()  # a bad size fails here
  if _TASK.value == "plan" and _WORKDIR.value:
    _cli.trained_run(_WORKDIR.value)
  if _TASK.value == "sim" and _START_DATA.value:
    _cli.dataset(_START_DATA.value, complete=False)


def main(argv):
  del argv
  try:
    rows = TASKS[_TASK.value]()
  except (ValueError, FileNotFoundError) as err:  # named by the error
    raise app.UsageError(str(err)) from err
  print(common.table(rows))
  if _OUT.value:
    tables.write_json(_OUT.value, {"task": _TASK.value, "command": " ".join(sys.argv),
                                   "rows": rows}, overwrite=_OVERWRITE.value)


if __name__ == "__main__":
  _cli.run(main, _checks)
