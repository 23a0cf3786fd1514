r"""Planning the common folds (paper, Figure 9): closed loop, executed in the simulator.

  python experiments/common_folds.py --pretrained=C4-small --planners=latent,voxel,cem,random,plan_auto
  python experiments/common_folds.py --run=runs/C4 --data=data/default --planners=latent

Each fold of ``emdjax.sim.folds`` (``--folds``) is made from the flat cloth by its
scripted manipulations in C MuJoCo with the dataset's SimConfig (``--data``, or the
shipped model's), and planned from the flat cloth closed loop (Algorithm 2) with each
planner of ``--planners``: ``latent`` and ``voxel`` (iRprop-), ``cem`` and ``random``
(random shooting), each with the fold's number of steps, and ``plan_auto``, which is
not told the length (at most ``--max_steps``). Scores: the binary error of the
executed outcome to the goal, beside doing nothing and the scripted actions
re-executed (the floor). Writes ``<stem>.md/.csv/.json`` headed by this command, and
with ``--figures`` one picture per planner (start, goal, prediction, executed).
"""

from __future__ import annotations

import os

from absl import app, flags, logging

from emdjax import _cli, pretrained
from emdjax.eval import fold_planning, tables
from emdjax.plan import config as plan_config

_RUN = flags.DEFINE_string("run", None, "Training workdir (or --pretrained).")
_DATA = flags.DEFINE_string("data", None, "The run's dataset (its SimConfig makes the folds).")
_PRETRAINED = flags.DEFINE_string("pretrained", None, "A shipped model (emdjax.pretrained), "
                                  "e.g. C4-small, instead of --run.")
_MODELS = flags.DEFINE_string("models_dir", None, "Root of shipped models (default: the "
                              "package's).")
_FOLDS = flags.DEFINE_list("folds", None, "Folds to plan (default: all).")
_PLANNERS = flags.DEFINE_list("planners", ["latent"], "Planners: " +
                              ", ".join(fold_planning.PLANNERS))
_SHIPPED = flags.DEFINE_bool("shipped_tasks", False, "With --pretrained: also plan the "
                             "dataset tasks shipped beside the model.")
_MAX_STEPS = flags.DEFINE_integer("max_steps", None, "plan_auto's longest plan (default: "
                                  "the longest scripted plan).")
_BUDGET = flags.DEFINE_string("plan_budget", None, "iRprop- search budget "
                              "INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL] (default: the run's).")
_GRASP = flags.DEFINE_float("grasp_on_cloth", 0.0, "Weight of the grasp-on-cloth cost "
                            "(beyond the paper; 0: the paper's planning loss).")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "Simulator backend.")
_BATCH = flags.DEFINE_integer("batch_size", None, "Simulator worlds per call (mjx).")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory.")
_STEM = flags.DEFINE_string("stem", "common_folds", "File name stem of the table.")
_FIGURES = flags.DEFINE_bool("figures", True, "Write <stem>_<planner>.png.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of planning.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")


def _checks():
  """Refusals before any work: the model, the dataset, names, budget, outputs."""
  from emdjax.sim import folds  # pylint: disable=g-import-not-at-top
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  if (_RUN.value is None) == (_PRETRAINED.value is None):
    raise app.UsageError("give one of --run (with --data) or --pretrained")
  if _RUN.value is not None and _DATA.value is None:
    raise app.UsageError("--run needs --data, the dataset whose SimConfig makes the folds")
  if _SHIPPED.value and _PRETRAINED.value is None:
    raise app.UsageError("--shipped_tasks needs --pretrained")
  if _MAX_STEPS.value is not None and _MAX_STEPS.value < 1:
    raise app.UsageError(f"--max_steps must be >= 1, got {_MAX_STEPS.value}")
  outputs = [os.path.join(_OUT.value, f"{_STEM.value}.{e}") for e in ("md", "csv", "json")]
  if _FIGURES.value:
    outputs += [os.path.join(_OUT.value, f"{_STEM.value}_{p}.png") for p in _PLANNERS.value]
  if not _OVERWRITE.value:
    try:
      tables.refuse_existing(outputs)
    except FileExistsError as e:
      raise app.UsageError(str(e)) from e
  try:
    from emdjax.eval import reports  # pylint: disable=g-import-not-at-top
    reports.check_grasp_weight(_GRASP.value)
    fold_planning.check_planners(_PLANNERS.value)
    fold_names = folds.check_names(folds.names() if _FOLDS.value is None else _FOLDS.value)
    if _BUDGET.value is not None:
      plan_config.parse_budget(_BUDGET.value)
    if _PRETRAINED.value is not None:
      pretrained.load_meta(_PRETRAINED.value, _MODELS.value)
    else:
      from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
      dataset.load_meta(_DATA.value)
      if not checkpoint.steps(_RUN.value, "best"):
        raise ValueError(f"no validation-best checkpoint in --run={_RUN.value!r}")
  except (ValueError, OSError, pretrained.PretrainedFileError) as e:
    raise app.UsageError(str(e)) from e
  return fold_names


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  fold_names = _checks()
  from emdjax.eval import reports, runs  # pylint: disable=g-import-not-at-top
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.sim import backends, folds  # pylint: disable=g-import-not-at-top
  if _PRETRAINED.value is not None:
    exp, params = pretrained.load(_PRETRAINED.value, _MODELS.value)
    meta = pretrained.load_meta(_PRETRAINED.value, _MODELS.value, verify=False)
    sim_config = pretrained.sim_config(meta)
    source = {"model": f"shipped {_PRETRAINED.value} (step {meta['params']['step']})",
              "dataset": f"{meta['dataset']['name']} (sha256 {meta['dataset']['sha256'][:12]})"}
  else:
    exp, params, run_meta = runs.load_run(_RUN.value)
    sim_config = reports.sim_config(_DATA.value)
    source = {"run": f"{exp.name} (step {run_meta['step']})",
              "dataset": os.path.basename(os.path.abspath(_DATA.value))}
  pc = exp.plan if _BUDGET.value is None else plan_config.with_budget(exp.plan, _BUDGET.value)
  simulator = backends.make_simulator(sim_config, _BACKEND.value, batch_size=_BATCH.value)
  print(f"making {len(fold_names)} folds ({sim_config.grid}x{sim_config.grid} cloth, "
        f"{_BACKEND.value})", flush=True)
  extra = {}
  if _SHIPPED.value:
    extra = {n: fold_planning.Goal(*t) for n, t in
             pretrained.load_tasks(_PRETRAINED.value, _MODELS.value).items()
             if n not in folds.FOLDS}  # the folds themselves are made afresh
  goals = fold_planning.fold_goals(folds.make_goals(fold_names, sim_config, simulator), extra)
  batch_step = backends.make_batch_step_fn(simulator, strict=False,
                                           grasp_period=2 * exp.voxel.half_extent)
  model = emd.make_model(exp.model)
  results = {}
  for name in _PLANNERS.value:
    costs = reports.planning_costs(fold_planning.planner_mode(name, pc), exp.voxel,
                                   _GRASP.value)
    results[name] = fold_planning.evaluate(
        model, params, exp.voxel, pc, goals, batch_step, name,
        fold_planning.seed_key(_SEED.value), max_steps=_MAX_STEPS.value, costs=costs)
    print(f"{fold_planning.LABELS[name]}: " + ", ".join(
        f"{g} {r.error:.4f} (nothing {r.nothing:.4f})" for g, r in results[name].items()),
          flush=True)
  header, rows = fold_planning.table(results)
  prov = tables.provenance([_SEED.value], extra={**source, "simulator": _BACKEND.value,
                                                 "planning": str(pc),
                                                 "grasp_on_cloth": _GRASP.value})
  data = {p: {g: {"error": r.error, "nothing": r.nothing, "scripted": r.scripted,
                  "steps": r.steps, "executed_steps": r.executed_steps,
                  "actions": r.actions.tolist(), "plan_seconds": r.plan_seconds}
              for g, r in res.items()} for p, res in results.items()}
  notes = ["Binary error of the executed outcome to the goal (non-occluded voxels). "
           "'scripted': the goal's own actions re-executed (the floor); 'do nothing': the "
           "start state (the flat cloth of a fold). Folds: emdjax/sim/folds.py; the paper's Figure 9 shows such folds "
           "planned, without numbers.",
           "Rows with * use the voxel planner (Figure 4A)."]
  paths = tables.write_with_json(_OUT.value, _STEM.value, "Common folds: closed-loop "
                                 "planning, binary error of the executed plan vs the goal",
                                 header, rows, prov, data, notes=notes,
                                 overwrite=_OVERWRITE.value)
  if _FIGURES.value:
    for name, res in results.items():
      paths.append(fold_planning.goal_rows(os.path.join(_OUT.value, f"{_STEM.value}_{name}.png"),
                                           goals, res, exp.voxel))
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
