r"""Trains one named configuration of the paper (C0-C7, C4-occ) on a generated dataset.

  python experiments/train.py --config=C4 --data=/path/to/dataset --workdir=runs/c4

Paper scale is the default (1,250,000 batches of 16, evaluation every 10,000);
``--num_steps`` etc. shorten it. Rerunning with the same ``--workdir`` resumes from the
last checkpoint (exactly as if uninterrupted); a workdir of another configuration is
refused. Output in the workdir: checkpoints/{last,best}, metrics.jsonl, curves.png.
"""

from __future__ import annotations

import dataclasses
import sys

from absl import logging
from absl import flags
import jax

from emdjax import _cli
from emdjax import configs
from emdjax import perf as perf_lib
from emdjax.data import config as data_config
from emdjax.model.config import COMPUTE_DTYPES
from emdjax.train import trainer

_CONFIG = flags.DEFINE_string("config", "C4", "paper configuration: C0..C7 or C4-occ")
_DATA = flags.DEFINE_string("data", None, "dataset directory (experiments/generate_data.py)",
                            required=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (checkpoints, metrics)",
                               required=True)
_NUM_STEPS = flags.DEFINE_integer("num_steps", None, "training batches (paper: 1,250,000)")
_EVAL_EVERY = flags.DEFINE_integer("eval_every", None, "steps between validations (10,000)")
_LOG_EVERY = flags.DEFINE_integer("log_every", None, "steps between metric lines")
_CKPT_EVERY = flags.DEFINE_integer("checkpoint_every", None, "steps between checkpoints")
_STEPS_PER_CALL = flags.DEFINE_integer("steps_per_call", None, "steps per jitted call "
                                       "(speed only; PerfConfig)")
_PATIENCE = flags.DEFINE_integer("patience", None, "evaluations without gain before halving")
_LR = flags.DEFINE_float("learning_rate", None, "initial learning rate (paper: 5e-5)")
_SEED = flags.DEFINE_integer("seed", None, "the run's one integer seed")
_BATCH = flags.DEFINE_integer("batch_size", None, "examples per batch (paper: 16)")
_FEATURES = flags.DEFINE_list("features", None, "encoder feature maps (small test models)")
_M_LAYERS = flags.DEFINE_integer("m_layers", None, "layers of M (Table 1 count)")
_VOXEL_SHAPE = flags.DEFINE_list("voxel_shape", None, "voxel grid X,Y,Z (model and data)")
_PROGRESS = flags.DEFINE_boolean("progress", True, "show a progress bar")
_COMPUTE_DTYPE = flags.DEFINE_enum("compute_dtype", None, list(COMPUTE_DTYPES),
                                   "operand dtype of E/D/M products (default float32; "
                                   "bfloat16 changes the numbers)")
_SAMPLE_AHEAD = flags.DEFINE_integer("sample_ahead", None, "sample the batches of this "
                                     "many steps in one vmapped call (speed only; "
                                     "PerfConfig)")
_TIME_LIMIT = flags.DEFINE_float("time_limit_s", None, "stop cleanly (validate, checkpoint) "
                                 "after this many seconds; rerun to resume")


def _replace(obj, **changes):
  return dataclasses.replace(obj, **{k: v for k, v in changes.items() if v is not None})


def build_experiment(name: str):
  """The named experiment with the command-line overrides applied."""
  e = configs.experiment(name)
  shape = _cli.int_list(_VOXEL_SHAPE.value, "voxel_shape")
  model = _replace(e.model, m_layers=_M_LAYERS.value, voxel_shape=shape,
                   compute_dtype=_COMPUTE_DTYPE.value,
                   features=_cli.int_list(_FEATURES.value, "features"))
  train = _replace(e.train, num_steps=_NUM_STEPS.value, eval_every=_EVAL_EVERY.value,
                   log_every=_LOG_EVERY.value, checkpoint_every=_CKPT_EVERY.value,
                   patience=_PATIENCE.value, learning_rate=_LR.value, seed=_SEED.value)
  return dataclasses.replace(e, model=model, train=train,
                             voxel=_replace(e.voxel, shape=shape))


def _augment_config():
  return _replace(data_config.AugmentConfig(), batch_size=_BATCH.value)


def build_perf():
  """The speed switches: this platform's (``perf.resolve``) with the flags given."""
  overrides = dict(steps_per_call=_STEPS_PER_CALL.value, sample_ahead=_SAMPLE_AHEAD.value)
  return perf_lib.resolve(**{k: v for k, v in overrides.items() if v is not None})


def _checks():
  _cli.check(build_experiment, _CONFIG.value)
  _cli.check(_augment_config)
  _cli.check(build_perf)
  if _TIME_LIMIT.value is not None and not _TIME_LIMIT.value >= 0:
    _cli.refuse(f"--time_limit_s must be >= 0, got {_TIME_LIMIT.value}")
  _cli.dataset(_DATA.value)
  _resumable_workdir()


def _resumable_workdir():
  """Refuses a workdir whose checkpoint is of another configuration (the loop would
  refuse it too, but after loading the dataset)."""
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  level = logging.get_verbosity()
  logging.set_verbosity(logging.ERROR)  # orbax narrates opening a checkpoint
  try:
    if not checkpoint.steps(_WORKDIR.value, "last"):
      return
    stored = _cli.check(checkpoint.load_metadata, _WORKDIR.value, "last")
  finally:
    logging.set_verbosity(level)
  e = _cli.check(trainer.for_dataset, build_experiment(_CONFIG.value), _DATA.value)
  _cli.check(trainer.check_resumable, stored.get("config", {}), trainer.config_dict(e),
             _WORKDIR.value)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  e = build_experiment(_CONFIG.value)
  augment_config = _augment_config()
  print(f"training {e.name} ({e.description}) in {_WORKDIR.value}: "
        f"{e.train.num_steps} steps of {augment_config.batch_size}, "
        f"device {jax.devices()[0].platform}", flush=True)
  try:
    summary = trainer.train_on_dataset(e, _DATA.value, _WORKDIR.value, augment_config,
                                       progress=_PROGRESS.value,
                                       time_limit_s=_TIME_LIMIT.value, perf=build_perf())
  except trainer.TrainingDiverged as err:
    print(f"error: {err}", file=sys.stderr)
    return 1
  print("done: " + ", ".join(f"{k}={v}" for k, v in summary.items()), flush=True)
  return 0


if __name__ == "__main__":
  _cli.run(main, _checks)
