"""The paper's tables from trained runs: computing them, and their rows beside the paper.

Shared by ``experiments/evaluate_prediction.py``, ``experiments/evaluate_planning.py``
and ``experiments/ablation.py`` (each a thin launcher over these functions).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import jax
import numpy as np

from emdjax import configs, rng
from emdjax.data import config as data_config
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import figures, paper, planning, prediction, runs, tables
from emdjax.model import emd
from emdjax.plan import config as plan_config_lib
from emdjax.plan import costs as costs_lib

# ------------------------------------------------------------------- Table 3


def _labels(experiments) -> list[str]:
  """Row names: the configuration name, plus ``/s<seed>`` when several seeds appear."""
  names = [e.name for e in experiments]
  if len(set(names)) == len(names):
    return names
  return [f"{e.name}/s{e.train.seed}" for e in experiments]


def _paper_name(label: str) -> str:
  return label.split("/")[0]


def prediction_report(data: str, workdirs, splits, seed: int, max_examples=None,
                      which: str = "best", log=print) -> dict:
  """``{run name: {"workdir", "step", split: summary}}`` (``prediction.summarize_scores``)."""
  out = {}
  loaded = [runs.load_run(w, which) for w in workdirs]
  for workdir, label, (exp, params, meta) in zip(workdirs, _labels([l[0] for l in loaded]),
                                                  loaded):
    out[label] = {"workdir": workdir, "step": meta["step"]}
    for split in splits:
      scores = prediction.prediction_scores(
          params, dataset.load(data, split), exp.model, exp.voxel,
          key=rng.stream(seed, "eval"),
          augment_config=data_config.AugmentConfig(failures=False), max_examples=max_examples)
      s = out[label][split] = prediction.summarize_scores(scores)
      log(f"{label} {split}: pred MSE {s['mse']['pred']['mean']:.5f} binary "
          f"{s['binary']['pred']['mean']:.5f} | D(E(s_i)) MSE {s['mse']['rec_before']['mean']:.5f}")
  return out


PREDICTION_HEADER = ["split", "config", "measure", "D(E(s_i)) ours", "paper", "D(E(s_i+1)) ours",
                     "paper", "D(M(E(s_i),m_i)) ours", "paper", "examples"]


def prediction_rows(results: dict, splits) -> list[list]:
  """Table 3 rows: ours ``mean (std)`` beside the paper's for each pathway."""
  rows = []
  for split in splits:
    for name, res in results.items():
      ref = paper.TABLE3.get(split, {}).get(_paper_name(name))
      for measure in prediction.MEASURES:
        row = [split, name, measure]
        for p in prediction.PATHWAYS:
          s = res[split][measure][p]
          row.append(f"{s['mean']:.5f} ({s['std']:.4f})")
          row.append(f"{ref[measure][p][0]:.5f} ({ref[measure][p][1]:.4f})" if ref else "-")
        row.append(res[split][measure]["pred"]["n"])
        rows.append(row)
  return rows


# ---------------------------------------------------------------- Tables 4, 6

# The period of the default voxel viewport's wrap in x and y (metres).
GRASP_PERIOD = 2.0 * data_config.VoxelConfig().half_extent


def sim_config(data: str) -> configs.SimConfig:
  """The ``SimConfig`` a dataset was generated with."""
  return configs.SimConfig.from_dict(dataset.load_meta(data)["sim_config"])


def make_batch_step(data: str, backend: str, batch_size: int | None = None,
                    grasp_period: float | None = GRASP_PERIOD):
  """The dataset's own simulator, batched, returning states in the network's frame;
  a diverged world is scored as it ends (with a warning), not fatal to the table.

  Plans are made on the wrapped voxel view, so by default a grasp point grasps the
  cloth at its periodic image nearest the cloth (``GRASP_PERIOD``, the default
  viewport; None: the point as given).
  """
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  sim = backends.make_simulator(sim_config(data), backend, batch_size=batch_size)
  return backends.make_batch_step_fn(sim, strict=False, grasp_period=grasp_period)


def check_grasp_period(batch_step, exp, label: str) -> None:
  """Refuses a run whose voxel viewport wraps with another period than the one the
  simulator step unwraps grasps with (``make_batch_step(grasp_period=)``): its plans
  would grasp at the wrong periodic image. A step without that attribute (a plain
  callable) or with ``grasp_period=None`` is not checked."""
  period = getattr(batch_step, "grasp_period", None)
  want = 2.0 * exp.voxel.half_extent
  if period is not None and not math.isclose(period, want, rel_tol=1e-9):
    raise ValueError(
        f"run {label} views a voxel viewport of half extent {exp.voxel.half_extent} m "
        f"(period {want} m), but the simulator step unwraps grasp points with period "
        f"{period} m; make it with reports.make_batch_step(..., grasp_period={want})")


def planning_report(data: str, workdirs, planners_for, splits, per_kind: int, baselines,
                    batch_step, seed: int, figure_dir: str | None = None,
                    num_figures: int = 0, log=print,
                    grasp_on_cloth: float = 0.0, plan_budget: str | None = None,
                    warm_start: bool = False,
                    grasp_radius: float | None = None) -> tuple[dict, dict]:
  """Closed-loop planning of every run with its planners, and the baselines.

  Args:
    planners_for: ``f(experiment) -> list of modes`` ("latent", "voxel").
    grasp_on_cloth: weight of ``costs.grasp_on_cloth`` added to the paper's planning
      loss (0: the paper's loss alone); its rows are named ``<row> +grasp``.
    grasp_radius: that cost's radius in metres (None: half a voxel, the cost's
      default); rows ``<row> +grasp r=<cm>cm``.
    plan_budget: ``"IxT[pP][rR]"``: every run searches with I instances x up to T
      iterations (and patience P, stall tolerance R where given) instead of its
      config's (``plan.config.with_budget``); rows ``<row> @IxT[pP][rR]``.
    warm_start: replanning rounds start one instance from the rest of the previous
      round's plan (``PlanConfig.warm_start``); rows ``<row> +warm``.

  Returns:
    ``({split: {row: {kind: summary}}}, {row: {kind: planning seconds per task}})``;
    voxel-planner rows are named ``<config>*`` as in the paper.
  """
  check_grasp_weight(grasp_on_cloth, grasp_radius)
  loaded = [runs.load_run(w) for w in workdirs]
  labels = _labels([l[0] for l in loaded])
  voxel_config = loaded[0][0].voxel if loaded else configs.VoxelConfig()
  for label, (exp, _, _) in zip(labels, loaded):
    check_grasp_period(batch_step, exp, label)
  models = [emd.make_model(exp.model) for exp, _, _ in loaded]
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
        acts = planning.random_actions(rng.step_key(rng.stream(seed, "plan"), 1000 + 10 * n + i),
                                       k, n, configs.PlanConfig())
        res.setdefault("random plan", {})[kind] = planning.summarize(
            planning.execute_actions(tasks, acts, batch_step, voxel_config))
      if "truth" in baselines:
        res.setdefault("dataset actions", {})[kind] = planning.summarize(
            planning.execute_actions(tasks, np.asarray(tasks.actions), batch_step, voxel_config))
      for label, model, (exp, params, _) in zip(labels, models, loaded):
        for mode in planners_for(exp):
          pc = run_plan_config(exp, mode, plan_budget, warm_start)
          row = label + row_suffix(mode, grasp_on_cloth, plan_budget, pc.warm_start,
                                   grasp_radius)
          out = planning.closed_loop_batch(
              model, params, tasks, batch_step, exp.voxel, pc,
              rng.step_key(rng.stream(seed, "plan"), 10 * n + i),
              costs=planning_costs(mode, exp.voxel, grasp_on_cloth, grasp_radius))
          res.setdefault(row, {})[kind] = planning.summarize(out)
          timing.setdefault(row, {})[kind] = out.plan_seconds / max(k, 1)
          if figure_dir and num_figures and split == splits[0]:
            _plan_figures(figure_dir, row, kind, exp, tasks, out, num_figures)
      log(f"[{split} {kind}] {k} tasks in {time.perf_counter() - t0:.1f}s: " + ", ".join(
          f"{name} {r[kind]['mean']:.4f}" for name, r in res.items() if kind in r))
  return results, timing


def row_suffix(mode: str, grasp_on_cloth: float = 0.0, plan_budget: str | None = None,
               warm_start: bool = False, grasp_radius: float | None = None) -> str:
  """What a planning row adds to its run's label: ``*`` (voxel planner), `` +grasp``
  (`` +grasp r=<cm>cm`` with a radius given), `` +warm`` (warm-started replanning),
  `` @IxT[pP][rR]`` (a search budget other than the run's,
  ``plan.config.parse_budget``)."""
  budget = ("" if plan_budget is None else
            " @" + plan_config_lib.format_budget(plan_config_lib.parse_budget(plan_budget)))
  return (("*" if mode == "voxel" else "") + grasp_suffix(grasp_on_cloth, grasp_radius) +
          (" +warm" if warm_start else "") + budget)


def run_plan_config(exp, mode: str, plan_budget: str | None = None, warm_start: bool = False):
  """The run's ``PlanConfig`` in planner ``mode``, with ``plan_budget`` (``"IxT"``) and
  ``warm_start`` if given."""
  pc = dataclasses.replace(exp.plan, mode=mode, warm_start=warm_start or exp.plan.warm_start)
  return pc if plan_budget is None else plan_config_lib.with_budget(pc, plan_budget)


def check_grasp_weight(grasp_on_cloth: float, grasp_radius: float | None = None) -> None:
  """Raises ValueError unless the grasp-on-cloth weight is finite and >= 0 and its
  radius (metres; None: the cost's default) is finite and >= 0."""
  if not (math.isfinite(grasp_on_cloth) and grasp_on_cloth >= 0):
    raise ValueError(f"grasp_on_cloth must be a finite weight >= 0, got {grasp_on_cloth!r}")
  if grasp_radius is not None:
    costs_lib.check_radius(grasp_radius, "grasp_radius")


def grasp_suffix(grasp_on_cloth: float, grasp_radius: float | None = None) -> str:
  """`` +grasp`` for a non-zero grasp-on-cloth weight, `` +grasp r=<cm>cm`` with a
  radius given; empty for weight 0."""
  if not grasp_on_cloth:
    return ""
  return " +grasp" + ("" if grasp_radius is None else f" r={100 * grasp_radius:g}cm")


def planning_costs(mode: str, voxel_config, grasp_on_cloth: float,
                   grasp_radius: float | None = None):
  """The paper's loss for ``mode``, plus ``costs.grasp_on_cloth`` with weight
  ``grasp_on_cloth`` (and radius ``grasp_radius`` metres; None: half a voxel) when the
  weight is non-zero; None (the planners' default) otherwise."""
  check_grasp_weight(grasp_on_cloth, grasp_radius)
  if not grasp_on_cloth:
    return None
  return costs_lib.default_costs(mode) + (costs_lib.grasp_on_cloth(
      voxel_config.shape, voxel_config.half_extent, weight=grasp_on_cloth,
      radius=grasp_radius),)


def _plan_figures(figure_dir, row, kind, exp, tasks, out, num):
  m = min(num, len(out.errors))
  # File-name safe: "C4*" -> "C4star", "C4 +grasp" -> "C4_grasp".
  tag = "_".join(row.replace("*", "star").replace("+", " ").split())
  figures.plan_rows(os.path.join(figure_dir, f"plans_{tag}_{kind}.png"),
                    np.asarray(planning.observe_batch(tasks.start_vertices[:m], exp.voxel)),
                    np.asarray(planning.observe_batch(tasks.goal_vertices[:m], exp.voxel)),
                    list(out.actions[:m]),
                    list(out.predicted[:m]), list(out.achieved[:m]), errors=list(out.errors[:m]))
  figures.search_progress(os.path.join(figure_dir, f"search_{tag}_{kind}.png"),
                          out.search_losses[0], title=f"{row} {kind}: first plan's search")


PLANNING_HEADER = (["split", "row", "stat"] +
                   [c for k in paper.KINDS for c in (f"{k} ours", f"{k} paper")] + ["tasks"])


def planning_rows(results: dict) -> list[list]:
  """Table 4/6 rows: mean, std and median per subsequence type, beside the paper's."""
  rows = []
  for split, res in results.items():
    for name, kinds in res.items():
      key = _paper_name(name).rstrip("*") + ("*" if name.endswith("*") else "")
      ref = paper.TABLE4.get(split, {}).get(key)
      # grasp_rate (ours, not in the paper): share of executed actions that moved the
      # cloth; rows without executed actions (do nothing) have none.
      stats = ("mean", "std", "median") + (
          ("grasp_rate",) if any("grasp_rate" in s for s in kinds.values()) else ())
      for stat in stats:
        row = [split, name, stat]
        for kind in paper.KINDS:
          s = kinds.get(kind)
          row.append(f"{s[stat]:.4f}" if s and stat in s else "-")
          row.append(f"{ref[kind][stat]:.4f}" if ref and stat in ref.get(kind, {}) else "-")
        row.append(max((s["n"] for s in kinds.values()), default=0))
        rows.append(row)
  return rows


# ------------------------------------------------------------------- Table 5


def plan_times(workdirs, data: str, modes_for, lengths=(1, 2, 3), count: int = 20,
               seed: int = 0, plan_budget: str | None = None) -> dict:
  """Mean and std of single-task plan time per length, over test-split tasks.

  Each length is compiled and warmed up once before ``count`` timed plans (device-
  synchronised), as the paper's Table 5 reports steady-state times. ``plan_budget``
  as in ``planning_report`` (rows ``<config> @IxT``).
  """
  from emdjax.plan import planner  # pylint: disable=g-import-not-at-top
  test = dataset.load(data, "test")
  out = {}
  for workdir in workdirs:
    exp, params, _ = runs.load_run(workdir)
    model = emd.make_model(exp.model)
    for mode in modes_for(exp):
      row = exp.name + row_suffix(mode, plan_budget=plan_budget)
      pc = run_plan_config(exp, mode, plan_budget)
      for n in lengths:
        n_seq = test.vertices.shape[0]
        idx = np.arange(count) % n_seq
        starts = planning.observe_batch(np.asarray(test.vertices[idx, 0]), exp.voxel)
        goals = planning.observe_batch(np.asarray(test.vertices[idx, n]), exp.voxel)
        key = rng.step_key(rng.stream(seed, "plan"), 100 + n)
        jax.block_until_ready(planner.plan(model, params, starts[0], goals[0], n, key, pc).plan)
        times = []
        for j in range(count):
          t = time.perf_counter()
          jax.block_until_ready(planner.plan(model, params, starts[j], goals[j], n,
                                             jax.random.fold_in(key, j), pc).plan)
          times.append(time.perf_counter() - t)
        out.setdefault(row, {})[n] = (float(np.mean(times)), float(np.std(times)))
  return out


TIMES_HEADER = ["row", "n=1 ours (s)", "paper (s)", "n=2 ours (s)", "paper (s)", "n=3 ours (s)",
                "paper (s)"]


def times_rows(times: dict) -> list[list]:
  """Table 5 rows: mean (std) seconds per plan length beside the paper's GTX 1080."""
  rows = []
  for row, per_n in times.items():
    ref = paper.TABLE5.get(row, {})
    cells = [row]
    for n in (1, 2, 3):
      cells.append(f"{per_n[n][0]:.4f} ({per_n[n][1]:.4f})" if n in per_n else "-")
      cells.append(f"{ref[n][0]:.2f} ({ref[n][1]:.3f})" if n in ref else "-")
    rows.append(cells)
  return rows


# ------------------------------------------------------------------- writing

PREDICTION_NOTES = ["All augmentation except failure-to-grasp, as the paper's scores. MSE "
                    "is on the raw decoder output (as loss_s); the binary error rounds the "
                    "output clipped to [0, 1]. Paper: Arnold & Yamazaki 2019, Table 3 "
                    "(Blender data)."]

PLANNING_NOTES = ["Baselines: 'do nothing' scores the start state, 'random plan' executes a "
                  "random plan, 'dataset actions' re-executes the sequence's own actions in "
                  "our simulator (its noise floor).",
                  "Rows with * use the voxel planner (Figure 4A).",
                  "Paper: Arnold & Yamazaki 2019, Tables 4 and 6 (Blender data)."]


def write_prediction(out, stem, results, splits, prov, overwrite):
  """Writes the Markdown, CSV and JSON files of Table 3."""
  return tables.write_with_json(out, stem, "Table 3: outcome prediction, mean (std)",
                                PREDICTION_HEADER, prediction_rows(results, splits), prov,
                                results, notes=PREDICTION_NOTES, overwrite=overwrite)


def write_planning(out, stem, results, timing, times, prov, overwrite):
  """Writes Table 4 (and its JSON) and, when timed, Table 5."""
  paths = tables.write_with_json(
      out, stem, "Table 4/6: closed-loop planning, binary error of the executed plan vs "
      "the goal", PLANNING_HEADER, planning_rows(results), prov, results,
      notes=PLANNING_NOTES, overwrite=overwrite,
      extra={"plan_seconds_per_task": timing, "plan_times": times})
  if times:
    paths += tables.write(out, f"{stem}_times", "Table 5: plan generation time per plan "
                          "length, mean (std)", TIMES_HEADER, times_rows(times),
                          prov, notes=["Paper: GTX 1080."], overwrite=overwrite)
  return paths
