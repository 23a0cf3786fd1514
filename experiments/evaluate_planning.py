r"""Tables 4 and 6: closed-loop planning executed in the simulator, with baselines.

  python experiments/evaluate_planning.py --data=data/default --runs=runs/C4 \
      --planners=latent --splits=test,train --per_kind=100 --backend=mjx \
      --out=experiments/results

For each run and planner ("latent" = Figure 4B, "voxel" = the paper's * rows), each
subsequence type 1-0 ... 3-0, ``per_kind`` non-overlapping tasks are planned closed
loop (Algorithm 2) and executed in the simulator; the score is the binary error
between the goal and the achieved state (non-occluded voxels). Baselines on the same
tasks: do nothing, a random plan, and the dataset's own actions re-executed.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
from absl import app, flags, logging

from emdjax import configs, rng
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import figures, paper, planning, runs, tables
from emdjax.model import emd

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUNS = flags.DEFINE_list("runs", [], "Training workdirs to evaluate.")
_PLANNERS = flags.DEFINE_list("planners", ["latent"], "Planner modes: latent, voxel.")
_SPLITS = flags.DEFINE_list("splits", ["test"], "Splits to take tasks from.")
_PER_KIND = flags.DEFINE_integer("per_kind", 100, "Tasks per subsequence type.")
_BASELINES = flags.DEFINE_list("baselines", ["nothing", "random", "truth"],
                               "Baselines: nothing, random, truth.")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "Simulator backend.")
_BATCH = flags.DEFINE_integer("batch_size", None, "Simulator worlds per call (mjx).")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory.")
_STEM = flags.DEFINE_string("stem", "table4", "File name stem of the table.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of task selection and planning.")
_FIGURES = flags.DEFINE_integer("figures", 4, "Plan-row figures per run (0: none).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")


def _sim_config(meta: dict) -> configs.SimConfig:
  d = meta["sim_config"]
  return configs.SimConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def make_batch_step(data: str, backend: str, batch_size: int | None):
  """The dataset's own simulator, batched, returning states in the network's frame."""
  from emdjax.sim import backends  # the learning side never needs MuJoCo otherwise
  sim = backends.make_simulator(_sim_config(dataset.load_meta(data)), backend,
                                batch_size=batch_size)
  return backends.make_batch_step_fn(sim)


def run_all(data, workdirs, planners, splits, per_kind, baselines, backend, batch_size, seed,
            figure_dir=None, num_figures=0):
  """``{split: {row name: {kind: summary}}}`` over runs x planners and baselines."""
  batch_step = make_batch_step(data, backend, batch_size)
  loaded = [runs.load_run(w) for w in workdirs]
  voxel_config = loaded[0][0].voxel if loaded else configs.VoxelConfig()
  results: dict = {}
  timing: dict = {}
  for split in splits:
    all_tasks = tasks_lib.planning_tasks(dataset.load(data, split), per_kind=per_kind,
                                         key=rng.step_key(rng.stream(seed, "eval"), 0))
    res = results.setdefault(split, {})
    for (n, i), tasks in all_tasks.items():
      kind = f"{n}-{i}"
      k = int(tasks.actions.shape[0])
      t0 = time.perf_counter()
      if "nothing" in baselines:
        res.setdefault("do nothing", {})[kind] = planning.summarize(
            planning.do_nothing(tasks, voxel_config))
      if "random" in baselines:
        acts = planning.random_actions(rng.step_key(rng.stream(seed, "plan"), 1000 + n * 10 + i),
                                       k, n, configs.PlanConfig())
        res.setdefault("random plan", {})[kind] = planning.summarize(
            planning.execute_actions(tasks, acts, batch_step, voxel_config))
      if "truth" in baselines:
        res.setdefault("dataset actions", {})[kind] = planning.summarize(
            planning.execute_actions(tasks, np.asarray(tasks.actions), batch_step, voxel_config))
      for exp, params, _ in loaded:
        model = emd.make_model(exp.model)
        for mode in planners:
          row = exp.name + ("*" if mode == "voxel" else "")
          pc = dataclasses.replace(exp.plan, mode=mode)
          out = planning.closed_loop_batch(
              model, params, tasks, batch_step, exp.voxel, pc,
              rng.step_key(rng.stream(seed, "plan"), n * 10 + i))
          res.setdefault(row, {})[kind] = planning.summarize(out)
          timing.setdefault(row, {})[kind] = out.plan_seconds / max(k, 1)
          if figure_dir and num_figures and split == splits[0]:
            m = min(num_figures, k)
            figures.plan_rows(
                os.path.join(figure_dir, f"plans_{row.replace('*', 'star')}_{kind}.png"),
                [np.asarray(planning._voxels_fn(exp.voxel)(tasks.start_vertices[:m]))[j]
                 for j in range(m)],
                [np.asarray(planning._voxels_fn(exp.voxel)(tasks.goal_vertices[:m]))[j]
                 for j in range(m)],
                list(out.actions[:m]), list(out.predicted[:m]), list(out.achieved[:m]),
                errors=list(out.errors[:m]))
            figures.search_progress(
                os.path.join(figure_dir, f"search_{row.replace('*', 'star')}_{kind}.png"),
                out.search_losses[0], title=f"{row} {kind}: first plan's search")
      print(f"[{split} {kind}] {k} tasks in {time.perf_counter() - t0:.1f}s: " + ", ".join(
          f"{name} {r[kind]['mean']:.4f}" for name, r in res.items() if kind in r), flush=True)
  return results, timing


def table_rows(results: dict, ref_table=paper.TABLE4):
  rows = []
  for split, res in results.items():
    for name, kinds in res.items():
      ref = ref_table.get(split, {}).get(name)
      for stat in ("mean", "std", "median"):
        row = [split, name, stat]
        for kind in paper.KINDS:
          s = kinds.get(kind)
          row.append(f"{s[stat]:.4f}" if s else "-")
          row.append(f"{ref[kind][stat]:.4f}" if ref else "-")
        row.append(max((s["n"] for s in kinds.values()), default=0))
        rows.append(row)
  return rows


HEADER = (["split", "row", "stat"] +
          [c for k in paper.KINDS for c in (f"{k} ours", f"{k} paper")] + ["tasks"])


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  fig_dir = os.path.join(_OUT.value, "figures") if _FIGURES.value else None
  results, timing = run_all(_DATA.value, _RUNS.value, _PLANNERS.value, _SPLITS.value,
                            _PER_KIND.value, _BASELINES.value, _BACKEND.value, _BATCH.value,
                            _SEED.value, fig_dir, _FIGURES.value)
  prov = tables.provenance([_SEED.value], extra={"dataset": os.path.abspath(_DATA.value),
                                                 "simulator": _BACKEND.value})
  title = ("Table 4/6: closed-loop planning, binary error of the executed plan vs the goal "
           "(ours vs paper)")
  paths = tables.write(_OUT.value, _STEM.value, title, HEADER, table_rows(results), prov,
                       notes=["Baselines: 'do nothing' scores the start state, 'random plan' "
                              "executes a random plan, 'dataset actions' re-executes the "
                              "sequence's own actions in our simulator (its noise floor).",
                              "Rows with * use the voxel planner (Figure 4A)."],
                       overwrite=_OVERWRITE.value)
  tables.write_json(os.path.join(_OUT.value, f"{_STEM.value}.json"),
                    {"provenance": prov.__dict__, "results": results,
                     "plan_seconds_per_task": timing}, overwrite=_OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  app.run(main)
