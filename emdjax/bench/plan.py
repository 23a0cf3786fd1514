"""Planner speed (``experiments/benchmark.py --task=plan``).

Single-task plan latency per plan length and ``plan_batch`` throughput per batch
size, with the search's FLOPs (``emdjax.bench.flops``), for every combination of
the swept planner settings (``PlanSweep``). Every combination plans the same random
task (and batch of tasks) with the same key, so iteration counts and early stops of
different settings compare.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from typing import Sequence

import jax
import numpy as np

from emdjax import perf as perf_lib
from emdjax import rng
from emdjax.bench import common, flops
from emdjax.eval import runs
from emdjax.model import emd
from emdjax.plan import config as plan_config
from emdjax.plan import planner


@dataclasses.dataclass(frozen=True)
class PlanSweep:
  """The planner settings a benchmark sweeps, one row per combination.

  Values as the launcher's list flags give them (strings), parsed where the rows are
  made. ``budgets``: ``plan_config.with_budget`` names (empty: the base config's);
  ``check_every``, ``grad_modes``: ``PerfConfig`` values (empty: ``perf.resolve``'s);
  ``prepare``: "1" = the planner stacks M's kernels once before its loop
  (``emd.prepare``), "0" = in every iteration.
  """

  lengths: Sequence[str]
  budgets: Sequence[str]
  check_every: Sequence[str]
  grad_modes: Sequence[str]
  compute_dtypes: Sequence[str]
  prepare: Sequence[str]

  def combinations(self, model_config, base, platform: str | None = None):
    """``(n, plan config, perf config, model, compute dtype, prepare)`` for every
    combination of lengths, budgets, check_every, gradient modes, dtypes and prepare,
    the plan configs made from ``base``, the perf configs ``perf.resolve(platform)``'s
    with the swept fields."""
    budgets = list(self.budgets) or [plan_config.budget_name(base)]
    default = perf_lib.resolve(platform)
    checks = [int(c) for c in self.check_every] or [default.check_every]
    grad_modes = list(self.grad_modes) or [default.grad_mode]
    for n, budget, check, grad_mode, cd, prep in itertools.product(
        map(int, self.lengths), budgets, checks, grad_modes, self.compute_dtypes,
        [bool(int(p)) for p in self.prepare]):
      pc = plan_config.with_budget(base, budget)
      perf = perf_lib.resolve(platform, grad_mode=grad_mode, check_every=check)
      model = emd.make_model(dataclasses.replace(model_config, compute_dtype=cd))
      yield n, pc, perf, (model if prep else model._replace(prepare=None)), cd, prep


def plan_task(experiment, *, workdir: str | None, mode: str | None,
              patience: int | None, seed: int, repeats: int, batch_sizes: Sequence[str],
              sweep: PlanSweep) -> list[dict]:
  """Plan latency per length (one task) and plan_batch throughput, with FLOP counts.

  Args:
    experiment: the configuration to plan with at random initialisation (unused with
      ``workdir``).
    workdir: a trained run to plan with instead (its configuration and params).
    mode: planner mode (None: the configuration's).
    patience: stagnation patience (None: the configuration's).
    seed: of the random tasks, the parameters and the planner's key.
    repeats: timed calls after the first (single plans: at least 20).
    batch_sizes: tasks per ``plan_batch`` call (integers as strings).
    sweep: the planner settings swept.
  """
  if workdir:
    e, params, _ = runs.load_run(workdir)
  else:
    e = experiment
    params = emd.init(rng.stream(seed, "init"), e.model)
  pc = dataclasses.replace(e.plan, mode=mode or e.plan.mode,
                           patience=patience or e.plan.patience)
  gen = np.random.default_rng(seed)
  shape = tuple(e.model.voxel_shape)
  vox = lambda *b: (gen.uniform(size=b + shape) > 0.93).astype(np.float32)
  key = rng.stream(seed, "plan")
  rows = []
  base = pc
  # One task (and one batch of tasks per size) for every combination, so that the
  # iteration counts and early stops of different budgets and flags compare.
  start, goal = jax.device_put(vox()), jax.device_put(vox())
  batches = {b: (jax.device_put(vox(b)), jax.device_put(vox(b)))
             for b in map(int, batch_sizes)}
  for n, pc, perf, model, cd, prep in sweep.combinations(e.model, base):
    grad_mode, check = perf.grad_mode, perf.check_every
    count = flops.plan_flops(e.model, n, pc, perf=perf)
    first, times = common.timed(lambda r: planner.plan(model, params, start, goal, n,
                                                       jax.random.fold_in(key, r), pc,
                                                       perf=perf).plan,
                                max(repeats, 20))
    iters = int(planner.plan(model, params, start, goal, n, key, pc, perf=perf).iterations)
    lat = float(np.median(times))
    rows.append({"task": "plan", "config": e.name, "mode": pc.mode, "grad_mode": grad_mode,
                 "budget": plan_config.budget_name(pc), "check_every": check,
                 "compute_dtype": cd, "prepare": prep, "n": n, "tasks": 1,
                 "first_call_s": first, "latency_ms": 1e3 * lat,
                 "latency_std_ms": 1e3 * float(np.std(times)), "iterations": iters,
                 "gflop_per_plan_max": count.max_total / 1e9,
                 "achieved_tflops": count.max_total / lat / 1e12 * iters / pc.max_iterations,
                 "device": jax.devices()[0].device_kind})
    print(json.dumps(rows[-1]), flush=True)
    for b, (starts, goals) in batches.items():
      first, times = common.timed(lambda r: planner.plan_batch(
          model, params, starts, goals, n, jax.random.split(jax.random.fold_in(key, r), b),
          pc, perf=perf).plan, repeats)
      wall = float(np.median(times))
      rows.append({"task": "plan_batch", "config": e.name, "mode": pc.mode,
                   "grad_mode": grad_mode, "budget": plan_config.budget_name(pc),
                   "check_every": check, "compute_dtype": cd, "prepare": prep, "n": n,
                   "tasks": b, "first_call_s": first, "plans_per_s": b / wall,
                   "gflop_per_plan_max": count.max_total / 1e9,
                   "achieved_tflops": b * count.max_total / wall / 1e12,
                   "device": jax.devices()[0].device_kind})
      print(json.dumps(rows[-1]), flush=True)
  return rows
