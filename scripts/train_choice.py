"""Prints the train.py flags of the fastest whole training step a train_parts run timed.

Usage: python3 scripts/train_choice.py LOG  ->  "--sample_ahead=200"
LOG: the benchmark's stdout (one JSON object a line; other lines are skipped) or its
--out JSON. Prints --sample_ahead where the fastest row samples ahead; nothing when it
does not or LOG has no whole-step rows. Used by gpu_pipeline.sh. Only float32 rows
count: the flag it prints changes speed, never the numbers, and a bfloat16 step
(ModelConfig.compute_dtype) computes other numbers. Rows that name a conv_impl other
than gemm or a scan_unroll other than 1 are skipped: the training step runs its
convolutions as GEMMs and scans with unroll 1.
"""
import json
import sys


def rows(path):
  text = open(path).read()
  try:
    return json.loads(text)["rows"]
  except (ValueError, KeyError, TypeError):
    out = []
    for line in text.splitlines():
      try:
        out.append(json.loads(line))
      except ValueError:
        pass
    return [r for r in out if isinstance(r, dict)]


steps = [r for r in rows(sys.argv[1])
         if str(r.get("part", "")).startswith("train step")
         and r.get("compute_dtype", "float32") == "float32"
         and r.get("conv_impl", "gemm") == "gemm" and r.get("scan_unroll", 1) == 1]
if steps:
  best = min(steps, key=lambda r: r["ms"])
  if best.get("sample_ahead"):
    print(f"--sample_ahead={best['sample_ahead']}")
