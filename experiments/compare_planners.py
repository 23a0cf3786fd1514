r"""Planning quality vs time: iRprop- (the paper), CEM and random shooting, closed loop.

  python experiments/compare_planners.py --data=data/default --runs=runs/C4 \
      --splits=test --per_kind=100 --backend=mjx --batch_size=100 \
      --out=experiments/results

On the Table 4 tasks (``emdjax.data.tasks.planning_tasks``, the same tasks and
planning keys as ``evaluate_planning.py``), every planner plans each task closed
loop (Algorithm 2, all tasks of a kind side by side) through the same trained
model and the same planning loss (the run's ``plan.mode``, or ``--mode``), and the
plans are executed in the dataset's simulator. Scored by the binary error of the
achieved state vs the goal (non-occluded voxels). Time per plan is the wall time of
each round's batched plan after compiling (a first untimed call per plan length),
device-synchronised, divided by the tasks in the batch.

Budget: iRprop- runs ``plan.num_instances`` (10) instances x up to
``plan.max_iterations`` (100) iterations of forward + backward; CEM and random
shooting evaluate ``--population`` x ``--iterations`` plans forward only (default
200 x 10 = 2000, the FLOPs of 1000 forward + input-gradient backward passes). The
table states the evaluations actually spent per plan.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time

from absl import flags, logging
import jax
import jax.numpy as jnp
import numpy as np

from emdjax import _cli
from emdjax import rng
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import metrics, planning, reports, runs, tables
from emdjax.model import emd
from emdjax.plan import execute, planner, sampling

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUNS = flags.DEFINE_list("runs", [], "Training workdirs (trained EM*D nets).")
_PLANNERS = flags.DEFINE_list("planners", ["irprop", "cem", "random"],
                              "Planners: irprop, cem, random.")
_MODE = flags.DEFINE_enum("mode", "run", ["run", "latent", "voxel"],
                          "Planning loss: the run's plan.mode, or latent / voxel.")
_SPLITS = flags.DEFINE_list("splits", ["test"], "Splits to take tasks from.")
_PER_KIND = flags.DEFINE_integer("per_kind", 100, "Tasks per subsequence type.")
_KINDS = flags.DEFINE_list("kinds", [f"{n}-{i}" for n, i in tasks_lib.KINDS],
                           "Subsequence types n-i (default: Table 4's six).")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "Simulator backend.")
_BATCH = flags.DEFINE_integer("batch_size", None, "Simulator worlds per call (mjx).")
_POPULATION = flags.DEFINE_integer("population", 200, "CEM / random: plans per round.")
_ITERATIONS = flags.DEFINE_integer("iterations", 10, "CEM / random: rounds.")
_ELITES = flags.DEFINE_integer("num_elites", 20, "CEM: elites per round.")
_CHUNK = flags.DEFINE_integer("eval_chunk", 0, "CEM / random: plans per vectorized "
                              "evaluation chunk (0: a whole round; lower it for voxel mode "
                              "if memory runs out).")
_NOTHING = flags.DEFINE_bool("do_nothing", True, "Add the do-nothing baseline row.")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory.")
_STEM = flags.DEFINE_string("stem", "compare_planners", "File name stem.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of task selection and planning.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")
_GRASP = flags.DEFINE_float(
    "grasp_on_cloth", 0.0, "Weight of the grasp-on-cloth cost added to every planner's "
    "loss (as evaluate_planning.py's flag; 0: the paper's loss). Rows get ' +grasp'.")
_GRASP_R = flags.DEFINE_float(
    "grasp_radius", None, "Radius of the grasp-on-cloth cost, metres from an occupied "
    "column's centre (default: half a voxel). Rows get ' +grasp r=<cm>cm'.")

HEADER = ["split", "planner", "kind", "mean", "std", "median", "ms per plan (per task)",
          "s per batched round", "evaluations per plan", "tasks"]
LABELS = {"irprop": "iRprop-", "cem": "CEM", "random": "random shooting"}


def _planner_fn(name: str, model, params, plan_config, costs=None):
  """``(starts, goals, m, keys) -> PlanResult`` and a function of it giving evaluations."""
  if name == "irprop":
    def fn(starts, goals, m, keys):
      return planner.plan_batch(model, params, starts, goals, m, keys, plan_config,
                                costs=costs)
    per = plan_config.num_instances
    return fn, lambda its: f"{float(np.mean(its)) * per:.0f} fwd+bwd"
  if name in ("cem", "random"):
    config = sampling.from_plan_config(
        plan_config, name, population=_POPULATION.value, iterations=_ITERATIONS.value,
        num_elites=min(_ELITES.value, _POPULATION.value), eval_chunk=_CHUNK.value)

    def fn(starts, goals, m, keys):
      return sampling.sample_plan_batch(model, params, starts, goals, m, keys, config,
                                        costs=costs)
    return fn, lambda its: f"{config.evaluations} fwd"
  raise ValueError(f"--planners: unknown planner {name!r}; known: irprop, cem, random")


def _row_name(run_label: str, planner_name: str, mode: str, grasp: float = 0.0,
              grasp_radius: float | None = None) -> str:
  return (f"{run_label} {LABELS[planner_name]}" + ("*" if mode == "voxel" else "") +
          reports.grasp_suffix(grasp, grasp_radius))


def _summary_cells(errors, seconds_per_task, round_seconds, evals, k):
  s = metrics.summarize(errors)
  return [f"{s['mean']:.4f}", f"{s['std']:.4f}", f"{s['median']:.4f}",
          f"{1e3 * seconds_per_task:.2f}", f"{round_seconds:.4f}", evals, k]


def _checks():
  _cli.new_tables(_OUT.value, [_STEM.value], _OVERWRITE.value)
  _cli.check(reports.check_grasp_weight, _GRASP.value, _GRASP_R.value)
  _cli.check(tasks_lib.parse_kinds, _KINDS.value)
  _cli.each_of("planners", _PLANNERS.value, ("irprop", "cem", "random"))
  _cli.at_least(1, per_kind=_PER_KIND.value, batch_size=_BATCH.value,
                population=_POPULATION.value, iterations=_ITERATIONS.value,
                num_elites=_ELITES.value)
  _cli.at_least(0, eval_chunk=_CHUNK.value)
  _cli.dataset(_DATA.value, splits=_SPLITS.value)
  for run in _RUNS.value:
    _cli.trained_run(run)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  kinds = tasks_lib.parse_kinds(_KINDS.value)
  batch_step = reports.make_batch_step(_DATA.value, _BACKEND.value, _BATCH.value)
  loaded = [runs.load_run(w) for w in _RUNS.value]
  labels = [exp.name for exp, _, _ in loaded]
  if len(set(labels)) != len(labels):
    labels = [f"{exp.name}/s{exp.train.seed}" for exp, _, _ in loaded]
  for label, (exp, _, _) in zip(labels, loaded):
    reports.check_grasp_period(batch_step, exp, label)
  results, rows = {}, []
  for split in _SPLITS.value:
    # All six kinds are drawn (as evaluate_planning does), so a kind's tasks do not
    # depend on --kinds; only the selected ones are planned.
    all_tasks = tasks_lib.planning_tasks(dataset.load(_DATA.value, split),
                                         per_kind=_PER_KIND.value,
                                         key=rng.step_key(rng.stream(_SEED.value, "eval"), 0))
    all_tasks = {k: v for k, v in all_tasks.items() if k in kinds}
    per_row: dict = {}
    for label, (exp, params, _) in zip(labels, loaded):
      model = emd.make_model(exp.model)
      mode = exp.plan.mode if _MODE.value == "run" else _MODE.value
      plan_config = dataclasses.replace(exp.plan, mode=mode)
      observe = functools.partial(planning.observe_batch, voxel_config=exp.voxel)
      score_config = dataclasses.replace(exp.voxel, occlusion=False)
      costs = reports.planning_costs(mode, exp.voxel, _GRASP.value, _GRASP_R.value)
      for name in _PLANNERS.value:
        fn, evals_of = _planner_fn(name, model, params, plan_config, costs)
        row = _row_name(label, name, mode, _GRASP.value, _GRASP_R.value)
        warm: set = set()
        for (n, i), tasks in all_tasks.items():
          t0 = time.perf_counter()
          goals_in = observe(jnp.asarray(tasks.goal_vertices))
          ex = execute.closed_loop_batch(
              fn, np.asarray(tasks.start_vertices), goals_in, n,
              rng.step_key(rng.stream(_SEED.value, "plan"), 10 * n + i), batch_step,
              observe, warm=warm)
          achieved = planning.observe_batch(jnp.asarray(ex.vertices), score_config)
          goals = planning.observe_batch(jnp.asarray(tasks.goal_vertices), score_config)
          errors = np.asarray(jax.vmap(metrics.binary_error)(achieved, goals), np.float64)
          k = len(errors)
          entry = per_row.setdefault(row, {"errors": [], "seconds": 0.0, "plans": 0,
                                           "rounds": [], "iterations": [],
                                           "evals_of": evals_of})
          entry["errors"].append(errors)
          entry["seconds"] += float(ex.plan_seconds.sum())
          entry["plans"] += k * n
          entry["rounds"] += list(ex.plan_seconds)
          entry["iterations"].append(ex.iterations.reshape(-1))
          kind = f"{n}-{i}"
          cells = _summary_cells(errors, ex.plan_seconds.sum() / (k * n),
                                 float(ex.plan_seconds.mean()), evals_of(ex.iterations), k)
          rows.append([split, row, kind, *cells])
          results.setdefault(split, {}).setdefault(row, {})[kind] = {
              **metrics.summarize(errors), "errors": errors.tolist(),
              "plan_seconds_per_task": ex.plan_seconds.sum() / (k * n),
              "round_seconds": ex.plan_seconds.tolist(),
              "mean_iterations": float(np.mean(ex.iterations))}
          print(f"[{split} {kind}] {row}: error {np.mean(errors):.4f}, "
                f"{1e3 * ex.plan_seconds.sum() / (k * n):.2f} ms/plan, "
                f"{time.perf_counter() - t0:.1f}s", flush=True)
    for row, e in per_row.items():
      errors = np.concatenate(e["errors"])
      its = np.concatenate(e["iterations"])
      rows.append([split, row, "all", *_summary_cells(
          errors, e["seconds"] / max(e["plans"], 1), float(np.mean(e["rounds"])),
          e["evals_of"](its), len(errors))])
      results[split][row]["all"] = {**metrics.summarize(errors), "errors": errors.tolist(),
                                    "plan_seconds_per_task": e["seconds"] / max(e["plans"], 1)}
    if _NOTHING.value and loaded:
      voxel_config = loaded[0][0].voxel
      errs = []
      for (n, i), tasks in all_tasks.items():
        r = planning.do_nothing(tasks, voxel_config)
        errs.append(r.errors)
        s = metrics.summarize(r.errors)
        rows.append([split, "do nothing", f"{n}-{i}", f"{s['mean']:.4f}", f"{s['std']:.4f}",
                     f"{s['median']:.4f}", "-", "-", "-", len(r.errors)])
        results[split].setdefault("do nothing", {})[f"{n}-{i}"] = {
            **s, "errors": np.asarray(r.errors, np.float64).tolist()}
      s = metrics.summarize(np.concatenate(errs))
      results[split]["do nothing"]["all"] = {
          **s, "errors": np.concatenate(errs).astype(np.float64).tolist()}
      rows.append([split, "do nothing", "all", f"{s['mean']:.4f}", f"{s['std']:.4f}",
                   f"{s['median']:.4f}", "-", "-", "-", int(s["n"])])
  prov = tables.provenance([_SEED.value], extra={
      "dataset": os.path.abspath(_DATA.value), "simulator": _BACKEND.value,
      "runs": ", ".join(os.path.abspath(w) for w in _RUNS.value),
      "sampling": f"population {_POPULATION.value} x iterations {_ITERATIONS.value}, "
                  f"elites {_ELITES.value}"})
  notes = ["Binary error of the executed closed-loop plan vs the goal (mean, std, median "
           "over tasks). Rows with * plan with the voxel loss (Figure 4A).",
           "Time: wall time of each round's batched plan (all tasks of a kind side by "
           "side) after compiling, device-synchronised; 'ms per plan' divides by the "
           "tasks and rounds.",
           "Evaluations per plan: iRprop- counts instances x iterations actually run "
           "(each a forward and a backward pass, early stopping included); CEM and "
           "random shooting evaluate population x rounds plans forward only."]
  paths = tables.write_with_json(_OUT.value, _STEM.value, "Planners compared: closed-loop "
                                 "binary error vs plan time", HEADER, rows, prov, results,
                                 notes=notes, overwrite=_OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
