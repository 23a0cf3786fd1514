r"""Task-by-task comparison of two Table 4 rows (paired differences).

  python experiments/compare_rows.py \
      --a=experiments/results/cpu/planning_cpu480/paper/table4.json --a_row=C4 \
      --b=experiments/results/cpu/planning_cpu480/grasp10/table4.json --b_row="C4 +grasp" \
      --out=experiments/results/cpu/planning_cpu480 --stem=paired_grasp_vs_paper

Both tables must come from ``evaluate_planning.py`` on the same dataset with the same
seed (then every row scores the same tasks in the same order); ``--b`` defaults to
``--a`` (two rows of one table). Writes ``<stem>.md`` and ``<stem>.csv`` (command,
device, versions first): per split and kind, both means, the mean paired difference
b - a with its standard error, and the tasks where b is better.
"""

from __future__ import annotations

import json
import os

from absl import flags

from emdjax import _cli
from emdjax.eval import paired, tables

_A = flags.DEFINE_string("a", None, "Table 4 JSON of row a.", required=True)
_A_ROW = flags.DEFINE_string("a_row", None, "Row a (e.g. 'C4').", required=True)
_B = flags.DEFINE_string("b", None, "Table 4 JSON of row b (default: --a).")
_B_ROW = flags.DEFINE_string("b_row", None, "Row b (e.g. 'C4 +grasp').", required=True)
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory.")
_STEM = flags.DEFINE_string("stem", "paired", "File name stem.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")


def _load(path: str) -> dict:
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    _cli.refuse(f"cannot read a Table 4 JSON from {path}: {e}")


def _tables() -> tuple[dict, dict]:
  a = _load(_A.value)
  return a, (a if not _B.value or _B.value == _A.value else _load(_B.value))


def _checks():
  _cli.new_outputs([os.path.join(_OUT.value, f"{_STEM.value}.{e}") for e in ("md", "csv")],
                   _OVERWRITE.value)
  a, b = _tables()
  _cli.check(paired.compare, a, _A_ROW.value, b, _B_ROW.value)


def main(argv):
  del argv
  a, b = _tables()
  stats = paired.compare(a, _A_ROW.value, b, _B_ROW.value)
  fmt = lambda x: "-" if x != x else f"{x:+.4f}"  # NaN (one task): no standard error
  header = ["split", "kind", "tasks", f"{_A_ROW.value} mean", f"{_B_ROW.value} mean",
            "paired diff (b - a)", "std error", "b better", "ties"]
  rows = [[s["split"], s["kind"], s["n"], f"{s['a_mean']:.4f}", f"{s['b_mean']:.4f}",
           fmt(s["diff_mean"]), fmt(s["diff_se"]).lstrip("+"), s["b_better"], s["ties"]]
          for s in stats]
  prov = tables.provenance(a.get("provenance", {}).get("seeds", []), extra={
      "a": f"{os.path.abspath(_A.value)} [{_A_ROW.value}]",
      "b": f"{os.path.abspath(_B.value or _A.value)} [{_B_ROW.value}]"})
  notes = ["Binary error of the executed plan vs the goal, per task; negative differences "
           "mean row b ends closer to the goal. Both rows score the same tasks (same "
           "dataset and seed)."]
  paths = tables.write(_OUT.value, _STEM.value,
                       f"Paired comparison: {_B_ROW.value} vs {_A_ROW.value}", header, rows,
                       prov, notes, overwrite=_OVERWRITE.value)
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
