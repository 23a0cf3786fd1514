"""Training of the EM*D net (paper, Training): state, jitted steps, validation, run files.

The pieces of one seed's training: its ``TrainState`` and update rule
(``init_state``, ``make_optimizer``, the learning rate in the optimizer state via
``optax.inject_hyperparams``, so changing it does not recompile), the jitted steps
(``make_train_step``; ``make_train_steps``: steps in one ``lax.scan`` that also
samples the batches, the state's buffers donated; how they run is an
``emdjax.perf.PerfConfig``, keyword ``perf``, None: ``perf.resolve()``),
validation on a whole set (``make_evaluate``), the resume check
(``check_resumable``), the metrics log (``MetricsLog``) and the inputs of a
generated dataset (``dataset_inputs``).

The training loop (schedule, plateau halving, best keeping, checkpoints, time limit,
divergence) is ``emdjax.train.multi.train_seeds``, for one seed or several; ``train``
and ``train_on_dataset`` run it on one seed and one device, where it steps the state
with ``make_train_steps``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from emdjax import perf as perf_lib
from emdjax import rng
from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.optim import manhattan
from emdjax.train import losses as losses_lib
from emdjax.train.config import TrainConfig, drop_speed_only

if TYPE_CHECKING:
  from emdjax.configs import Experiment

# TrainConfig fields that do not change the numbers of a run: a run may resume with
# other values (e.g. a larger num_steps to train on). The speed switches
# (``emdjax.perf.PerfConfig``) are not stored with a run, so a resume may change them.
RESUMABLE_FIELDS = ("num_steps", "log_every", "checkpoint_every")


class TrainState(NamedTuple):
  """What a training step changes: a pytree (donated to the jitted steps)."""

  step: jax.Array  # int32 scalar, steps done
  params: emd.Params
  opt_state: Any  # optax.inject_hyperparams state; learning rate inside


class TrainingDiverged(FloatingPointError):
  """A loss became non-finite; the run stopped, its last good checkpoint kept."""


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
  """The update rule of ``config`` with the learning rate in its state.

  ``"manhattan"``: the paper's sign merge (``emdjax.optim.manhattan.manhattan``);
  ``"sgd"``: plain SGD on the masked sum of the losses (C7). ``update`` takes the
  tuple of per-loss gradients of ``losses.loss_grads``.
  """
  masks = losses_lib.masks(losses_lib.loss_names(config))
  factory = manhattan.manhattan if config.optimizer == "manhattan" else manhattan.summed_sgd
  return optax.inject_hyperparams(factory, static_args="masks")(
      learning_rate=config.learning_rate, masks=masks)


def init_state(model_config: ModelConfig, train_config: TrainConfig) -> TrainState:
  """Step 0: parameters from the seed's "init" stream, fresh optimizer state."""
  params = emd.init(rng.stream(train_config.seed, "init"), model_config)
  return TrainState(jnp.zeros((), jnp.int32), params,
                    make_optimizer(train_config).init(params))


def learning_rate(state: TrainState) -> float:
  """The current learning rate."""
  return float(state.opt_state.hyperparams["learning_rate"])


def set_learning_rate(state: TrainState, value: float) -> TrainState:
  """``state`` with another learning rate (same dtype: no recompilation)."""
  current = state.opt_state.hyperparams["learning_rate"]
  hyper = {**state.opt_state.hyperparams, "learning_rate": jnp.asarray(value, current.dtype)}
  return state._replace(opt_state=state.opt_state._replace(hyperparams=hyper))


def _step_tree(params: Any, *, fold_biases: bool) -> Any:
  """``params`` with M as its stacked transitions (``emd.stack_transitions``, the
  contraction zero-padded to ``emd.K_ALIGN``): the form the flat-parameter steps
  differentiate. Each of M's GEMMs then reads its kernel as it is carried; built per
  step from ``state_k`` and ``action_k``, the stacking (and XLA's padding of it) would
  copy every kernel in the forward pass and again in the backward pass
  (BUILD_NOTES.md, "Kernel launches"). The zero rows stay zero: their gradient is a sum of
  products with the zero-padded inputs, 0, and so is their update under the
  stateless rules ``flat_params`` allows. With ``fold_biases`` (``PerfConfig``) M's
  biases are rows of those kernels (``emd.stack_transitions(fold_bias=True)``)."""
  m = emd.stack_transitions(params["manipulator"], emd.K_ALIGN, fold_biases)
  return {**params, "manipulator": {emd.PREPARED: m}}


class FlatParams(NamedTuple):
  """The parameters as the steps carry them (``flat_params``), with their views.

  ``carry`` is ``(vector, kernels)``: every parameter raveled into one vector except
  M's stacked kernels, which are carried beside it as ``[out, K]`` arrays
  (``_split_kernels``). M's GEMMs are library calls that read whole buffers: sliced
  out of the vector, each kernel would be copied in every step (9 copies, 35 MB for
  C4, at the same launch count).
  """

  carry: tuple[jax.Array, tuple[jax.Array, ...]]
  to_step: Callable[[Any], Any]  # carry -> ``_step_tree`` form, what a step uses
  from_step: Callable[[Any], Any]  # a tree of that form (e.g. updates) -> carry form
  to_params: Callable[[Any], Any]  # carry -> the parameter tree (``emd.init``'s)


def _split_kernels(tree: Any) -> tuple[Any, tuple[jax.Array, ...]]:
  """A ``_step_tree``-form tree as ``(the rest, M's kernels)`` in the carried layout:
  the rest holds M's biases as a tuple in the kernels' place; the kernels are
  transposed to ``[out, K]`` (``to_step`` transposes them back).

  Their weight gradients come out of the GEMMs as ``[out, K]``; carried ``[K, out]``,
  each would be copied by a transposing fusion of its own into the update (18 of a C4
  step's 224 kernel launches in the deviceless H100 compile, BUILD_NOTES.md "Kernel
  launches"). Transposes only move numbers."""
  transitions = tree["manipulator"][emd.PREPARED]
  rest = {**tree, "manipulator": tuple(bias for _, bias in transitions)}
  return rest, tuple(kernel.T for kernel, _ in transitions)


def flatten_params(params: Any, *, fold_biases: bool) -> FlatParams:
  """``params`` in the carried layout of ``flat_params``: ``_step_tree``'s form with
  M's kernels ``[out, in]`` (``_split_kernels``) beside the vector of all the rest (in
  ``ravel_pytree`` order); with ``fold_biases`` M's biases are rows of its kernels.
  ``fold_biases`` has no default: pass ``PerfConfig.fold_biases`` (True by default)
  to get the layout a training run carries."""
  like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)),
                      params["manipulator"])
  rest, kernels = _split_kernels(_step_tree(params, fold_biases=fold_biases))
  vector, unravel = ravel_pytree(rest)

  def to_step(carry):
    vector, kernels = carry
    rest = unravel(vector)
    biases = rest["manipulator"]
    transitions = tuple((kernel.T, bias) for kernel, bias in zip(kernels, biases))
    return {**rest, "manipulator": {emd.PREPARED: transitions}}

  def from_step(tree):
    rest, kernels = _split_kernels(tree)
    return ravel_pytree(rest)[0], kernels

  def to_params(carry):
    tree = to_step(carry)
    return {**tree, "manipulator": emd.unstack_transitions(tree["manipulator"][emd.PREPARED],
                                                           like)}

  return FlatParams((vector, kernels), to_step, from_step, to_params)


def _step_fn(model_config: ModelConfig, train_config: TrainConfig,
             flat: FlatParams | None = None):
  """One training step on a ``TrainState``; with ``flat`` (``flatten_params``) on one
  whose ``params`` is ``flat.carry``'s form."""
  names = losses_lib.loss_names(train_config)
  tx = make_optimizer(train_config)

  def step(state: TrainState, batch: Any) -> tuple[TrainState, dict[str, jax.Array]]:
    params = state.params if flat is None else flat.to_step(state.params)
    losses, grads = losses_lib.loss_grads(params, batch, model_config, names)
    updates, opt_state = tx.update(grads, state.opt_state, params)
    if flat is None:
      new = optax.apply_updates(params, updates)
    else:  # optax.apply_updates' p + u, on the carried arrays (same dtype: float32)
      new = jax.tree.map(jnp.add, state.params, flat.from_step(updates))
    return TrainState(state.step + 1, new, opt_state), losses

  return step


def _check_no_param_state(opt_state: Any) -> None:
  if any(jnp.ndim(x) for x in jax.tree.leaves(opt_state)):
    raise ValueError("flat_params needs an optimizer without per-parameter state (the "
                     "paper's rules have none); pass perf with flat_params=False")


def run_steps(body: Callable, state: TrainState, data: Any, model_config: ModelConfig,
              train_config: TrainConfig, *,
              perf: perf_lib.PerfConfig | None = None) -> tuple[TrainState, Any]:
  """``body(state, data, step) -> (state, out)`` with ``step`` a training step, on the
  parameter tree or (``perf.flat_params``) on the parameters in ``flatten_params``'
  carry for the whole of ``body`` (``TrainState`` in and out as usual)."""
  perf = perf_lib.or_resolve(perf)
  if not perf.flat_params:
    return body(state, data, _step_fn(model_config, train_config))
  _check_no_param_state(state.opt_state)
  flat = flatten_params(state.params, fold_biases=perf.fold_biases)
  state, out = body(state._replace(params=flat.carry), data,
                    _step_fn(model_config, train_config, flat))
  return state._replace(params=flat.to_params(state.params)), out


def make_train_step(model_config: ModelConfig, train_config: TrainConfig) -> Callable:
  """Jitted ``train_step(state, batch) -> (state, losses)``; ``state`` is donated.

  ``batch``: ``s_before`` [B, X, Y, Z], ``action`` [B, A], ``s_after`` [B, X, Y, Z];
  ``losses``: batch means ``{"loss_s", "loss_c" | "loss_r"}``.
  """
  return jax.jit(_step_fn(model_config, train_config), donate_argnums=0)


def steps_body(sample_fn: Callable, num_steps: int, k_augment: jax.Array, *,
               perf: perf_lib.PerfConfig | None = None) -> Callable:
  """``body(state, data, step) -> (state, losses)``: ``num_steps`` applications of the
  training step ``step`` (``run_steps`` passes it) in a ``lax.scan``, batch ``t`` drawn
  as ``sample_fn(data, step_key(k_augment, t))``; ``losses`` holds one value per step.

  With ``perf.sample_ahead = K > 0`` the batches of K steps at a time are
  drawn by one ``vmap`` of ``sample_fn`` over those steps' keys before the steps run
  (many small sampling ops become a few large ones); the keys, and so the batches,
  are those of sampling inside each step. ``k_augment`` is a seed's "augment" stream
  key: a constant (``make_train_steps``) or traced (one per seed, ``multi``).
  """
  ahead = min(perf_lib.or_resolve(perf).sample_ahead, num_steps)

  def sampling_inside(state: TrainState, data: Any, step: Callable):
    def body(state, _):
      return step(state, sample_fn(data, rng.step_key(k_augment, state.step)))
    return jax.lax.scan(body, state, None, length=num_steps)

  def sampled_ahead(state: TrainState, data: Any, step: Callable, length: int):
    keys = jax.vmap(rng.step_key, in_axes=(None, 0))(
        k_augment, state.step + jnp.arange(length, dtype=state.step.dtype))
    batches = jax.vmap(sample_fn, in_axes=(None, 0))(data, keys)
    return jax.lax.scan(step, state, batches)

  def in_blocks(state: TrainState, data: Any, step: Callable):
    blocks, rest = divmod(num_steps, ahead)
    state, losses = jax.lax.scan(lambda s, _: sampled_ahead(s, data, step, ahead), state,
                                 None, length=blocks)
    losses = jax.tree.map(lambda x: x.reshape((blocks * ahead,) + x.shape[2:]), losses)
    if rest:
      state, tail = sampled_ahead(state, data, step, rest)
      losses = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), losses, tail)
    return state, losses

  return in_blocks if ahead else sampling_inside


def make_train_steps(model_config: ModelConfig, train_config: TrainConfig,
                     sample_fn: Callable, num_steps: int, *,
                     perf: perf_lib.PerfConfig | None = None) -> Callable:
  """Jitted ``train_steps(state, data) -> (state, losses)``: ``num_steps`` steps in a
  ``lax.scan`` (``steps_body``), batch ``t`` drawn as ``sample_fn(data, step_key(augment,
  t))`` with ``augment`` the "augment" stream of ``train_config.seed``.

  ``data`` is any pytree (e.g. the training split on the device), passed as an
  argument so it is not baked into the program; ``state`` is donated. ``losses``
  holds one value per step: ``{"loss_s": [num_steps], ...}``.
  ``perf`` (``emdjax.perf.PerfConfig``; None: ``perf.resolve()``): its
  ``sample_ahead`` decides how the batches are drawn (``steps_body``); with its
  ``flat_params`` the steps carry the parameters as one flat vector beside M's stacked
  kernels (``flatten_params``), the same numbers with one update per carried array
  instead of one per parameter array.
  """
  perf = perf_lib.or_resolve(perf)
  body = steps_body(sample_fn, num_steps, rng.stream(train_config.seed, "augment"),
                    perf=perf)
  run = lambda state, data: run_steps(body, state, data, model_config, train_config,
                                      perf=perf)
  return jax.jit(run, donate_argnums=0)


def make_evaluate(model_config: ModelConfig, chunk: int) -> Callable:
  """Jitted ``evaluate(params, val) -> mean loss_s`` over all examples of ``val``.

  ``val`` holds ``s_before``, ``action``, ``s_after`` with ``N`` examples; they are
  padded to a multiple of ``chunk`` and evaluated ``chunk`` at a time (padding
  masked out), so any ``N`` compiles once.
  """

  def one(params, s_before, action, s_after):
    return losses_lib.loss_s(params, s_before, action, s_after, model_config)

  batched = jax.vmap(one, in_axes=(None, 0, 0, 0))

  @jax.jit
  def evaluate(params, s_before, action, s_after):
    n = s_before.shape[0]
    padded = -(-n // chunk) * chunk
    weight = (jnp.arange(padded) < n).astype(jnp.float32).reshape(-1, chunk)

    def pad(x):
      x = jnp.pad(x, [(0, padded - n)] + [(0, 0)] * (x.ndim - 1))
      return x.reshape((-1, chunk) + x.shape[1:])

    xs = (pad(s_before), pad(action), pad(s_after), weight)
    sums = jax.lax.map(lambda a: jnp.sum(batched(params, *a[:3]) * a[3]), xs)
    return jnp.sum(sums) / n

  return lambda params, val: evaluate(params, jnp.asarray(val.s_before),
                                      jnp.asarray(val.action), jnp.asarray(val.s_after))


def config_dict(experiment: "Experiment") -> dict[str, Any]:
  """The experiment as the JSON-able dict stored with its checkpoints."""
  return json.loads(json.dumps(dataclasses.asdict(experiment)))


def check_resumable(stored: dict[str, Any], current: dict[str, Any], workdir: str) -> None:
  """Raises ValueError listing configuration differences that change the numbers.

  A field the stored configuration lacks counts as its default value. The speed-only
  fields a stored section may name that its config class lacks
  (``emdjax.train.config.SPEED_ONLY_STORED_FIELDS``) are dropped.
  """
  from emdjax.data.config import VoxelConfig  # pylint: disable=g-import-not-at-top
  defaults = {name: json.loads(json.dumps(dataclasses.asdict(cls())))
              for name, cls in (("model", ModelConfig), ("train", TrainConfig),
                                ("voxel", VoxelConfig))}
  diffs = []
  for section in ("model", "train", "voxel"):
    a = drop_speed_only(section, stored.get(section, {}))
    b = drop_speed_only(section, current[section])
    a = {**defaults[section], **a} if a else a
    for key in sorted(set(a) | set(b)):
      if section == "train" and key in RESUMABLE_FIELDS:
        continue
      if a.get(key) != b.get(key):
        diffs.append(f"{section}.{key}: checkpoint {a.get(key)!r}, now {b.get(key)!r}")
  if diffs:
    raise ValueError(f"the checkpoint in {workdir} is of another configuration; use another "
                     f"workdir or the same configuration. Differences: " + "; ".join(diffs))


class MetricsLog:
  """metrics.jsonl writer and curve plotter of one run (reopened on resume)."""

  def __init__(self, workdir: str, resume_step: int | None):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.records: list[dict[str, Any]] = []
    if resume_step is not None and os.path.exists(self.path):
      with open(self.path) as f:
        # Lines past the checkpoint belong to the abandoned part of a killed run.
        self.records = [r for r in map(json.loads, filter(str.strip, f))
                        if r["step"] <= resume_step]
    with open(self.path, "w") as f:
      f.writelines(json.dumps(r) + "\n" for r in self.records)

  def write(self, record: dict[str, Any]) -> None:
    self.records.append(record)
    with open(self.path, "a") as f:
      f.write(json.dumps(record) + "\n")

  def plot(self, path: str) -> None:
    import matplotlib  # pylint: disable=g-import-not-at-top
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, label in (("loss_s", "train loss_s"), ("loss_c", "train loss_c"),
                       ("loss_r", "train loss_r"), ("val_loss_s", "validation loss_s")):
      pts = [(r["step"], r[key]) for r in self.records if key in r]
      if pts:
        ax.plot(*zip(*pts), label=label, marker="o" if key == "val_loss_s" else None)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("MSE")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(experiment: "Experiment", sample_fn: Callable, data: Any, val: Any, workdir: str,
          *, progress: bool = True, time_limit_s: float | None = None,
          perf: perf_lib.PerfConfig | None = None) -> dict[str, Any]:
  """Trains ``experiment`` in ``workdir``, resuming from its last checkpoint if any: the
  training loop (``emdjax.train.multi.train_seeds``) on the one seed
  ``experiment.train.seed`` and this process's first device.

  Args:
    experiment, sample_fn, data, val, progress, time_limit_s, perf: as
      ``multi.train_seeds``'s (``experiment.train`` sets the schedule).
    workdir: run directory (checkpoints, metrics.jsonl, curves.png).

  Returns:
    Summary: ``step``, ``learning_rate``, ``best_val_loss_s``, ``best_step``,
    ``steps_per_s`` (over the steps of this call, compilation included), ``losses``
    (the loss names), ``stopped_early`` (the time limit ended it before ``num_steps``).

  Raises:
    ValueError: ``workdir`` holds a checkpoint of another configuration, or a
      corrupt one.
    TrainingDiverged: a loss became non-finite (last good checkpoint kept).
  """
  from emdjax.train import multi  # pylint: disable=g-import-not-at-top
  return multi.train_seeds(experiment, [experiment.train.seed], sample_fn, data, val,
                           [workdir], devices=jax.local_devices()[:1], progress=progress,
                           time_limit_s=time_limit_s, perf=perf)[0]


class DatasetInputs(NamedTuple):
  """What training on a generated dataset needs (``dataset_inputs``)."""

  experiment: Any  # the experiment, its voxel subdivision set from the dataset's grid
  train_split: Any  # the training split (host memory maps)
  val: Any  # all validation examples (no augmentation), on the device
  num_val: int
  sample_fn: Callable  # (split, key) -> batch: the paper's sampler


def for_dataset(experiment: Experiment, data_dir: str) -> Experiment:
  """``experiment`` with the voxel subdivision its run on the dataset at ``data_dir``
  uses (``dataset_inputs``): set from the grid spacing of the first (flat) state of the
  training split, read memory-mapped."""
  from emdjax.data import dataset, voxel  # pylint: disable=g-import-not-at-top
  first = np.asarray(dataset.load(data_dir, "train").vertices[0, 0], np.float64)
  spacing = float(np.linalg.norm(first[1] - first[0]))
  subdivide = voxel.subdivision_for(spacing, experiment.voxel)
  return dataclasses.replace(
      experiment, voxel=dataclasses.replace(experiment.voxel, subdivide=subdivide))


def dataset_inputs(experiment: Experiment, data_dir: str, augment_config: Any = None, *,
                   perf: perf_lib.PerfConfig | None = None) -> DatasetInputs:
  """The training split, validation examples and sampler of a generated dataset.

  Hole-free voxel surfaces need mesh points denser than the dataset's grid: the voxel
  subdivision follows the grid spacing of the first (flat) state and is stored with
  the run's config (``experiment.voxel.subdivide``). The sampler searches failure
  points as ``perf`` says (``augment.sample_batch``).
  """
  from emdjax.data import augment, dataset, voxel  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  from emdjax.sim import config as sim_config_lib  # pylint: disable=g-import-not-at-top
  augment_config = augment_config or data_config.AugmentConfig()
  sim = dataset.load_meta(data_dir).get("sim_config")  # absent in hand-made datasets
  if sim is not None:
    augment.check_failure_radius(augment_config,
                                 sim_config_lib.SimConfig.from_dict(sim).grasp_reach)
  train_split = dataset.load(data_dir, "train")
  experiment = for_dataset(experiment, data_dir)
  voxel_config = experiment.voxel
  val_split = jax.device_put(dataset.load(data_dir, "validation"))
  num_val = augment.num_examples(val_split)
  val, _ = jax.jit(augment.examples, static_argnums=(1, 3))(val_split, voxel_config, 0, num_val)

  def sample_fn(split, key):
    return augment.sample_batch(key, split, voxel_config, augment_config, perf=perf)

  return DatasetInputs(experiment, train_split, val, num_val, sample_fn)


def train_on_dataset(experiment: Experiment, data_dir: str, workdir: str,
                     augment_config: Any = None, *, progress: bool = True,
                     time_limit_s: float | None = None,
                     perf: perf_lib.PerfConfig | None = None) -> dict[str, Any]:
  """``train`` on a generated dataset: the paper's sampler, its whole validation split.

  Args:
    experiment: the configuration (``experiment.voxel`` decides what the net sees;
      its ``subdivide`` is set from the dataset's grid).
    data_dir: a dataset written by ``emdjax.sim.generate`` (train and validation
      splits are used).
    workdir: run directory.
    augment_config: ``emdjax.data.config.AugmentConfig`` (default: the paper's).
    progress: show a progress bar.
    time_limit_s, perf: as in ``train``.

  Returns:
    ``train``'s summary, plus ``num_val`` (validation examples).
  """
  from emdjax.train import multi  # pylint: disable=g-import-not-at-top
  return multi.train_seeds_on_dataset(experiment, [experiment.train.seed], data_dir,
                                      [workdir], augment_config,
                                      devices=jax.local_devices()[:1], progress=progress,
                                      time_limit_s=time_limit_s, perf=perf)[0]
