r"""The paper's ablation: train configurations, then write Tables 3, 4 (6) and 5.

  python experiments/ablation.py --data=data/default --workdir=runs \
      --configs=C4,C3,C5,C6,C0,C1,C2,C7,C4-occ --seeds=0 --out=experiments/results

Each configuration trains in ``<workdir>/<config>_s<seed>`` (rerunning resumes, or
skips finished runs; with ``--devices=all`` the seeds of a configuration train side
by side, vmapped per device and split over the devices, each in its own workdir),
then every table is written as Markdown and CSV with the paper's numbers in
adjacent columns, headed by this command, the versions, the device and the seeds.
C5 and C6 are planned with both planners (the paper's C5, C5*, C6, C6* rows), the
others with the latent planner; C4-occ gives Table 6.
"""

from __future__ import annotations

import dataclasses
import os

from absl import flags, logging

from emdjax import _cli
from emdjax import configs, parallel
from emdjax.data import config as data_config
from emdjax.eval import reports, tables
from emdjax.train import multi, trainer


_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_WORKDIR = flags.DEFINE_string("workdir", "runs", "Root of the training runs.")
_CONFIGS = flags.DEFINE_list("configs", ["C4", "C3", "C5", "C6", "C0", "C1", "C2", "C7",
                                         "C4-occ"], "Configurations to train, in order.")
_SEEDS = flags.DEFINE_list("seeds", ["0"], "Training seeds (one run per configuration and seed).")
_NUM_STEPS = flags.DEFINE_integer("num_steps", None, "Training batches (paper: 1,250,000).")
_EVAL_EVERY = flags.DEFINE_integer("eval_every", None, "Steps between validations (10,000).")
_FEATURES = flags.DEFINE_list("features", None, "Encoder feature maps (small test models).")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory for the tables.")
_SPLITS = flags.DEFINE_list("splits", ["test", "train"], "Splits of every table.")
_PER_KIND = flags.DEFINE_integer("per_kind", 100, "Planning tasks per subsequence type.")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "Simulator for planning.")
_BATCH = flags.DEFINE_integer("batch_size", None, "Simulator worlds per call (mjx).")
_TIME_PLANS = flags.DEFINE_integer("time_plans", 20, "Plans timed per length (Table 5).")
_SEED = flags.DEFINE_integer("eval_seed", 0, "Seed of evaluation sampling and planning.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing table files.")
_DEVICES = flags.DEFINE_string(
    "devices", None, "Train the seeds of each configuration side by side over these "
    "devices: 'all', a count ('4') or indices ('0,1'). Unset: one run at a time.")


def experiment_for(name: str, seed: int) -> configs.Experiment:
  """The named configuration with this launcher's overrides."""
  e = configs.experiment(name)
  train = dataclasses.replace(e.train, seed=seed, **{
      k: v for k, v in (("num_steps", _NUM_STEPS.value), ("eval_every", _EVAL_EVERY.value))
      if v is not None})
  if _EVAL_EVERY.value is not None:
    train = dataclasses.replace(train, checkpoint_every=_EVAL_EVERY.value)
  model = e.model
  if _FEATURES.value:
    model = dataclasses.replace(model, features=_cli.int_list(_FEATURES.value, "features"))
  return dataclasses.replace(e, model=model, train=train)


def planners_for(exp: configs.Experiment) -> list[str]:
  """The paper's planners per configuration: C5 and C6 with both."""
  return ["latent", "voxel"] if exp.plan.mode == "voxel" else ["latent"]


def _checks():
  seeds = _cli.int_list(_SEEDS.value, "seeds")
  if not _CONFIGS.value or not seeds:
    _cli.refuse("--configs and --seeds must each name at least one")
  for name in _CONFIGS.value:
    _cli.check(experiment_for, name, seeds[0])
  _cli.at_least(1, num_steps=_NUM_STEPS.value, eval_every=_EVAL_EVERY.value,
                per_kind=_PER_KIND.value, batch_size=_BATCH.value)
  _cli.at_least(0, time_plans=_TIME_PLANS.value)
  if _DEVICES.value is not None:
    _cli.check(parallel.select_devices, _DEVICES.value)
  _cli.new_tables(_OUT.value, ["table3", "table4", "table4_times"], _OVERWRITE.value)
  _cli.dataset(_DATA.value, splits=_SPLITS.value)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  seeds = [int(s) for s in _SEEDS.value]
  workdirs = []
  devices = None if _DEVICES.value is None else parallel.select_devices(_DEVICES.value)
  for name in _CONFIGS.value:
    dirs = [os.path.join(_WORKDIR.value, f"{name}_s{seed}") for seed in seeds]
    if devices is None:
      for seed, workdir in zip(seeds, dirs):
        exp = experiment_for(name, seed)
        print(f"== {name} seed {seed}: {exp.description} ({workdir})", flush=True)
        summary = trainer.train_on_dataset(exp, _DATA.value, workdir,
                                           data_config.AugmentConfig())
        print(f"   best validation loss_s {summary['best_val_loss_s']} at step "
              f"{summary['best_step']}", flush=True)
    else:
      exp = experiment_for(name, seeds[0])
      print(f"== {name} seeds {seeds} on {len(devices)} device(s): {exp.description} "
            f"({', '.join(dirs)})", flush=True)
      summaries = multi.train_seeds_on_dataset(exp, seeds, _DATA.value, dirs,
                                               data_config.AugmentConfig(), devices=devices)
      for seed, summary in zip(seeds, summaries):
        print(f"   seed {seed}: best validation loss_s {summary['best_val_loss_s']} at "
              f"step {summary['best_step']}", flush=True)
    workdirs += dirs
  prov = tables.provenance(seeds, extra={"dataset": os.path.abspath(_DATA.value),
                                         "simulator": _BACKEND.value,
                                         "eval_seed": _SEED.value})
  pred = reports.prediction_report(_DATA.value, workdirs, _SPLITS.value, _SEED.value)
  paths = reports.write_prediction(_OUT.value, "table3", pred, _SPLITS.value, prov,
                                   _OVERWRITE.value)
  batch_step = reports.make_batch_step(_DATA.value, _BACKEND.value, _BATCH.value)
  plan, timing = reports.planning_report(
      _DATA.value, workdirs, planners_for, _SPLITS.value, _PER_KIND.value,
      ["nothing", "random", "truth"], batch_step, _SEED.value,
      os.path.join(_OUT.value, "figures"), 2)
  times = (reports.plan_times(workdirs, _DATA.value, planners_for, count=_TIME_PLANS.value,
                              seed=_SEED.value) if _TIME_PLANS.value else {})
  paths += reports.write_planning(_OUT.value, "table4", plan, timing, times, prov,
                                  _OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
