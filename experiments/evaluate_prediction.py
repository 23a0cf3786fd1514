r"""Table 3: prediction and reconstruction scores of trained configurations.

  python experiments/evaluate_prediction.py --data=data/default \
      --runs=runs/C4,runs/C5 --splits=test,train --out=experiments/results

Writes ``<stem>.md`` / ``<stem>.csv`` (ours beside the paper's) and ``<stem>.json``.
"""

from __future__ import annotations

import os

from absl import flags, logging

from emdjax import _cli
from emdjax.eval import reports, tables

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUNS = flags.DEFINE_list("runs", None, "Training workdirs to evaluate.", required=True)
_SPLITS = flags.DEFINE_list("splits", ["test", "train"], "Splits to score.")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory for the tables.")
_STEM = flags.DEFINE_string("stem", "table3", "File name stem of the table.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the evaluation augmentation.")
_MAX = flags.DEFINE_integer("max_examples", None, "Score at most this many examples per split.")
_WHICH = flags.DEFINE_enum("which", "best", ["best", "last"], "Checkpoint to evaluate.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing table files.")


def _checks():
  _cli.at_least(1, max_examples=_MAX.value)
  _cli.new_tables(_OUT.value, [_STEM.value], _OVERWRITE.value)
  _cli.dataset(_DATA.value, splits=_SPLITS.value)
  for run in _RUNS.value:
    _cli.trained_run(run, _WHICH.value)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  results = reports.prediction_report(_DATA.value, _RUNS.value, _SPLITS.value, _SEED.value,
                                      _MAX.value, _WHICH.value)
  prov = tables.provenance([_SEED.value], extra={"dataset": os.path.abspath(_DATA.value)})
  paths = reports.write_prediction(_OUT.value, _STEM.value, results, _SPLITS.value, prov, _OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
