"""Training speed (``experiments/benchmark.py --task=train`` and ``--task=train_parts``).

``train_task``: training steps/s, sampling from a device-resident synthetic split
inside the jitted scan, for every combination of the step settings
(``StepSettings``), beside the batch sampler's time alone and the paper-scale
schedule's projected wall time. ``train_parts_task``: where a step's time goes, each
module's forward and backward pass (float32 and bfloat16), the sampler, the gradient
computation and whole steps.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from emdjax import parallel, rng
from emdjax import perf as perf_lib
from emdjax.bench import common
from emdjax.data import augment, voxel
from emdjax.data import config as data_config
from emdjax.model import emd
from emdjax.sim.config import SimConfig
from emdjax.train import losses, multi, trainer

# Steps of the paper's training schedule (its projected wall time is a row's column).
PAPER_STEPS = 1_250_000


@dataclasses.dataclass(frozen=True)
class StepSettings:
  """The training-step settings a benchmark sweeps, one row per combination.

  Values as the launcher's list flags give them (strings), parsed where the rows are
  made. ``flat_params``: "0", "1" or "auto" (``perf.resolve``'s for the platform);
  ``candidate_search``: "loop", "all" or "auto"; ``fold_biases``: "0" or "1";
  ``seeds``: seeds trained side by side (1: ``trainer``'s own step).
  """

  steps_per_call: Sequence[str]
  compute_dtype: Sequence[str]
  sample_ahead: Sequence[str]
  candidate_search: Sequence[str]
  flat_params: Sequence[str]
  fold_biases: Sequence[str]
  seeds: Sequence[str]

  def flat_values(self) -> list[bool | None]:
    """``flat_params`` as PerfConfig.flat_params values (None: "auto")."""
    values = []
    for f in self.flat_params:
      if f not in ("0", "1", "auto"):
        raise ValueError(f"--flat_params values must be 0, 1 or auto, got {f!r}")
      values.append(None if f == "auto" else f == "1")
    return values

  def search_values(self) -> list[str | None]:
    """``candidate_search`` as PerfConfig.candidate_search values (None: "auto")."""
    if any(s not in perf_lib.CANDIDATE_SEARCHES + ("auto",) for s in self.candidate_search):
      raise ValueError(f"--candidate_search values must be loop, all or auto, got "
                       f"{self.candidate_search}")
    return [None if s == "auto" else s for s in self.candidate_search]

  def perf(self, platform: str | None = None, **values) -> perf_lib.PerfConfig:
    """``perf.resolve(platform)`` with the given fields, those that are None left to
    it ("auto")."""
    return perf_lib.resolve(platform, **{k: x for k, x in values.items() if x is not None})

  def fold_values(self) -> list[bool]:
    """``fold_biases`` as PerfConfig.fold_biases values."""
    if any(f not in ("0", "1") for f in self.fold_biases):
      raise ValueError(f"--fold_biases values must be 0 or 1, got {self.fold_biases}")
    return [f == "1" for f in self.fold_biases]

  def repeats_a_row(self, flat: bool, fold: bool) -> bool:
    """Whether a row with resolved ``flat_params`` and this ``fold_biases`` value is the
    same program as an earlier one: fold_biases acts only with flat_params, so the
    tree runs once (with the first ``fold_biases`` value)."""
    return not flat and fold != self.fold_values()[0]


def voxel_config(e, grid: int):
  """``e``'s voxel config with the subdivision of a ``grid`` x ``grid`` cloth."""
  return dataclasses.replace(e.voxel, subdivide=voxel.subdivision_for(
      SimConfig(grid=grid).spacing, e.voxel))


def train_task(e, *, grids: Sequence[str], batch_size: int, seed: int, repeats: int,
               steps: StepSettings) -> list[dict]:
  """Train steps/s (sampling from a device-resident split inside the jitted scan) and
  batch-sampling time alone; the paper-scale schedule's projected wall time.

  Args:
    e: the experiment (model and training configuration).
    grids: cloth grid sizes (integers as strings) of the synthetic split.
    batch_size: training batch size.
    seed: of the split, the sampler's key and the parameters.
    repeats: timed calls after the first (the row has their median).
    steps: the settings swept.
  """
  rows = []
  for grid in map(int, grids):
    vc = voxel_config(e, grid)
    split = common.synthetic_split(grid, 2000, seed)
    sample = jax.jit(augment.sample_batch, static_argnums=(2, 3), static_argnames="perf")
    key = jax.random.key(seed)
    ac = data_config.AugmentConfig(batch_size=batch_size)
    sample_ms = {}  # the sampler alone, once per candidate search
    for s in steps.search_values():
      search = steps.perf(candidate_search=s).candidate_search
      if search not in sample_ms:
        _, times_s = common.timed(
            lambda r, search=search: sample(jax.random.fold_in(key, r), split, vc, ac,
                                            perf=perf_lib.resolve(candidate_search=search)),
            max(repeats, 20))
        sample_ms[search] = 1e3 * float(np.median(times_s))
    for k, seeds, cd, ahead, search, flat, fold in itertools.product(
        map(int, steps.steps_per_call), map(int, steps.seeds),
        steps.compute_dtype, map(int, steps.sample_ahead), steps.search_values(),
        steps.flat_values(), steps.fold_values()):
      mc = dataclasses.replace(e.model, compute_dtype=cd)
      tc = e.train
      perf = steps.perf(sample_ahead=ahead, candidate_search=search, flat_params=flat,
                        fold_biases=fold, steps_per_call=k)
      if steps.repeats_a_row(perf.flat_params, fold):  # the row says what ran
        continue
      sample_fn = lambda d, kk, perf=perf: augment.sample_batch(kk, d, vc, ac, perf=perf)
      if seeds == 1:
        run = trainer.make_train_steps(mc, tc, sample_fn, k, perf=perf)
        state = [trainer.init_state(mc, tc)]

        def call(_, run=run, state=state):
          state[0], out = run(state[0], split)
          return out
      else:  # S seeds side by side (vmap), as emdjax.train.multi.train_seeds runs them
        mesh = parallel.make_mesh(jax.devices()[:1])
        run = multi.make_multi_train_steps(mc, tc, sample_fn, k, mesh, perf=perf)
        one = trainer.init_state(mc, tc)
        # Placed as train_seeds places them: inputs with the shardings the outputs
        # get, or the second call compiles again (measured: a 5x slower "step").
        stacked, keys = parallel.shard_leading(
            (jax.tree.map(lambda x: jnp.stack([x] * seeds), one),
             jnp.stack([rng.stream(i, "augment") for i in range(seeds)])), mesh)
        state = [stacked]
        data = jax.device_put(split, parallel.replicated(mesh))

        def call(_, run=run, state=state, keys=keys, data=data):
          state[0], out = run(state[0], keys, data)
          return out

      first, times = common.timed(call, repeats)
      per_step = float(np.median(times)) / k
      row = {"task": "train", "config": e.name, "grid": grid, "batch_size": ac.batch_size,
             "steps_per_call": k, "compute_dtype": cd, "seeds": seeds,
             "sample_ahead": ahead, "flat_params": perf.flat_params,
             "fold_biases": perf.fold_biases and perf.flat_params,
             "candidate_search": perf.candidate_search, "first_call_s": first,
             "steps_per_s": 1.0 / per_step, "seed_steps_per_s": seeds / per_step,
             "paper_schedule_min": PAPER_STEPS * per_step / 60,
             "sample_batch_ms": sample_ms[perf.candidate_search],
             "device": jax.devices()[0].device_kind, **common.peak_memory()}
      rows.append(row)
      print(json.dumps(row), flush=True)
  return rows


def train_parts_task(e, *, grid: int, batch_size: int, seed: int, repeats: int,
                     calls: int, steps: StepSettings) -> list[dict]:
  """Where a training step's time goes: each module's forward + backward (f32 and
  bf16), the sampler, the whole gradient computation, and whole steps; per
  compute_dtype.

  Args:
    e: the experiment (model and training configuration).
    grid: cloth grid size of the synthetic split.
    batch_size: training batch size.
    seed: of the split, the sampler's key and the parameters.
    repeats: timed calls after the first (at least 3).
    calls: chained calls per timing of a part.
    steps: ``compute_dtype`` and ``sample_ahead`` are swept (the other switches:
      ``perf.resolve``'s for the platform).
  """
  vc = voxel_config(e, grid)
  ac = data_config.AugmentConfig(batch_size=batch_size)
  split = common.synthetic_split(grid, 2000, seed)
  key = jax.random.key(seed)
  batch = jax.jit(augment.sample_batch, static_argnums=(2, 3))(key, split, vc, ac)
  params = emd.init(rng.stream(seed, "init"), e.model)
  k, reps = calls, max(repeats, 3)
  device = jax.devices()[0].device_kind
  rows = []

  def add(part, ms, **extra):
    rows.append({"task": "train_parts", "part": part, "ms": ms, "batch_size": ac.batch_size,
                 "device": device, **extra})
    print(json.dumps(rows[-1]), flush=True)

  add("sample_batch", common.per_call_ms(
      lambda kk: augment.sample_batch(jax.random.wrap_key_data(kk.astype(jnp.uint32)), split,
                                      vc, ac),
      (jax.random.key_data(key).astype(jnp.float32),), k, reps))
  vg = lambda f: jax.grad(lambda *a: jnp.sum(f(*a)), argnums=(0, 1))
  names = losses.loss_names(e.train)
  # Whole steps first (they decide the training settings), then the parts.
  for cd, ahead in itertools.product(steps.compute_dtype,
                                     [int(a) for a in steps.sample_ahead]):
    mc = dataclasses.replace(e.model, compute_dtype=cd)
    tc = e.train
    perf = perf_lib.resolve(sample_ahead=ahead)
    run = trainer.make_train_steps(
        mc, tc, lambda d, kk, perf=perf: augment.sample_batch(kk, d, vc, ac, perf=perf), 200,
        perf=perf)
    state = [trainer.init_state(mc, tc)]

    def call(_, run=run, state=state):
      state[0], out = run(state[0], split)
      return out

    first, times = common.timed(call, reps)
    add("train step (sampling + grads + update)", 1e3 * float(np.median(times)) / 200,
        sample_ahead=ahead, compute_dtype=cd, first_call_s=first)
  for cd in steps.compute_dtype:
    mc = dataclasses.replace(e.model, compute_dtype=cd)
    enc = lambda p, s, mc=mc: jax.vmap(emd.encode, (None, 0, None))(p, s, mc)
    man = lambda p, c, a, mc=mc: jax.vmap(emd.manipulate, (None, 0, 0, None))(p, c, a, mc)
    c = enc(params, batch.s_before)
    # dtype: of every array (parameters and inputs cast: all of it runs in bfloat16);
    # compute_dtype: the model's own path (float32 arrays, bfloat16 product operands).
    for dtype in (jnp.float32, jnp.bfloat16) if cd == "float32" else (jnp.float32,):
      cast = lambda t, dtype=dtype: jax.tree.map(lambda x: x.astype(dtype), t)
      p, sb, cc, act = cast(params), cast(batch.s_before), cast(c), cast(batch.action)
      tag = {"dtype": jnp.dtype(dtype).name, "compute_dtype": cd}
      add("encoder fwd", common.per_call_ms(enc, (p, sb), k, reps), **tag)
      add("encoder fwd+bwd", common.per_call_ms(vg(enc), (p, sb), k, reps), **tag)
      sb2 = jnp.concatenate([sb, sb])
      add("encoder fwd+bwd, 2x batch", common.per_call_ms(vg(enc), (p, sb2), k, reps),
          **tag)
      add("manipulator fwd+bwd", common.per_call_ms(vg(man), (p, cc, act), k, reps), **tag)
      for mode in ("transpose", "resize"):
        mcm = dataclasses.replace(mc, upsample=mode)
        dm = lambda p, c, mcm=mcm: jax.vmap(emd.decode, (None, 0, None))(p, c, mcm)
        add(f"decoder fwd+bwd ({mode})", common.per_call_ms(vg(dm), (p, cc), k, reps),
            **tag)
    add("loss_grads (all losses)", common.per_call_ms(
        lambda p, b, mc=mc: losses.loss_grads(p, b, mc, names)[1], (params, batch), k, reps),
        compute_dtype=cd)
  return rows
