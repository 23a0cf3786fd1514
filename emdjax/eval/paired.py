"""Task-by-task comparison of two rows of Table 4/6 (``evaluate_planning.py`` JSON).

Rows of one table, or of two tables made on the same dataset with the same seed,
score the same tasks in the same order (``tasks.planning_tasks``), so their errors
pair up: the paired difference ``b - a`` per task removes the spread between tasks,
which with 10 tasks a kind is larger than most differences between planners.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _rows(table: dict, row: str, name: str) -> dict:
  results = table.get("results")
  if not isinstance(results, dict):
    raise ValueError(f"{name} is not a Table 4 JSON (no 'results')")
  out = {}
  for split, rows in results.items():
    if row in rows:
      out[split] = rows[row]
  if not out:
    have = sorted({r for rows in results.values() for r in rows})
    raise ValueError(f"{name} has no row {row!r}; it has {have}")
  return out


def _same_tasks(a: dict, b: dict) -> None:
  pa, pb = a.get("provenance", {}), b.get("provenance", {})
  if pa.get("seeds") != pb.get("seeds"):
    raise ValueError(f"the tables were made with different seeds ({pa.get('seeds')} vs "
                     f"{pb.get('seeds')}): their tasks differ")
  da, db = pa.get("extra", {}).get("dataset"), pb.get("extra", {}).get("dataset")
  if da != db:
    raise ValueError(f"the tables were made on different datasets ({da} vs {db})")


def compare(a: dict, a_row: str, b: dict, b_row: str) -> list[dict[str, Any]]:
  """Paired statistics of row ``b_row`` of table ``b`` against ``a_row`` of ``a``.

  Args:
    a, b: loaded ``table4.json`` objects (may be the same one).
    a_row, b_row: row names (e.g. ``"C4"`` and ``"C4 +grasp"``).

  Returns:
    One dict per (split, kind) both rows have (a table's own kind "all" is left out),
    then one for all of them (``split`` and ``kind`` "all"): ``n``, ``a_mean``, ``b_mean``, ``diff_mean`` (b - a),
    ``diff_se`` (standard error of the mean difference; NaN for one task),
    ``b_better`` / ``ties`` (tasks where b's error is lower / equal).

  Raises:
    ValueError: naming the problem, for a missing row, tables of other datasets or
      seeds, rows without per-task errors, or
      kinds whose task counts differ.
  """
  if a is not b:
    _same_tasks(a, b)
  ra, rb = _rows(a, a_row, "table a"), _rows(b, b_row, "table b")
  out, every = [], []
  for split in ra:
    for kind, sa in ra[split].items():
      sb = rb.get(split, {}).get(kind)
      # A table's own pooled "all" (compare_planners.py writes one) repeats its kinds'
      # tasks: pairing it too would count every task twice in the pooled row below.
      if sb is None or kind == "all":
        continue
      if "errors" not in sa or "errors" not in sb:
        raise ValueError(f"row {a_row if 'errors' not in sa else b_row!r} has no per-task "
                         f"errors ({split} {kind}); rerun evaluate_planning.py to get them")
      ea, eb = np.asarray(sa["errors"], np.float64), np.asarray(sb["errors"], np.float64)
      if ea.shape != eb.shape:
        raise ValueError(f"{split} {kind}: {ea.size} vs {eb.size} tasks; the rows do not "
                         f"score the same tasks")
      out.append(_stats(split, kind, ea, eb))
      every.append((ea, eb))
  if not out:
    raise ValueError(f"rows {a_row!r} and {b_row!r} share no split and kind")
  out.append(_stats("all", "all", np.concatenate([e[0] for e in every]),
                    np.concatenate([e[1] for e in every])))
  return out


def _stats(split: str, kind: str, ea: np.ndarray, eb: np.ndarray) -> dict[str, Any]:
  d = eb - ea
  se = float(np.std(d, ddof=1) / math.sqrt(d.size)) if d.size > 1 else float("nan")
  return {"split": split, "kind": kind, "n": int(d.size), "a_mean": float(ea.mean()),
          "b_mean": float(eb.mean()), "diff_mean": float(d.mean()), "diff_se": se,
          "b_better": int(np.sum(d < 0)), "ties": int(np.sum(d == 0))}
