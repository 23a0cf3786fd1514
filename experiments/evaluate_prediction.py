r"""Table 3: prediction and reconstruction scores of trained configurations.

  python experiments/evaluate_prediction.py --data=data/default \
      --runs=runs/C4,runs/C5 --splits=test,train --out=experiments/results

Writes ``table3.md`` / ``table3.csv`` (ours beside the paper's) and ``table3.json``.
"""

from __future__ import annotations

import os

from absl import app, flags, logging

from emdjax import rng
from emdjax.data import config as data_config
from emdjax.data import dataset
from emdjax.eval import paper, prediction, runs, tables

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUNS = flags.DEFINE_list("runs", None, "Training workdirs to evaluate.", required=True)
_SPLITS = flags.DEFINE_list("splits", ["test", "train"], "Splits to score.")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory for the tables.")
_STEM = flags.DEFINE_string("stem", "table3", "File name stem of the table.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the evaluation augmentation.")
_MAX = flags.DEFINE_integer("max_examples", None, "Score at most this many examples per split.")
_WHICH = flags.DEFINE_enum("which", "best", ["best", "last"], "Checkpoint to evaluate.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing table files.")


def evaluate(data: str, workdirs: list[str], splits: list[str], seed: int,
             max_examples: int | None, which: str = "best") -> dict:
  """``{run name: {split: summary}}`` for every run and split."""
  out = {}
  for workdir in workdirs:
    exp, params, meta = runs.load_run(workdir, which)
    out[exp.name] = {"workdir": workdir, "step": meta["step"]}
    for split in splits:
      scores = prediction.prediction_scores(
          params, dataset.load(data, split), exp.model, exp.voxel,
          key=rng.stream(seed, "eval"),
          augment_config=data_config.AugmentConfig(failures=False),
          max_examples=max_examples)
      out[exp.name][split] = prediction.summarize_scores(scores)
      s = out[exp.name][split]
      print(f"{exp.name} {split}: pred MSE {s['mse']['pred']['mean']:.5f} "
            f"binary {s['binary']['pred']['mean']:.5f} | rec(s_i) MSE "
            f"{s['mse']['rec_before']['mean']:.5f}", flush=True)
  return out


def table_rows(results: dict, splits: list[str]) -> list[list]:
  rows = []
  for split in splits:
    for name, res in results.items():
      for measure in prediction.MEASURES:
        row = [split, name, measure]
        ref = paper.TABLE3.get(split, {}).get(name.split("-")[0] if name == "C4-occ" else name)
        for p in prediction.PATHWAYS:
          s = res[split][measure][p]
          row.append(f"{s['mean']:.5f} ({s['std']:.4f})")
          row.append(f"{ref[measure][p][0]:.5f} ({ref[measure][p][1]:.4f})"
                     if ref and name != "C4-occ" else "-")
        row.append(res[split][measure]["pred"]["n"])
        rows.append(row)
  return rows


HEADER = ["split", "config", "measure", "D(E(s_i)) ours", "paper", "D(E(s_i+1)) ours", "paper",
          "D(M(E(s_i),m_i)) ours", "paper", "examples"]


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  results = evaluate(_DATA.value, _RUNS.value, _SPLITS.value, _SEED.value, _MAX.value,
                     _WHICH.value)
  prov = tables.provenance([_SEED.value], extra={"dataset": os.path.abspath(_DATA.value)})
  paths = tables.write(_OUT.value, _STEM.value, "Table 3: outcome prediction (mean (std))",
                       HEADER, table_rows(results, _SPLITS.value), prov,
                       notes=["All augmentation except failure-to-grasp, as the paper's "
                              "scores; predictions clipped to [0, 1]."],
                       overwrite=_OVERWRITE.value)
  tables.write_json(os.path.join(_OUT.value, f"{_STEM.value}.json"),
                    {"provenance": prov.__dict__, "results": results}, overwrite=_OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  app.run(main)
