"""Which settings still pass the fold checks, before their costly spread is measured.

``cloth_study.fold_checks`` of each setting (C MuJoCo, one process each, in parallel):
tests/test_sim.py's bounds (``cloth_study.passes_fold_tests``: the corner fold within
5 cm of the centre and drifting <= 3 cm, the half fold's corners <= 6 cm short) and the
study's flat-fold bound against the first setting (``folds_flat``). Seconds to a
minute a setting; the spread (``experiments/cloth_study.py``) is tens of minutes.

  python scripts/probes/fold_filter.py [--out=PATH] [--workers=N] SETTING...
  (SETTING as experiments/cloth_study.py's --setting; the first is the reference)
"""
import concurrent.futures
import json
import multiprocessing
import sys

from emdjax.eval import cloth_study


def _checks(text):
  return cloth_study.fold_checks(cloth_study.parse_setting(text), extra_settle_s=5.0)


def main(args):
  out = next((a.split("=", 1)[1] for a in args if a.startswith("--out=")), None)
  workers = int(next((a.split("=", 1)[1] for a in args if a.startswith("--workers=")), 2))
  settings = [a for a in args if not a.startswith("--")] or ["default"]
  for s in settings:  # refused before any work
    cloth_study.parse_setting(s)
  with concurrent.futures.ProcessPoolExecutor(
      workers, mp_context=multiprocessing.get_context("spawn")) as pool:
    folds = dict(zip(settings, pool.map(_checks, settings)))
  ref = folds[settings[0]]
  print("setting | fold tests | folds flat | half fold short (cm) | corner fold error / "
        "drift (cm) | +settle columns / top | +settle corner error (cm)")
  rows = {}
  for s, f in folds.items():
    hs, cf = f["half_fold_settled"], f["corner_fold"]
    flat = cloth_study.folds_flat(f, ref)
    rows[s] = {"fold_tests": cloth_study.passes_fold_tests(f), "folds_flat": flat, **f}
    print(f"{s} | {rows[s]['fold_tests']} | {flat} | "
          f"{100 * f['half_fold']['corner_shortfall_m']:.1f} | "
          f"{100 * cf['corner_error_m']:.1f} / {100 * cf['drift_m']:.1f} | "
          f"{hs['columns']} / {hs['top_layer']} | {100 * hs['corner_error_m']:.1f}", flush=True)
  if out:
    with open(out, "w") as fh:
      json.dump({"command": "python scripts/probes/fold_filter.py " + " ".join(args),
                 "results": rows}, fh, indent=1)


if __name__ == "__main__":
  main(sys.argv[1:])
