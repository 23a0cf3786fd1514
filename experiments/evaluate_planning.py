r"""Tables 4 and 6: closed-loop planning executed in the simulator, with baselines.

  python experiments/evaluate_planning.py --data=data/default --runs=runs/C4 \
      --planners=latent --splits=test,train --per_kind=100 --backend=mjx \
      --batch_size=100 --out=experiments/results

For each run and planner ("latent" = Figure 4B, "voxel" = the paper's * rows), each
subsequence type 1-0 ... 3-0, ``per_kind`` non-overlapping tasks are planned closed
loop (Algorithm 2) and executed in the simulator; the score is the binary error
between the goal and the achieved state (non-occluded voxels; a C4-occ run gives
Table 6). Baselines on the same tasks: do nothing, a random plan, and the dataset's
own actions re-executed. Also writes ``<stem>_times`` (Table 5: plan time per length).
"""

from __future__ import annotations

import os

from absl import flags, logging

from emdjax import _cli
from emdjax.eval import reports, tables
from emdjax.plan import config as plan_config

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
_FIGURES = flags.DEFINE_integer("figures", 4, "Plan-row figures per run and kind (0: none).")
_TIMES = flags.DEFINE_integer("time_plans", 20, "Plans timed per length for Table 5 (0: skip).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")
_GRASP = flags.DEFINE_float(
    "grasp_on_cloth", 0.0, "Weight of the grasp-on-cloth cost (first step's grasps on "
    "the observed cloth; beyond the paper) added to the planning loss; 0: the paper's "
    "loss. Its rows are named '<run> +grasp'.")
_GRASP_R = flags.DEFINE_float(
    "grasp_radius", None, "Radius of the grasp-on-cloth cost, metres from an occupied "
    "column's centre (default: half a voxel); rows '<run> +grasp r=<cm>cm'.")

_BUDGET = flags.DEFINE_string(
    "plan_budget", None, "Search budget INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL] "
    "replacing each run's (the paper's 10x100), e.g. 10x40 or 10x100p10r0.01; its rows "
    "are named '<run> @<budget>' "
    "(experiments/search_budget.py measures what a budget costs through the model).")

_WARM = flags.DEFINE_bool(
    "warm_start", False, "Closed-loop replanning starts one search instance from the "
    "rest of the previous round's plan (beyond the paper); rows '<run> +warm'.")


def _checks():
  if _BUDGET.value is not None:
    _cli.check(plan_config.parse_budget, _BUDGET.value)
  _cli.check(reports.check_grasp_weight, _GRASP.value, _GRASP_R.value)
  _cli.each_of("planners", _PLANNERS.value, ("latent", "voxel"))
  _cli.each_of("baselines", _BASELINES.value, ("nothing", "random", "truth"))
  _cli.at_least(1, per_kind=_PER_KIND.value, batch_size=_BATCH.value)
  _cli.at_least(0, figures=_FIGURES.value, time_plans=_TIMES.value)
  _cli.new_tables(_OUT.value, [_STEM.value, f"{_STEM.value}_times"], _OVERWRITE.value)
  _cli.dataset(_DATA.value, splits=_SPLITS.value)
  for run in _RUNS.value:
    _cli.trained_run(run)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  fig_dir = os.path.join(_OUT.value, "figures") if _FIGURES.value else None
  batch_step = reports.make_batch_step(_DATA.value, _BACKEND.value, _BATCH.value)
  results, timing = reports.planning_report(
      _DATA.value, _RUNS.value, lambda e: _PLANNERS.value, _SPLITS.value, _PER_KIND.value,
      _BASELINES.value, batch_step, _SEED.value, fig_dir, _FIGURES.value,
      grasp_on_cloth=_GRASP.value, plan_budget=_BUDGET.value, warm_start=_WARM.value,
      grasp_radius=_GRASP_R.value)
  times = (reports.plan_times(_RUNS.value, _DATA.value, lambda e: _PLANNERS.value,
                              count=_TIMES.value, seed=_SEED.value, plan_budget=_BUDGET.value)
           if _TIMES.value and _RUNS.value else {})
  prov = tables.provenance([_SEED.value], extra={"dataset": os.path.abspath(_DATA.value),
                                                 "simulator": _BACKEND.value})
  paths = reports.write_planning(_OUT.value, _STEM.value, results, timing, times, prov, _OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
