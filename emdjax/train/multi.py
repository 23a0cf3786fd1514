"""Several seeds of one configuration trained side by side, over one or more devices.

``train_seeds`` is ``trainer.train`` for S seeds at once. The S training states are
stacked along a leading seed axis, ``jax.vmap`` runs the seeds of one device side by
side, and ``jax.shard_map`` over a 1-D mesh (``emdjax.parallel``) gives each device
its share of the seeds; nothing crosses devices while training (each seed samples
its own batches from its own key stream, and the dataset is replicated). A seed
count the device count does not divide is padded with copies of the last seed,
whose results are dropped.

Each seed stays an ordinary run in its own workdir, indistinguishable from one
trained by ``trainer.train``: the same step function (``trainer.make_train_step``),
the same batch keys (``step_key(stream(seed, "augment"), t)``), the same checkpoint
items and metadata, ``metrics.jsonl`` and ``curves.png``, the same validation,
plateau halving of its own learning rate and validation-best keeping. So a run
started here can be resumed by ``trainer.train`` and the other way round, and
rerunning ``train_seeds`` resumes every run. Runs whose last checkpoints are at
different steps (a kill between two runs' saves) all resume from the oldest one's
step (a newer run's checkpoint of that step is still stored: two are kept), which
redraws exactly the numbers they had.

Numbers: on the CPU the parameters of every seed equal those of its ``trainer.train``
run bit for bit (measured; tests/test_parallel.py asserts it); a batch-mean loss
can differ in the last float32 bit, because XLA vectorises a reduction over a
vmapped batch differently.

A seed whose loss becomes non-finite stops writing (its last good checkpoint kept)
while the others go on; ``TrainingDiverged`` names it once they are done.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from emdjax import parallel
from emdjax import rng
from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.train import checkpoint
from emdjax.train import losses as losses_lib
from emdjax.train import trainer
from emdjax.train.config import TrainConfig


def make_multi_train_steps(model_config: ModelConfig, train_config: TrainConfig,
                           sample_fn: Callable, num_steps: int,
                           mesh: jax.sharding.Mesh) -> Callable:
  """Jitted ``steps(states, keys, data) -> (states, losses)`` for stacked seeds.

  Cached: the fields of ``train_config`` that only schedule a run (seed, number
  of steps, logging, checkpointing, steps per call) do not make a new program, so a
  resumed or longer run, or another set of seeds, reuses the compiled one.

  Args:
    model_config, train_config: the configuration (its seed is not used: each seed's
      batch key stream is an argument).
    sample_fn: ``sample_fn(data, key) -> batch``, as in ``trainer.train``.
    num_steps: steps per call (static).
    mesh: 1-D mesh; the seed axis is split over it.

  Returns:
    ``steps``: ``states`` a ``TrainState`` with a leading seed axis S (a multiple of
    the mesh size; donated), ``keys`` [S] the seeds' "augment" stream keys, ``data``
    the replicated pytree ``sample_fn`` samples from. ``losses`` maps each loss
    name to [S, num_steps].
  """
  schedule_free = dataclasses.replace(train_config, seed=0, num_steps=1, log_every=1,
                                      checkpoint_every=1, steps_per_call=1)
  return _multi_train_steps(model_config, schedule_free, sample_fn, num_steps, mesh)


@functools.lru_cache(maxsize=32)
def _multi_train_steps(model_config, train_config, sample_fn, num_steps, mesh):
  # scan_unroll: newer TrainConfigs only; it changes speed, not numbers.
  unroll = min(getattr(train_config, "scan_unroll", 1), num_steps)

  def one(state, k_augment, data):
    def steps(state, data, step):
      def body(state, _):
        return step(state, sample_fn(data, rng.step_key(k_augment, state.step)))
      return jax.lax.scan(body, state, None, length=num_steps, unroll=unroll)

    # Each seed's parameters flat, as trainer.make_train_steps carries them.
    return trainer.run_steps(steps, state, data, model_config, train_config)

  seeds = P(mesh.axis_names[0])
  # check_vma=False: the sampler's while loops start from constants that shard_map's
  # type check counts as replicated and end varying per device (a TypeError with
  # the paper's sampler); no collective is used, so the check guards nothing here.
  sharded = jax.shard_map(jax.vmap(one, in_axes=(0, 0, None)), mesh=mesh,
                          in_specs=(seeds, seeds, P()), out_specs=(seeds, seeds),
                          check_vma=False)
  return jax.jit(sharded, donate_argnums=0)


class _Examples(NamedTuple):
  """Validation examples on one device (what ``trainer.make_evaluate`` reads)."""

  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


@dataclasses.dataclass
class _Run:
  """Host-side bookkeeping of one seed's run (as ``trainer.train`` keeps it)."""

  experiment: Any
  workdir: str
  config: dict[str, Any]
  meta: dict[str, Any]
  log: Any = None
  learning_rate: float = 0.0
  diverged: str | None = None
  sums: dict[str, float] = dataclasses.field(default_factory=dict)


def _stack(trees: Sequence[Any]) -> Any:
  # On the host: restored states may sit on different devices.
  return jax.tree.map(lambda *x: np.stack(jax.device_get(x)), *trees)


def _row(x: jax.Array, i: int) -> jax.Array:
  """Row ``i`` of a leading-axis-sharded array, on the device that holds it."""
  for shard in x.addressable_shards:
    rows = range(*shard.index[0].indices(x.shape[0]))
    if i in rows:
      return shard.data[i - rows.start]
  raise ValueError(f"row {i} is not on a local device")


def _learning_rates(states: trainer.TrainState) -> np.ndarray:
  return np.array(jax.device_get(states.opt_state.hyperparams["learning_rate"]))


def _with_learning_rates(states: trainer.TrainState, values: np.ndarray,
                         mesh: jax.sharding.Mesh) -> trainer.TrainState:
  old = states.opt_state.hyperparams["learning_rate"]
  new = jax.device_put(np.asarray(values, old.dtype), parallel.batch_sharding(mesh))
  hyper = {**states.opt_state.hyperparams, "learning_rate": new}
  return states._replace(opt_state=states.opt_state._replace(hyperparams=hyper))


def _check_args(seeds, workdirs) -> tuple[list[int], list[str]]:
  seeds = list(seeds)
  workdirs = [str(w) for w in workdirs]
  if not seeds:
    raise ValueError("seeds must hold at least one seed")
  if any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0 for s in seeds):
    raise ValueError(f"seeds must be integers >= 0, got {seeds}")
  if len(set(seeds)) != len(seeds):
    raise ValueError(f"seeds must not repeat, got {seeds}")
  if len(workdirs) != len(seeds):
    raise ValueError(f"workdirs must give one directory per seed: {len(seeds)} seeds, "
                     f"{len(workdirs)} workdirs")
  if len({os.path.abspath(w) for w in workdirs}) != len(workdirs):
    raise ValueError(f"workdirs must be distinct, got {workdirs}")
  return [int(s) for s in seeds], workdirs


def _resume_step(workdirs: list[str]) -> int:
  """The step every run can resume from: the oldest run's newest checkpoint."""
  latest = [max(checkpoint.steps(w, "last"), default=0) for w in workdirs]
  target = min(latest)
  for w, last in zip(workdirs, latest):
    # Rewinding a newer run is only allowed to a step it still stores: a fresh seed
    # next to finished runs must not wipe them.
    if last != target and target not in checkpoint.steps(w, "last"):
      raise ValueError(
          f"workdirs hold runs at different steps ({dict(zip(workdirs, latest))}) and "
          f"{w} does not store step {target}; train the runs to one step with "
          f"trainer.train (or train_seeds on them alone) first")
  return target


def _open_run(experiment, workdir: str, step: int) -> tuple[_Run, trainer.TrainState]:
  """A run's state at ``step`` (0: fresh) and its bookkeeping; newer files dropped."""
  mc, tc = experiment.model, experiment.train
  os.makedirs(workdir, exist_ok=True)
  config = trainer.config_dict(experiment)
  state = trainer.init_state(mc, tc)
  meta = {"best_val_loss_s": None, "best_step": None, "plateau": 0}
  if checkpoint.steps(workdir, "last"):
    stored = checkpoint.load_metadata(workdir, "last")
    trainer.check_resumable(stored.get("config", {}), config, workdir)
  if step:
    abstract = jax.eval_shape(lambda: state)
    items, stored = checkpoint.restore(
        workdir, "last", {"params": abstract.params,
                          "train_state": {"step": abstract.step,
                                          "opt_state": abstract.opt_state}}, step)
    emd.check_params(items["params"], mc)
    state = trainer.TrainState(items["train_state"]["step"], items["params"],
                               items["train_state"]["opt_state"])
    meta = {k: stored[k] for k in meta}
  for kind in checkpoint.KINDS:
    checkpoint.delete_after(workdir, kind, step)
  run = _Run(experiment, workdir, config, meta)
  run.log = trainer.MetricsLog(workdir, step if step else None)
  run.learning_rate = trainer.learning_rate(state)
  return run, state


def _metadata(run: _Run, step: int) -> dict[str, Any]:
  tc = run.experiment.train
  return {"experiment": run.experiment.name, "config": run.config, "seed": tc.seed,
          "step": step, "learning_rate": run.learning_rate, **run.meta,
          "versions": checkpoint.versions()}


def train_seeds(experiment, seeds: Sequence[int], sample_fn: Callable, data: Any, val: Any,
                workdirs: Sequence[str], *,
                devices: Sequence[jax.Device] | jax.sharding.Mesh | None = None,
                progress: bool = True) -> list[dict[str, Any]]:
  """Trains ``experiment`` once per seed, side by side, each run in its own workdir.

  Args:
    experiment: the configuration; ``experiment.train.seed`` is replaced by each seed.
    seeds: distinct integer seeds.
    sample_fn: ``sample_fn(data, key) -> batch``, as in ``trainer.train``.
    data: the pytree ``sample_fn`` samples from (replicated on every device).
    val: validation examples (``s_before``, ``action``, ``s_after``), as in
      ``trainer.train``.
    workdirs: one run directory per seed (resumed when they hold checkpoints).
    devices: devices, a 1-D mesh, or None for every local device; the seed axis is
      split over them.
    progress: show a tqdm progress bar.

  Returns:
    One ``trainer.train`` summary per seed, in order (``steps_per_s`` counts the
    steps of one run).

  Raises:
    ValueError: bad seeds, workdirs or devices, or a workdir holding another
      configuration (as ``trainer.train``).
    TrainingDiverged: some seed's loss became non-finite (the others finished).
  """
  import tqdm  # pylint: disable=g-import-not-at-top
  seeds, workdirs = _check_args(seeds, workdirs)
  mesh = parallel.as_mesh(devices)
  mc, tc = experiment.model, experiment.train
  experiments = [dataclasses.replace(experiment, train=dataclasses.replace(tc, seed=s))
                 for s in seeds]
  names = losses_lib.loss_names(tc)

  step = _resume_step(workdirs)
  opened = [_open_run(e, w, step) for e, w in zip(experiments, workdirs)]
  runs = [r for r, _ in opened]
  count = len(runs)
  (states, keys), _ = parallel.pad_to_multiple(
      (_stack([s for _, s in opened]), jnp.stack([rng.stream(s, "augment") for s in seeds])),
      mesh.size)
  states, keys = parallel.shard_leading((states, keys), mesh)
  data = jax.device_put(data, parallel.replicated(mesh))
  evaluate = trainer.make_evaluate(mc, tc.eval_batch_size)
  val_on = {}  # device -> that device's copy of the validation set

  def evaluate_all(states) -> list[float]:
    # Each run is evaluated on its own device; all are dispatched before any is read.
    pending = []
    for i, run in enumerate(runs):
      params = jax.tree.map(lambda x, i=i: _row(x, i), states.params)
      device = jax.tree.leaves(params)[0].devices().pop()
      if device not in val_on:
        val_on[device] = _Examples(*jax.device_put(
            (val.s_before, val.action, val.s_after), device))
      pending.append(None if run.diverged else evaluate(params, val_on[device]))
    return [math.nan if v is None else float(v) for v in pending]

  def save(states, kind: str, runs_to_save: list[int]) -> None:
    for i in runs_to_save:
      run = runs[i]
      # Written from the first device, as a one-device run writes it: orbax records
      # the arrays' devices, and trainer.train must be able to restore the run.
      tree = jax.device_put(jax.tree.map(lambda x, i=i: _row(x, i), states),
                            jax.local_devices()[0])
      items = {"params": tree.params}
      if kind == "last":
        items["train_state"] = {"step": tree.step, "opt_state": tree.opt_state}
      checkpoint.save(run.workdir, kind, step, items, _metadata(run, step))

  runners: dict[int, Callable] = {}
  start_step, start_time = step, time.perf_counter()
  counted, last_log_time = 0, start_time
  bar = tqdm.tqdm(total=tc.num_steps, initial=step, unit="step", disable=not progress,
                  dynamic_ncols=True, desc=f"{experiment.name} x{count}")
  try:
    while step < tc.num_steps:
      n = min(tc.steps_per_call, tc.num_steps - step,
              *(every - step % every for every in (tc.log_every, tc.eval_every,
                                                   tc.checkpoint_every)))
      if n not in runners:
        runners[n] = make_multi_train_steps(mc, tc, sample_fn, n, mesh)
      states, step_losses = runners[n](states, keys, data)
      step_losses = jax.device_get(step_losses)
      for i, run in enumerate(runs):
        if run.diverged:
          continue
        bad = [k for k, x in step_losses.items() if not np.all(np.isfinite(x[i]))]
        if bad:
          first = min(int(np.argmax(~np.isfinite(step_losses[k][i]))) for k in bad)
          good = checkpoint.steps(run.workdir, "last")
          run.diverged = (
              f"{'/'.join(bad)} became non-finite at step {step + first + 1} (seed "
              f"{seeds[i]}); last good checkpoint: " +
              (f"step {good[-1]} in {run.workdir}/checkpoints/last" if good else "none"))
          continue
        for k, x in step_losses.items():
          run.sums[k] = run.sums.get(k, 0.0) + float(np.sum(x[i], dtype=np.float64))
      step += n
      counted += n
      bar.update(n)
      live = [i for i, r in enumerate(runs) if not r.diverged]

      if step % tc.log_every == 0 or step == tc.num_steps:
        now = time.perf_counter()
        for i in live:
          run = runs[i]
          run.log.write({"step": step, **{k: v / counted for k, v in run.sums.items()},
                         "learning_rate": run.learning_rate,
                         "steps_per_s": counted / max(now - last_log_time, 1e-9)})
          run.sums = {}
        counted, last_log_time = 0, now

      if step % tc.eval_every == 0:
        improved = []
        lrs = _learning_rates(states)
        for i, val_loss in enumerate(evaluate_all(states)):
          run = runs[i]
          if run.diverged:
            continue
          if not math.isfinite(val_loss):
            run.diverged = (f"validation loss_s is {val_loss} at step {step} (seed "
                            f"{seeds[i]}); stopped without saving it")
            continue
          meta = run.meta
          if meta["best_val_loss_s"] is None or val_loss < meta["best_val_loss_s"]:
            meta.update(best_val_loss_s=val_loss, best_step=step, plateau=0)
            improved.append(i)
          else:
            meta["plateau"] += 1
            if meta["plateau"] >= tc.patience:
              lrs[i] = run.learning_rate * tc.lr_decay
              meta["plateau"] = 0
          run.log.write({"step": step, "val_loss_s": val_loss,
                         "best_val_loss_s": meta["best_val_loss_s"],
                         "plateau": meta["plateau"], "learning_rate": float(lrs[i])})
        # lrs keeps the state's dtype, so each rate is rounded as trainer's
        # set_learning_rate rounds it.
        states = _with_learning_rates(states, lrs, mesh)
        for i, run in enumerate(runs):
          run.learning_rate = float(lrs[i])
        save(states, "best", improved)
        for i in live:
          if not runs[i].diverged:
            runs[i].log.plot(os.path.join(runs[i].workdir, "curves.png"))

      if step % tc.checkpoint_every == 0 or step == tc.num_steps:
        save(states, "last", [i for i, r in enumerate(runs) if not r.diverged])
  finally:
    bar.close()
    for run in runs:
      if run.log.records:
        run.log.plot(os.path.join(run.workdir, "curves.png"))
  diverged = [r.diverged for r in runs if r.diverged]
  if diverged:
    raise trainer.TrainingDiverged("; ".join(diverged))
  elapsed = time.perf_counter() - start_time
  return [{"step": step, "learning_rate": run.learning_rate,
           "best_val_loss_s": run.meta["best_val_loss_s"], "best_step": run.meta["best_step"],
           "steps_per_s": (step - start_step) / max(elapsed, 1e-9), "losses": names,
           "stopped_early": step < tc.num_steps}
          for run in runs]


def train_seeds_on_dataset(experiment, seeds: Sequence[int], data_dir: str,
                           workdirs: Sequence[str], augment_config: Any = None, *,
                           devices: Sequence[jax.Device] | jax.sharding.Mesh | None = None,
                           progress: bool = True) -> list[dict[str, Any]]:
  """``train_seeds`` on a generated dataset, as ``trainer.train_on_dataset`` does one.

  Args:
    experiment, seeds, workdirs, devices, progress: as in ``train_seeds``.
    data_dir: a dataset written by ``emdjax.sim.generate``.
    augment_config: ``emdjax.data.config.AugmentConfig`` (default: the paper's).

  Returns:
    One summary per seed, each with ``num_val`` (validation examples) added.
  """
  inputs = trainer.dataset_inputs(experiment, data_dir, augment_config)
  summaries = train_seeds(inputs.experiment, seeds, inputs.sample_fn, inputs.train_split,
                          inputs.val, workdirs, devices=devices, progress=progress)
  return [{**s, "num_val": inputs.num_val} for s in summaries]


__all__ = ["make_multi_train_steps", "train_seeds", "train_seeds_on_dataset"]
