r"""Plan quality vs search budget (iRprop- instances x iterations), with plan latency.

  python experiments/search_budget.py --data=data/default --run=runs/C4 \
      --budgets=10x100,10x50,10x40,20x40,10x30 --splits=test --per_kind=100 \
      --out=experiments/results

The paper searches 10 instances x up to 100 iterations (Algorithm 1; ``PlanConfig``).
On a GPU the search is bound by the length of its sequential chain of iterations,
not by the instances run side by side (BUILD_NOTES.md, Appendix D), so a smaller
iteration budget is the direct lever on plan latency (issue 6: a 3-step plan in
20 ms). This measures what a budget costs in plan quality, through the trained
model only (no simulator): on the Table 4 tasks (the same tasks as
``evaluate_planning.py``), each budget plans every task from the same keys, and its
planning loss (the run's, latent or voxel) is compared task by task with the
reference budget, the first of ``--budgets``. The latency column times single plans
(one task, after compiling) on this process's device, so run it on the GPU for GPU
claims. Executed quality (in the simulator) comes from ``evaluate_planning.py
--plan_budget=IxT`` and ``compare_rows.py``.

Columns: ``loss`` (mean over tasks), ``loss / ref`` (mean of the per-task ratio),
``gap share`` (``(loss - ref) / (start - ref)`` of the means, where ``start`` is the
loss of the start state itself: the share of the reference search's improvement
that the budget gives up), ``no worse`` (tasks whose loss is at most the
reference's), ``iterations`` (mean run, early stopping included), ``GFLOP``
(per plan, at the budget's maximum), ``ms / plan`` (median single-plan latency).
"""

from __future__ import annotations

import dataclasses
import os
import time

from absl import flags, logging
import jax
import jax.numpy as jnp
import numpy as np

from emdjax import _cli
from emdjax import rng
from emdjax.bench import flops
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import planning, runs, tables
from emdjax.model import emd
from emdjax.plan import config as plan_config_lib
from emdjax.plan import planner

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUN = flags.DEFINE_string("run", None, "Training workdir (a trained EM*D net).", required=True)
_BUDGETS = flags.DEFINE_list(
    "budgets", ["10x100", "10x50", "10x40", "20x40", "10x30"],
    "Search budgets INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL] (plan.config."
    "parse_budget; e.g. 10x100p10r0.01 stops an instance after 10 iterations without "
    "a 1 % improvement); the first is the reference.")
_SPLITS = flags.DEFINE_list("splits", ["test"], "Splits to take tasks from.")
_PER_KIND = flags.DEFINE_integer("per_kind", 100, "Tasks per subsequence type.")
_KINDS = flags.DEFINE_list("kinds", ["1-0", "2-0", "3-0"], "Subsequence types n-i planned.")
_TIMES = flags.DEFINE_integer("time_plans", 5, "Single plans timed per budget and length "
                              "(after a compiling call; 0: no latency column).")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory.")
_STEM = flags.DEFINE_string("stem", "search_budget", "File name stem.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of task selection and planning.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")

HEADER = ["split", "kind", "budget", "loss", "loss / ref", "gap share", "no worse",
          "iterations", "GFLOP", "ms / plan", "tasks"]


def latency_ms(model, params, start, goal, n: int, key, config, count: int) -> float:
  """Median wall time of ``count`` single plans after one compiling call, ms."""
  run = lambda k: planner.plan(model, params, start, goal, n, k, config).plan.block_until_ready()
  run(key)
  times = []
  for r in range(count):
    t0 = time.perf_counter()
    run(jax.random.fold_in(key, r + 1))
    times.append(time.perf_counter() - t0)
  return 1e3 * float(np.median(times))


def _ratio(loss: np.ndarray, base: np.ndarray) -> np.ndarray:
  """Per-task ``loss / base``; 1 where both are 0, inf where only the base is."""
  with np.errstate(divide="ignore", invalid="ignore"):
    return np.where(base > 0, loss / np.where(base > 0, base, 1.0),
                    np.where(loss == 0, 1.0, np.inf))


def budget_rows(losses: dict, ref: str, start: np.ndarray) -> dict:
  """Per budget: the quality columns against the reference, from per-task losses."""
  base = losses[ref]
  gain = float(np.mean(start) - np.mean(base))
  out = {}
  for name, loss in losses.items():
    out[name] = {
        "loss": float(np.mean(loss)),
        "ratio": float(np.mean(_ratio(loss, base))),
        "gap_share": (float(np.mean(loss) - np.mean(base)) / gain) if gain > 0 else float("nan"),
        "no_worse": float(np.mean(loss <= base)),
    }
  return out


def _budget_names() -> list[str]:
  """The distinct budgets of --budgets in canonical form, the reference first."""
  return list(dict.fromkeys(plan_config_lib.format_budget(plan_config_lib.parse_budget(s))
                            for s in _BUDGETS.value))


def _checks():
  _cli.new_tables(_OUT.value, [_STEM.value], _OVERWRITE.value)
  _cli.check(tasks_lib.parse_kinds, _KINDS.value)
  if not _cli.check(_budget_names):
    _cli.refuse("--budgets is empty")
  _cli.at_least(1, per_kind=_PER_KIND.value)
  _cli.at_least(0, time_plans=_TIMES.value)
  _cli.dataset(_DATA.value, splits=_SPLITS.value)
  _cli.trained_run(_RUN.value)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  kinds = tasks_lib.parse_kinds(_KINDS.value)
  names = _budget_names()
  exp, params, _ = runs.load_run(_RUN.value)
  budgets = {b: plan_config_lib.with_budget(exp.plan, b) for b in names}
  model = emd.make_model(exp.model)
  ref = names[0]
  rows, results = [], {}
  for split in _SPLITS.value:
    all_tasks = tasks_lib.planning_tasks(dataset.load(_DATA.value, split),
                                         per_kind=_PER_KIND.value,
                                         key=rng.step_key(rng.stream(_SEED.value, "eval"), 0))
    pooled: dict = {"start": [], **{b: [] for b in names}}
    pooled_its: dict = {b: [] for b in names}
    for (n, i), tasks in all_tasks.items():
      if (n, i) not in kinds:
        continue
      kind = f"{n}-{i}"
      t0 = time.perf_counter()
      starts = planning.observe_batch(jnp.asarray(tasks.start_vertices), exp.voxel)
      goals = planning.observe_batch(jnp.asarray(tasks.goal_vertices), exp.voxel)
      key = rng.step_key(rng.stream(_SEED.value, "plan"), 10 * n + i)
      keys = jax.random.split(key, starts.shape[0])
      start = np.asarray(planner.start_losses(model, params, starts, goals, exp.plan),
                         np.float64)
      losses, its, extra = {}, {}, {}
      for b, pc in budgets.items():
        r = planner.plan_batch(model, params, starts, goals, n, keys, pc)
        losses[b] = np.asarray(r.loss, np.float64)
        its[b] = np.broadcast_to(np.asarray(r.iterations, np.float64), losses[b].shape)
        extra[b] = {"gflop": flops.plan_flops(exp.model, n, pc).max_total / 1e9,
                    "ms": (latency_ms(model, params, starts[0], goals[0], n, key, pc,
                                      _TIMES.value) if _TIMES.value else float("nan"))}
        pooled[b].append(losses[b])
        pooled_its[b].append(its[b])
      pooled["start"].append(start)
      cols = budget_rows(losses, ref, start)
      entry = results.setdefault(split, {}).setdefault(kind, {})
      for b in names:
        c = {**cols[b], "iterations": float(np.mean(its[b])), **extra[b],
             "losses": losses[b].tolist()}
        entry[b] = c
        rows.append([split, kind, b, f"{c['loss']:.5f}", f"{c['ratio']:.4f}",
                     f"{c['gap_share']:.3f}", f"{c['no_worse']:.2f}", f"{c['iterations']:.1f}",
                     f"{c['gflop']:.4g}", f"{c['ms']:.1f}", len(losses[b])])
      entry["start_loss"] = float(np.mean(start))
      print(f"[{split} {kind}] {len(start)} tasks in {time.perf_counter() - t0:.1f}s: " +
            ", ".join(f"{b} {cols[b]['loss']:.5f} ({cols[b]['ratio']:.4f}x)" for b in names),
            flush=True)
    if not pooled["start"]:
      continue
    start = np.concatenate(pooled["start"])
    cols = budget_rows({b: np.concatenate(pooled[b]) for b in names}, ref, start)
    for b in names:
      c = cols[b]
      its = float(np.mean(np.concatenate(pooled_its[b])))
      results[split].setdefault("all", {})[b] = {**c, "iterations": its}
      rows.append([split, "all", b, f"{c['loss']:.5f}", f"{c['ratio']:.4f}",
                   f"{c['gap_share']:.3f}", f"{c['no_worse']:.2f}", f"{its:.1f}", "-", "-",
                   len(start)])
  prov = tables.provenance([_SEED.value], extra={
      "dataset": os.path.abspath(_DATA.value), "run": os.path.abspath(_RUN.value),
      "mode": exp.plan.mode, "reference": ref})
  notes = [f"Reference budget: {ref} (instances x maximum iterations; the paper's is "
           f"10x100; pP / rR: patience P and stall tolerance R, PlanConfig.patience / "
           f"stall_rtol). Every budget plans the same tasks from the same keys with the "
           f"run's PlanConfig otherwise (patience {exp.plan.patience}, stall_rtol "
           f"{exp.plan.stall_rtol:g}, {exp.plan.mode} loss).",
           "loss / ref: mean over tasks of the per-task ratio; gap share: (loss - ref) / "
           "(start - ref) of the means, the share of the reference's improvement over the "
           "start state that the budget gives up; no worse: share of tasks with loss <= "
           "the reference's.",
           "ms / plan: median latency of single plans (one task, compiled) on the device "
           "named above; GFLOP: per plan at the budget's maximum "
           "(emdjax.bench.flops.plan_flops)."]
  paths = tables.write_with_json(_OUT.value, _STEM.value, "Plan quality vs search budget "
                                 "(iRprop-)", HEADER, rows, prov, results, notes=notes,
                                 overwrite=_OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
