"""The weak-scaling launcher (experiments/scaling.py) on two fake CPU devices.

It runs as a subprocess, as a user types it (``--fake_cpu_devices`` must act before
JAX starts a backend); the checks are on the structure of the JSON it writes, not on
speed (two fake devices share this machine's cores).
"""

import json
import math
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "scaling.py")
TINY = ["--features=2,2,2,2,2,4", "--voxels=8,8,4", "--m_layers=2", "--tasks=2",
        "--plan_n=1", "--plan_instances=2", "--plan_iterations=10", "--seeds=1",
        "--train_steps=2", "--batch=4", "--worlds=2", "--sim_backend=cpu", "--grid=5",
        "--repeats=1"]


def _run(*args, timeout=1800):  # a hang guard: minutes on a shared 2-core machine
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  return subprocess.run([sys.executable, SCRIPT, *args], cwd=ROOT, capture_output=True,
                        text=True, timeout=timeout, env={**env, "JAX_PLATFORMS": "cpu"})


@pytest.mark.slow
def test_scaling_rows_and_bad_counts(tmp_path):
  out = tmp_path / "scaling.json"
  proc = _run("--fake_cpu_devices=2", "--counts=1,2", *TINY, f"--out={out}")
  assert proc.returncode == 0, f"scaling.py failed:\n{proc.stdout[-3000:]}\n" \
                               f"{proc.stderr[-3000:]}"
  result = json.loads(out.read_text())
  assert "scaling.py" in result["command"] and "--counts=1,2" in result["command"]
  assert len(result["devices"]) == 2  # the fake devices took effect
  rows = result["rows"]
  assert [(r["path"], r["devices"]) for r in rows] == [
      (p, d) for p in ("plan", "train", "sim") for d in (1, 2)]
  units = {"plan": "tasks/s", "train": "seed-steps/s", "sim": "world-steps/s"}
  for r in rows:
    assert r["unit"] == units[r["path"]]
    assert math.isfinite(r["rate"]) and r["rate"] > 0, r
    assert math.isfinite(r["efficiency"]) and r["efficiency"] > 0, r
    assert isinstance(r["device"], str) and r["device"], r
    if r["devices"] == 1:
      assert r["efficiency"] == 1.0, r
    else:
      one = next(x for x in rows if x["path"] == r["path"] and x["devices"] == 1)
      assert math.isclose(r["efficiency"], r["rate"] / (2 * one["rate"])), r
  assert "| efficiency |" in proc.stdout  # the table

  # A bad --counts is refused before any work, naming the flag.
  bad = _run("--fake_cpu_devices=2", "--counts=0", f"--out={tmp_path / 'bad.json'}")
  assert bad.returncode != 0
  assert "--counts" in bad.stderr
  assert not (tmp_path / "bad.json").exists()
