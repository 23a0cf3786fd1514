"""The training loop of the EM*D net (paper, Training): one seed, or several side by side.

``train_seeds`` trains one configuration once per seed, each run in its own workdir;
``trainer.train`` is its case of one seed on one device. For every run:

- Steps run ``PerfConfig.steps_per_call`` at a time inside one jitted ``lax.scan``
  that also samples the batches (``sample_fn(data, key)``), with the states' buffers
  donated. The batch key of step ``t`` of seed ``s`` is
  ``rng.step_key(rng.stream(s, "augment"), t)``, so the numbers do not depend on how
  steps are grouped into calls, and a resumed run repeats the uninterrupted one.
- Every ``eval_every`` steps ``loss_s`` is evaluated on the whole validation set (in
  fixed-size chunks: one compilation). A strictly lower value is a new best: its
  parameters are saved as the validation-best checkpoint. After ``patience``
  evaluations in a row without a new best at the same learning rate, the run's rate
  is multiplied by ``lr_decay`` and the counter restarts. The rate lives in the
  optimizer state, so changing it does not recompile.
- Metrics go to ``workdir/metrics.jsonl`` and ``workdir/curves.png``; a tqdm bar
  shows steps/s and the latest losses (means over the runs).
- ``time_limit_s`` ends the call cleanly after the jitted call that passes it:
  validated, checkpointed, resumable.
- A run whose loss becomes non-finite stops writing (nothing after its last good
  checkpoint is written) while the others go on; the loop ends once every run has
  stopped, and ``TrainingDiverged`` names the stopped runs.

Placement: one seed on one device steps its state as it is, with
``trainer.make_train_steps``. Otherwise the S training states are stacked along a
leading seed axis, ``jax.vmap`` runs the seeds of one device side by side, and
``jax.shard_map`` over a 1-D mesh (``emdjax.parallel``) gives each device its share of
the seeds (``make_multi_train_steps``); nothing crosses devices while training (each
seed samples its own batches from its own key stream, and the dataset is
replicated). A seed count the device count does not divide is padded with copies of
the last seed, whose results are dropped.

Each seed's run is the same whichever placement trained it: the same step function,
the same batch keys, the same checkpoint items and metadata (written from the first
local device), ``metrics.jsonl`` and ``curves.png``. So a run started with several
seeds can be resumed alone (``trainer.train``) and the other way round, and rerunning
``train_seeds`` resumes every run. Runs whose last checkpoints are at different steps
(a kill between two runs' saves) all resume from the oldest one's step (a newer
run's checkpoint of that step is still stored: two are kept), which redraws exactly
the numbers they had.

Numbers: on the CPU the parameters of every seed trained side by side equal those of
its run alone bit for bit (measured; tests/test_parallel.py asserts it); a batch-mean
loss can differ in the last float32 bit, because XLA vectorises a reduction over a
vmapped batch differently.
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
from emdjax import perf as perf_lib
from emdjax import rng
from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.train import checkpoint
from emdjax.train import losses as losses_lib
from emdjax.train import trainer
from emdjax.train.config import TrainConfig


def make_multi_train_steps(model_config: ModelConfig, train_config: TrainConfig,
                           sample_fn: Callable, num_steps: int,
                           mesh: jax.sharding.Mesh, *,
                           perf: perf_lib.PerfConfig | None = None) -> Callable:
  """Jitted ``steps(states, keys, data) -> (states, losses)`` for stacked seeds.

  Cached: the fields of ``train_config`` and ``perf`` that only schedule a run (seed,
  number of steps, logging, checkpointing, steps per call, validation chunk) do not
  make a new program, so a resumed or longer run, or another set of seeds, reuses the
  compiled one.

  Args:
    model_config, train_config: the configuration (its seed is not used: each seed's
      batch key stream is an argument).
    sample_fn: ``sample_fn(data, key) -> batch``, as in ``trainer.train``.
    num_steps: steps per call (static).
    mesh: 1-D mesh; the seed axis is split over it.
    perf: as in ``trainer.make_train_steps`` (None: ``perf.resolve()``).

  Returns:
    ``steps``: ``states`` a ``TrainState`` with a leading seed axis S (a multiple of
    the mesh size; donated), ``keys`` [S] the seeds' "augment" stream keys, ``data``
    the replicated pytree ``sample_fn`` samples from. ``losses`` maps each loss
    name to [S, num_steps].
  """
  schedule_free = dataclasses.replace(train_config, seed=0, num_steps=1, log_every=1,
                                      checkpoint_every=1)
  program_perf = dataclasses.replace(perf_lib.or_resolve(perf), steps_per_call=1,
                                     eval_batch_size=1)
  return _multi_train_steps(model_config, schedule_free, sample_fn, num_steps, mesh,
                            program_perf)


@functools.lru_cache(maxsize=32)
def _multi_train_steps(model_config, train_config, sample_fn, num_steps, mesh, perf):
  def one(state, k_augment, data):
    body = trainer.steps_body(sample_fn, num_steps, k_augment, perf=perf)
    # Each seed's parameters flat, as trainer.make_train_steps carries them.
    return trainer.run_steps(body, state, data, model_config, train_config, perf=perf)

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
  """Host-side bookkeeping of one seed's run."""

  experiment: Any
  workdir: str
  config: dict[str, Any]
  meta: dict[str, Any]
  log: Any = None
  learning_rate: float = 0.0
  diverged: str | None = None
  sums: dict[str, float] = dataclasses.field(default_factory=dict)


class _Placement(NamedTuple):
  """The runs' training states on the devices and how the loop steps and reads them."""

  states: Any  # one TrainState, or the TrainStates stacked along a seed axis
  make_steps: Callable[[int], Callable]  # n -> (states -> (states, {name: [.., n]}))
  row: Callable[[Any, int], Any]  # (a tree of states' form, i) -> run i's, on its device


def _stack(trees: Sequence[Any]) -> Any:
  # On the host: restored states may sit on different devices.
  return jax.tree.map(lambda *x: np.stack(jax.device_get(x)), *trees)


def _row(x: jax.Array, i: int) -> jax.Array:
  """Row ``i`` of a leading-axis-sharded array, on the device that holds it."""
  for shard in x.addressable_shards:
    rows = range(*shard.index[0].indices(x.shape[0]))
    if i in rows:
      # Placed explicitly: a row indexed out of the shard of an array on a one-device
      # mesh reports no device (jax 0.10).
      return jax.device_put(shard.data[i - rows.start], shard.device)
  raise ValueError(f"row {i} is not on a local device")


def _place(states: list[trainer.TrainState], seeds: list[int], sample_fn: Callable,
           data: Any, model_config: ModelConfig, train_config: TrainConfig,
           mesh: jax.sharding.Mesh, perf: perf_lib.PerfConfig) -> _Placement:
  """The runs' states and ``data`` on ``mesh``, with their programs.

  One run on one device: its state as it is, stepped by ``trainer.make_train_steps``
  (``train_config`` carries the run's seed). Otherwise: stacked, padded to a multiple
  of the mesh size, split over it and stepped by ``make_multi_train_steps``.
  """
  if len(states) == 1 and mesh.size == 1:
    state, data = jax.device_put((states[0], data), mesh.devices.flat[0])

    def make_one(n: int) -> Callable:
      steps = trainer.make_train_steps(model_config, train_config, sample_fn, n, perf=perf)
      return lambda state: steps(state, data)

    return _Placement(state, make_one, lambda tree, i: tree)
  keys = jnp.stack([rng.stream(s, "augment") for s in seeds])
  (stacked, keys), _ = parallel.pad_to_multiple((_stack(states), keys), mesh.size)
  stacked, keys = parallel.shard_leading((stacked, keys), mesh)
  data = jax.device_put(data, parallel.replicated(mesh))

  def make_stacked(n: int) -> Callable:
    steps = make_multi_train_steps(model_config, train_config, sample_fn, n, mesh, perf=perf)
    return lambda states: steps(states, keys, data)

  return _Placement(stacked, make_stacked,
                    lambda tree, i: jax.tree.map(lambda x: _row(x, i), tree))


def _learning_rates(states: trainer.TrainState) -> np.ndarray:
  """The rates of the states' rows (one: [1]), as stored (float32)."""
  return np.array(jax.device_get(states.opt_state.hyperparams["learning_rate"])).reshape(-1)


def _with_learning_rates(states: trainer.TrainState, values: np.ndarray) -> trainer.TrainState:
  """``states`` with these rates (``_learning_rates``' form), placed as the current ones."""
  current = states.opt_state.hyperparams["learning_rate"]
  new = jax.device_put(np.asarray(values, current.dtype).reshape(current.shape),
                       current.sharding)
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
  """A run's state at ``step`` (0: fresh) and its bookkeeping; newer files dropped.

  Raises:
    ValueError: ``workdir`` holds a checkpoint of another configuration
      (``trainer.check_resumable``), or a corrupt one.
  """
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


def _mean(records: list[dict[str, Any]], key: str, spec: str) -> str:
  return format(float(np.mean([r[key] for r in records])), spec)


def train_seeds(experiment, seeds: Sequence[int], sample_fn: Callable, data: Any, val: Any,
                workdirs: Sequence[str], *,
                devices: Sequence[jax.Device] | jax.sharding.Mesh | None = None,
                progress: bool = True,
                time_limit_s: float | None = None,
                perf: perf_lib.PerfConfig | None = None) -> list[dict[str, Any]]:
  """Trains ``experiment`` once per seed, side by side, each run in its own workdir.

  Args:
    experiment: the configuration; ``experiment.train.seed`` is replaced by each seed.
    seeds: distinct integer seeds.
    sample_fn: ``sample_fn(data, key) -> batch`` with ``s_before`` [B, X, Y, Z],
      ``action`` [B, A], ``s_after`` [B, X, Y, Z]; jittable (it runs inside the
      step), e.g. ``lambda split, key: augment.sample_batch(key, split, voxel_cfg,
      augment_cfg)``.
    data: the pytree ``sample_fn`` samples from (put on every device once).
    val: the validation examples, an object with ``s_before`` [N, X, Y, Z],
      ``action`` [N, A], ``s_after`` [N, X, Y, Z].
    workdirs: one run directory per seed (checkpoints, metrics.jsonl, curves.png;
      resumed when they hold checkpoints).
    devices: devices, a 1-D mesh, or None for every local device; the seed axis is
      split over them.
    progress: show a tqdm progress bar.
    time_limit_s: stop cleanly once this much wall time has passed (checked after
      each jitted call): validate, save the last (and, if improved, the best)
      checkpoints, return. A later call with the same workdirs resumes from there.
      The extra validation counts towards the plateau rule like a scheduled one.
    perf: the speed switches (``emdjax.perf.PerfConfig``: ``steps_per_call``,
      ``eval_batch_size``, ``sample_ahead``, ``flat_params``, ``fold_biases``; None:
      ``perf.resolve()``); none changes the numbers beyond float rounding.

  Returns:
    One summary per seed, in order: ``step``, ``learning_rate``, ``best_val_loss_s``,
    ``best_step``, ``steps_per_s`` (the steps of one run over the time of this call,
    compilation included), ``losses`` (the loss names), ``stopped_early`` (the time
    limit ended it before ``num_steps``).

  Raises:
    ValueError: bad seeds, workdirs or devices, or a workdir holding another
      configuration or a corrupt checkpoint.
    TrainingDiverged: some seed's loss became non-finite (its last good checkpoint
      kept; the others finished).
  """
  import tqdm  # pylint: disable=g-import-not-at-top
  seeds, workdirs = _check_args(seeds, workdirs)
  mesh = parallel.as_mesh(devices)
  mc, tc = experiment.model, experiment.train
  perf = perf_lib.or_resolve(perf)
  experiments = [dataclasses.replace(experiment, train=dataclasses.replace(tc, seed=s))
                 for s in seeds]
  names = losses_lib.loss_names(tc)

  step = _resume_step(workdirs)
  opened = [_open_run(e, w, step) for e, w in zip(experiments, workdirs)]
  runs = [r for r, _ in opened]
  placed = _place([s for _, s in opened], seeds, sample_fn, data, mc, experiments[0].train,
                  mesh, perf)
  states = placed.states
  evaluate = trainer.make_evaluate(mc, perf.eval_batch_size)
  val_on = {}  # device -> that device's copy of the validation set

  def evaluate_all(states) -> list[float]:
    # Each run is evaluated on its own device; all are dispatched before any is read.
    pending = []
    for i, run in enumerate(runs):
      if run.diverged:
        pending.append(None)
        continue
      params = placed.row(states.params, i)
      device = next(iter(jax.tree.leaves(params)[0].devices()))
      if device not in val_on:
        val_on[device] = _Examples(*jax.device_put(
            (val.s_before, val.action, val.s_after), device))
      pending.append(evaluate(params, val_on[device]))
    return [math.nan if v is None else float(v) for v in pending]

  def save(states, kind: str, runs_to_save: list[int]) -> None:
    for i in runs_to_save:
      run = runs[i]
      # Written from the first device, whichever device trained the run: orbax
      # records the arrays' devices, and every placement must be able to restore it.
      tree = jax.device_put(placed.row(states, i), jax.local_devices()[0])
      items = {"params": tree.params}
      if kind == "last":
        items["train_state"] = {"step": tree.step, "opt_state": tree.opt_state}
      checkpoint.save(run.workdir, kind, step, items, _metadata(run, step))

  programs: dict[int, Callable] = {}
  start_step, start_time = step, time.perf_counter()
  counted, last_log_time = 0, start_time
  bar = tqdm.tqdm(total=tc.num_steps, initial=step, unit="step", disable=not progress,
                  dynamic_ncols=True, desc=f"{experiment.name} x{len(runs)}")
  try:
    while step < tc.num_steps and not all(r.diverged for r in runs):
      n = min(perf.steps_per_call, tc.num_steps - step,
              *(every - step % every for every in (tc.log_every, tc.eval_every,
                                                   tc.checkpoint_every)))
      if n not in programs:
        programs[n] = placed.make_steps(n)
      states, step_losses = programs[n](states)
      # [runs (padded), n]; one unstacked run gives [n].
      step_losses = {k: np.reshape(x, (-1, n))
                     for k, x in jax.device_get(step_losses).items()}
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
      live = [i for i, r in enumerate(runs) if not r.diverged]
      if not live:
        break
      step += n
      counted += n
      bar.update(n)
      out_of_time = (time_limit_s is not None and step < tc.num_steps and
                     time.perf_counter() - start_time >= time_limit_s)

      if step % tc.log_every == 0 or step == tc.num_steps or out_of_time:
        now = time.perf_counter()
        records = []
        for i in live:
          run = runs[i]
          records.append({"step": step, **{k: v / counted for k, v in run.sums.items()},
                          "learning_rate": run.learning_rate,
                          "steps_per_s": counted / max(now - last_log_time, 1e-9)})
          run.log.write(records[-1])
          run.sums = {}
        bar.set_postfix({k: _mean(records, k, ".4g") for k in step_losses} |
                        {"lr": _mean(records, "learning_rate", ".3g")})
        counted, last_log_time = 0, now

      if step % tc.eval_every == 0 or out_of_time:
        improved, records = [], []
        rates = _learning_rates(states)
        lrs = rates.copy()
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
              # Stored in the state's dtype (float32), as trainer.set_learning_rate
              # stores a rate.
              lrs[i] = run.learning_rate * tc.lr_decay
              meta["plateau"] = 0
          run.learning_rate = float(lrs[i])
          records.append({"step": step, "val_loss_s": val_loss,
                          "best_val_loss_s": meta["best_val_loss_s"],
                          "plateau": meta["plateau"], "learning_rate": run.learning_rate})
          run.log.write(records[-1])
        if np.any(lrs != rates):
          states = _with_learning_rates(states, lrs)
        if records:
          bar.set_postfix({"val": _mean(records, "val_loss_s", ".4g"),
                           "best": _mean(records, "best_val_loss_s", ".4g"),
                           "lr": _mean(records, "learning_rate", ".3g")})
        save(states, "best", improved)
        for i in live:
          if not runs[i].diverged:
            runs[i].log.plot(os.path.join(runs[i].workdir, "curves.png"))

      if step % tc.checkpoint_every == 0 or step == tc.num_steps or out_of_time:
        save(states, "last", [i for i in live if not runs[i].diverged])
      if out_of_time:
        break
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
                           progress: bool = True,
                           time_limit_s: float | None = None,
                           perf: perf_lib.PerfConfig | None = None) -> list[dict[str, Any]]:
  """``train_seeds`` on a generated dataset: the paper's sampler, its whole validation
  split (``trainer.dataset_inputs``).

  Args:
    experiment: the configuration (``experiment.voxel`` decides what the net sees;
      its ``subdivide`` is set from the dataset's grid).
    seeds, workdirs, devices, progress, time_limit_s, perf: as in ``train_seeds``.
    data_dir: a dataset written by ``emdjax.sim.generate`` (train and validation
      splits are used).
    augment_config: ``emdjax.data.config.AugmentConfig`` (default: the paper's).

  Returns:
    One summary per seed, each with ``num_val`` (validation examples) added.
  """
  inputs = trainer.dataset_inputs(experiment, data_dir, augment_config, perf=perf)
  summaries = train_seeds(inputs.experiment, seeds, inputs.sample_fn, inputs.train_split,
                          inputs.val, workdirs, devices=devices, progress=progress,
                          time_limit_s=time_limit_s, perf=perf)
  return [{**s, "num_val": inputs.num_val} for s in summaries]


__all__ = ["make_multi_train_steps", "train_seeds", "train_seeds_on_dataset"]
