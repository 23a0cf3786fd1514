"""Kernel launches (``experiments/benchmark.py --task=kernels``).

Launches per training step and per planner iteration, read from the compiled
programs (``emdjax.bench.hlo``); no timing, so no device is needed to compile for an
H100 (``target="h100"``, in the environment of ``scripts/setup_aot_env.sh``). Loops
of unknown trip count (the sampler's candidate search, the planner's early-stopping
search) count one iteration.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from typing import Sequence

import jax
import jax.numpy as jnp

from emdjax import rng
from emdjax.bench import hlo
from emdjax.bench.plan import PlanSweep
from emdjax.bench.train import StepSettings, voxel_config
from emdjax.data import augment, dataset
from emdjax.data import config as data_config
from emdjax.model import emd
from emdjax.plan import config as plan_config
from emdjax.plan import planner
from emdjax.train import trainer


def _top(counter: dict, k: int = 8) -> dict:
  return dict(sorted(counter.items(), key=lambda kv: -kv[1])[:k])


def kernels_task(e, *, target: str, grids: Sequence[str], batch_size: int,
                 mode: str | None, steps: StepSettings, sweep: PlanSweep) -> list[dict]:
  """Kernel launches per training step and per planner iteration, read from the
  compiled programs; no timing, so no device is needed with ``target="h100"``.

  Args:
    e: the experiment (model, training and planner configuration).
    target: "local" (this machine's backend) or "h100" (a deviceless H100 compile;
      a ValueError where JAX's CUDA plugin is missing).
    grids: cloth grid sizes (integers as strings) of the training rows' split.
    batch_size: training batch size.
    mode: planner mode (None: the configuration's).
    steps: the training-step settings swept (``seeds`` unused).
    sweep: the planner settings swept.
  """
  try:
    sharding = hlo.deviceless_gpu_sharding() if target == "h100" else None
  except RuntimeError as err:  # no CUDA plugin here: a usage error that says so
    raise ValueError(str(err)) from err
  device = "H100 (deviceless compile)" if sharding else jax.devices()[0].device_kind
  platform = "cuda" if sharding else None  # the switches perf.resolve gives the target
  rows = []

  def row(program, counts, per, unit, **fields):
    loop = counts.largest_loop()
    r = {"task": "kernels", "program": program, "config": e.name, **fields,
         f"launches_per_{unit}": per, "launches_outside_loops": counts.launches,
         "top_scopes": _top(loop.body.by_scope if loop else counts.by_scope),
         "by_opcode": (loop.body.by_opcode if loop else counts.by_opcode),
         "target": target, "device": device}
    rows.append(r)
    print(json.dumps(r), flush=True)

  for grid in map(int, grids):
    vc = voxel_config(e, grid)
    split = hlo.specs(dataset.Split(
        jax.ShapeDtypeStruct((2000, 4, grid * grid, 3), jnp.float32),
        jax.ShapeDtypeStruct((2000, 3, 6), jnp.float32),
        jax.ShapeDtypeStruct((2000, 3), jnp.int32)), sharding)
    for k, cd, ahead, search, flat, fold in itertools.product(
        map(int, steps.steps_per_call), steps.compute_dtype,
        map(int, steps.sample_ahead), steps.search_values(), steps.flat_values(),
        steps.fold_values()):
      # "auto" as the target's platform resolves it, not this machine's.
      perf = steps.perf(platform, sample_ahead=ahead, fold_biases=fold, steps_per_call=k,
                        candidate_search=search, flat_params=flat)
      if steps.repeats_a_row(perf.flat_params, fold):
        continue
      ac = data_config.AugmentConfig(batch_size=batch_size)
      mc = dataclasses.replace(e.model, compute_dtype=cd)
      tc = e.train
      sample_fn = lambda d, kk, ac=ac, perf=perf: augment.sample_batch(kk, d, vc, ac,
                                                                       perf=perf)
      run = trainer.make_train_steps(mc, tc, sample_fn, k, perf=perf)
      state = hlo.specs(jax.eval_shape(lambda mc=mc, tc=tc: trainer.init_state(mc, tc)),
                        sharding)
      counts = hlo.count(run.lower(state, split).compile().as_text())
      row("train_steps", counts, counts.total() / k, "step", grid=grid, steps_per_call=k,
          compute_dtype=cd, sample_ahead=ahead, flat_params=perf.flat_params,
          fold_biases=fold and perf.flat_params, candidate_search=perf.candidate_search,
          batch_size=ac.batch_size)
  params = hlo.specs(jax.eval_shape(lambda: emd.init(rng.stream(0, "init"), e.model)),
                     sharding)
  voxels = hlo.specs(jax.ShapeDtypeStruct(tuple(e.model.voxel_shape), jnp.float32),
                     sharding)
  key = hlo.specs(jax.eval_shape(lambda: jax.random.key(0)), sharding)
  base = dataclasses.replace(e.plan, mode=mode or e.plan.mode)
  for n, pc, perf, model, cd, prep in sweep.combinations(e.model, base, platform):
    check = perf.check_every
    fn = jax.jit(lambda p, s, g, kk, n=n, pc=pc, perf=perf, model=model:
                 planner.plan(model, p, s, g, n, kk, pc, perf=perf).plan)
    counts = hlo.count(fn.lower(params, voxels, voxels, key).compile().as_text())
    loop = counts.largest_loop()
    # One while iteration runs check_every search iterations (unrolled).
    row("plan", counts, loop.per_iteration() / check, "iteration", n=n,
        mode=pc.mode, budget=plan_config.budget_name(pc), check_every=check,
        grad_mode=perf.grad_mode, compute_dtype=cd, prepare=prep)
  return rows
