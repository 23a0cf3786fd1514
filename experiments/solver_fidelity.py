r"""Outcomes and speed of other simulator settings on a dataset's own transitions.

Each stored transition of ``--split`` is simulated again from its stored start state
under each setting of ``--budgets`` (CG iterations : line-search iterations, the rest
of the dataset's ``SimConfig`` unchanged) and compared with the stored outcome:

  python experiments/solver_fidelity.py --data=data/cpu480 --num=60 \
      --budgets=20:10,10:5,40:20 --backend=cpu --out=experiments/results

The dataset's own budget does not reproduce the stored outcomes exactly (float32
storage, amplified by the chaotic cloth: ``emdjax/eval/fidelity.py``); its error is the
floor a cheaper budget's error is judged against, and a stricter budget (40:20) shows
whether converging the solver further moves the outcomes farther than that.
Writes ``<stem>.md`` / ``<stem>.csv`` (command, device, versions first) and ``<stem>.json``.
"""

from __future__ import annotations

import dataclasses
import os

from absl import flags

from emdjax import _cli
from emdjax.eval import fidelity, reports, tables
from emdjax.sim import backends

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_SPLIT = flags.DEFINE_enum("split", "test", ["train", "test", "validation"], "Split to rerun.")
_NUM = flags.DEFINE_integer("num", 60, "Transitions (all steps of the first sequences).")
_BUDGETS = flags.DEFINE_list("budgets", ["20:10", "10:5", "40:20"],
                             "solver_iterations:ls_iterations settings to compare.")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "Simulator backend.")
_BATCH = flags.DEFINE_integer("batch_size", None, "Worlds per simulator call (default: all).")
_OUT = flags.DEFINE_string("out", "experiments/results", "Output directory.")
_STEM = flags.DEFINE_string("stem", "solver_fidelity", "File name stem.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")


def parse_budget(text: str) -> tuple[int, int]:
  """``"20:10"`` -> ``(20, 10)``; a clear error for anything else."""
  parts = text.split(":")
  if len(parts) != 2 or not all(p.strip().isdigit() and int(p) >= 1 for p in parts):
    raise ValueError(f"a budget is CG:line-search iterations, both integers >= 1 "
                     f"(e.g. 20:10), got {text!r}")
  return int(parts[0]), int(parts[1])


def _checks():
  for b in _BUDGETS.value:
    _cli.check(parse_budget, b)
  _cli.at_least(1, num=_NUM.value, batch_size=_BATCH.value)
  _cli.new_tables(_OUT.value, [_STEM.value], _OVERWRITE.value)
  _cli.dataset(_DATA.value)
  _cli.check(fidelity.transitions, _DATA.value, _SPLIT.value, _NUM.value)


def main(argv):
  del argv
  budgets = [parse_budget(b) for b in _BUDGETS.value]
  base = reports.sim_config(_DATA.value)
  data = fidelity.transitions(_DATA.value, _SPLIT.value, _NUM.value)
  vc = fidelity.voxel_config_for(base)
  header = ["CG : line search", "binary error mean", "median", "max", "vertex RMS (m)",
            "diverged", "world-steps/s"]
  rows, results = [], {}
  # The mjx backend needs a fixed batch: all transitions at once unless --batch_size.
  batch = _BATCH.value or len(data.actions)
  for cg, ls in budgets:
    config = dataclasses.replace(base, solver_iterations=cg, ls_iterations=ls)
    sim = backends.make_simulator(config, _BACKEND.value, batch_size=batch)
    fidelity.compare(sim, fidelity.Transitions(data.before[:1], data.actions[:1],
                                               data.after[:1], 1), vc)  # compile / warm up
    r = fidelity.compare(sim, data, vc, batch)
    label = f"{cg} : {ls}" + (" (dataset)" if (cg, ls) == (base.solver_iterations,
                                                            base.ls_iterations) else "")
    results[f"{cg}:{ls}"] = r
    e = r["binary_error"]
    rows.append([label, e["mean"], e["median"], e["max"], r["vertex_rms_m"], r["diverged"],
                 round(r["world_steps_per_s"], 1)])
    print(label, r, flush=True)
  prov = tables.provenance([], extra={"dataset": os.path.abspath(_DATA.value),
                                      "split": _SPLIT.value, "transitions": len(data.actions),
                                      "backend": _BACKEND.value})
  notes = [f"{len(data.actions)} stored transitions ({data.sequences} sequences of the "
           f"{_SPLIT.value} split), each simulated again from its stored start state with "
           f"the {_BACKEND.value} backend; errors are against the stored outcome.",
           "The dataset's own budget is not exact (float32 storage grows chaotically into "
           "cm): its row is the floor the others are judged against."]
  paths = tables.write(_OUT.value, _STEM.value, "Simulator settings against the dataset's "
                       "outcomes", header, rows, prov, notes, _OVERWRITE.value)
  paths.append(tables.write_json(os.path.join(_OUT.value, f"{_STEM.value}.json"),
                                 {"results": results, "command": prov.command,
                                  "device": prov.device}, _OVERWRITE.value))
  print("wrote", *map(str, paths))


if __name__ == "__main__":
  _cli.run(main, _checks)
