r"""Repeatability and cloth behaviour of candidate simulator settings (C MuJoCo).

  python experiments/cloth_study.py --tasks=60 --sequences=10 \
      --setting=damping=0,velocity_damping=0 --setting=default \
      --setting=damping=0.01 --out=experiments/results/cpu --stem=cloth_study

Each ``--setting`` is ``default`` (the ``SimConfig`` defaults) or comma-separated
``field=value`` overrides of it. For each: the outcome spread of the second step of
``--tasks`` random two-step tasks under a ``--eps`` m perturbation of its start, the
rerun floor of a ``--sequences``-sequence dataset generated with it, a scripted half
fold (covered voxel columns and top layer, after the normal settle and after
``--extra_settle_s`` more), a corner lifted and dropped (fall time, landing point
against the first setting's), and world-steps/s (``emdjax/eval/cloth_study.py``).
Writes ``<stem>.md`` / ``.csv`` (command, device, versions first) and ``<stem>.json``.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import time

import numpy as np
from absl import flags

from emdjax import _cli
from emdjax.eval import cloth_study, tables
from emdjax.sim import cloth
from emdjax.sim.config import SimConfig

_SETTINGS = flags.DEFINE_multi_string(
    "setting", ["default"], "'default' or comma-separated SimConfig field=value overrides.")
_TASKS = flags.DEFINE_integer("tasks", 60, "Random two-step tasks for the spread.")
_SEQUENCES = flags.DEFINE_integer("sequences", 10, "Sequences of the rerun-floor dataset "
                                  "(0: skip the rerun floor).")
_EPS = flags.DEFINE_float("eps", 1e-7, "Perturbation of the start, metres (std).")
_EXTRA = flags.DEFINE_float("extra_settle_s", 5.0, "Extra settling of the half fold, s.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random tasks.")
_OUT = flags.DEFINE_string("out", "experiments/results/cpu", "Output directory.")
_STEM = flags.DEFINE_string("stem", "cloth_study", "File name stem.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")
_WORKERS = flags.DEFINE_integer("workers", 1, "Settings studied side by side, each in "
                                "its own process on cores / workers threads.")
_SCREEN = flags.DEFINE_integer(
    "screen_tasks", 0, "If > 0: first screen every setting on this many tasks (no rerun "
    "floor), then measure the first setting and the --finalists best admissible ones "
    "again on --tasks tasks; the choice is made among those.")
_FINALISTS = flags.DEFINE_integer("finalists", 3, "Settings measured again after the "
                                  "screen, besides the first.")


def _checks():
  for s in _SETTINGS.value:
    # Compiled once here (milliseconds): a setting MuJoCo refuses stops the study before
    # any setting's work, not after the others have run.
    _cli.check(lambda text: cloth.build_model(cloth_study.parse_setting(text)), s)
  _cli.at_least(1, tasks=_TASKS.value, workers=_WORKERS.value)
  _cli.at_least(0, sequences=_SEQUENCES.value, screen_tasks=_SCREEN.value,
                finalists=_FINALISTS.value)
  if _SCREEN.value and _SCREEN.value >= _TASKS.value:
    _cli.refuse(f"--screen_tasks ({_SCREEN.value}) must be below --tasks ({_TASKS.value})")
  if not _EPS.value > 0 or not _EXTRA.value >= 0:
    _cli.refuse("--eps must be > 0 and --extra_settle_s >= 0")
  _cli.new_tables(_OUT.value, [_STEM.value] + ([_STEM.value + "_screen"] if _SCREEN.value
                                                else []), _OVERWRITE.value)


_HEADER = ["setting", "tasks", "spread binary", "spread max", "spread RMS (cm)",
           "rerun floor binary", "first step vs flat", "half fold columns", "top layer",
           "+settle columns", "+settle top", "+settle corner error (cm)",
           "half fold short (cm)", "corner fold error / drift (cm)", "fall (s)",
           "landing vs first (cm)", "lowest z (mm)", "world-steps/s"]


def _row(name: str, r: dict, ref_corner: np.ndarray) -> list:
  """One table row of a ``cloth_study.study`` result."""
  corner = np.asarray(r["folds"]["drop"]["corner_m"])
  s, f = r["spread"], r["folds"]
  return [name, s["tasks"], s["binary"]["mean"], s["binary"]["max"], 100 * s["vertex_rms_m"],
          r["rerun"]["binary_error"]["mean"] if "rerun" in r else "-",
          s["first_step_change"], f["half_fold"]["columns"], f["half_fold"]["top_layer"],
          f["half_fold_settled"]["columns"], f["half_fold_settled"]["top_layer"],
          round(100 * f["half_fold_settled"]["corner_error_m"], 1),
          round(100 * f["half_fold"]["corner_shortfall_m"], 1),
          f"{100 * f['corner_fold']['corner_error_m']:.1f} / {100 * f['corner_fold']['drift_m']:.1f}",
          f["drop"]["fall_s"], round(100 * float(np.linalg.norm(corner - ref_corner)), 2),
          round(1000 * cloth_study.lowest(r), 1), round(s["world_steps_per_s"], 1)]


def _admissibility_note(results: dict, reference: str) -> str:
  """Which settings ``cloth_study.admissible`` lets through, and why not the others."""
  parts = []
  for name, r in results.items():
    failed = [k for k, ok in cloth_study.admissible(r, results[reference]).items() if not ok]
    parts.append(f"{name}: " + (f"no ({', '.join(failed)})" if failed else "yes"))
  return f"Admissible against {reference}: " + "; ".join(parts) + "."


def _study_all(configs_, tasks, sequences, folds=None):
  """``cloth_study.study`` of every config, ``--workers`` at a time; ``folds``: fold
  checks to reuse, one per config."""
  workers = min(_WORKERS.value, len(configs_))
  nthread = max(1, (os.cpu_count() or 1) // workers)
  folds = folds or [None] * len(configs_)
  with concurrent.futures.ProcessPoolExecutor(
      workers, mp_context=multiprocessing.get_context("spawn")) as pool:
    futures = [pool.submit(cloth_study.study, c, tasks, sequences, _SEED.value, _EPS.value,
                           _EXTRA.value, nthread, f) for c, f in zip(configs_, folds)]
    # Progress: a line per setting as it finishes (they finish out of order).
    start, label = time.perf_counter(), {f: cloth_study.label(c) for f, c in zip(futures, configs_)}
    for k, f in enumerate(concurrent.futures.as_completed(futures), 1):
      if f.exception() is None:
        spread = f.result()["spread"]["binary"]["mean"]
        print(f"  [{k}/{len(futures)}, {time.perf_counter() - start:.0f} s] {label[f]}: "
              f"spread {spread:.5f}", flush=True)
    return [f.result() for f in futures]


def main(argv):
  del argv
  configs_ = [cloth_study.parse_setting(s) for s in _SETTINGS.value]
  names = [cloth_study.label(c) for c in configs_]
  screened = {}
  if _SCREEN.value:
    print(f"screening {len(configs_)} settings on {_SCREEN.value} tasks", flush=True)
    screened = dict(zip(names, _study_all(configs_, _SCREEN.value, 0)))
    for n, r in screened.items():
      f = r["folds"]
      print(f"screen {n}: spread {r['spread']['binary']['mean']:.5f} folds "
            f"{f['half_fold_settled']['columns']}/{f['half_fold_settled']['top_layer']} "
            f"fall {f['drop']['fall_s']} s/manip "
            f"{cloth_study.cost_per_manipulation(r):.2f} "
            f"{cloth_study.admissible(r, screened[names[0]])}", flush=True)
    # The screen's own table first: a run cut off during the second pass keeps it.
    ref = np.asarray(screened[names[0]]["folds"]["drop"]["corner_m"])
    tables.write(_OUT.value, _STEM.value + "_screen",
                 f"Cloth settings screened on {_SCREEN.value} tasks", _HEADER,
                 [_row(n, r, ref) for n, r in screened.items()],
                 tables.provenance([_SEED.value], extra={"backend": "cpu",
                                                         "tasks": _SCREEN.value}),
                 [_admissibility_note(screened, names[0])], _OVERWRITE.value)
    final = cloth_study.finalists(screened, names[0], _FINALISTS.value)
    print("finalists:", final, flush=True)
    pick = [names.index(n) for n in final]
    studied = _study_all([configs_[i] for i in pick], _TASKS.value, _SEQUENCES.value,
                         [screened[names[i]]["folds"] for i in pick])
    final_configs = [configs_[i] for i in pick]
  else:
    studied = _study_all(configs_, _TASKS.value, _SEQUENCES.value)
    final_configs = configs_
  rows, results, screen_only = [], {}, {}
  ref = np.asarray(studied[0]["folds"]["drop"]["corner_m"])
  listed = [(c, r, results) for c, r in zip(final_configs, studied)]
  listed += [(c, screened[n], screen_only) for c, n in zip(configs_, names)
             if screened and n not in {cloth_study.label(x) for x in final_configs}]
  for config, r, book in listed:
    name = cloth_study.label(config)
    book[name] = {"config": dataclasses.asdict(config), **r}
    rows.append(_row(name, r, ref))
    print(rows[-1], flush=True)
  first = cloth_study.label(configs_[0])
  chosen = cloth_study.choose(results, first)
  flat = results[first]["folds"]["flat"]
  prov = tables.provenance([_SEED.value], extra={"backend": "cpu", "tasks": _TASKS.value,
                                                 "eps_m": _EPS.value})
  notes = [f"Spread: second step of {_TASKS.value} random two-step tasks (the generator's "
           f"action distribution, seed {_SEED.value}) from the first step's outcome, as it is "
           f"and with every vertex moved by N(0, {_EPS.value:g}^2) m; binary voxel error "
           "between the two outcomes (mean, max) and vertex RMS.",
           f"Rerun floor: {_SEQUENCES.value} sequences generated with the setting (float32 "
           "storage), each transition simulated again from its stored start.",
           f"Half fold: both -x corners moved one cloth side in +x; flat cloth: "
           f"{flat['columns']} columns, top layer {flat['top_layer']}; +settle: "
           f"{_EXTRA.value:g} s more. Drop: corner 0 lifted to the lift height and let go.",
           "Lowest z: the lowest vertex centre of all outcomes; the table is z = 0 and "
           f"a vertex's collision sphere has radius {configs_[0].radius:g} m, so below 0 "
           "the cloth is pressed into the table.",
           "world-steps/s: the spread's simulations on this machine (shared cores make it "
           "a rough number).",
           *([f"Screen: every setting first on {_SCREEN.value} tasks; the first setting "
              f"and the {_FINALISTS.value} admissible ones of smallest spread measured again "
              f"on {_TASKS.value} (the rows with {_TASKS.value} tasks); the choice is among "
              "those."] if _SCREEN.value else []),
           f"Chosen by `cloth_study.choose` (passes tests/test_sim.py's fold bounds, folds "
           f"flat, falls like the first setting, at most "
           f"{1000 * cloth_study.MAX_SINK_M:g} mm deeper into the table, at most "
           f"{cloth_study.MAX_COST}x its cost per manipulation; of those the smallest spread): "
           f"**{chosen}**."]
  paths = tables.write(_OUT.value, _STEM.value, "Cloth settings: repeatability and behaviour",
                       _HEADER, rows, prov, notes, _OVERWRITE.value)
  paths.append(tables.write_json(f"{_OUT.value}/{_STEM.value}.json",
                                 {"results": results, "screened": screen_only,
                                  "chosen": chosen,
                                  "command": prov.command, "device": prov.device},
                                 _OVERWRITE.value))
  print("wrote", *map(str, paths))
  # One line a script can read: the chosen setting as generate_data.py flags.
  chosen_config = configs_[names.index(chosen)]
  print("CHOSEN_FLAGS:", " ".join(f"--{k}={v}" for k, v in
                                  cloth_study.overrides(chosen_config).items()))



if __name__ == "__main__":
  _cli.run(main, _checks)
