"""Launchers killed mid-work finish, when rerun, with the bytes of an uninterrupted run;
the same seed in fresh processes gives the same bytes.

The generator is SIGKILLed while its chunks are still being simulated, the trainer
between a metrics line and the next checkpoint; each is rerun with the same flags.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from emdjax.train import checkpoint

from conftest import ROOT, run_launcher

pytestmark = pytest.mark.slow

# Four chunks of two sequences, simulated one chunk at a time.
GENERATE = ["--grid=5", "--num_train=4", "--num_test=2", "--num_val=2", "--chunk_size=2",
            "--pool_chunks=1", "--batch_size=2", "--seed=3", "--progress=false"]
ARRAYS = ("vertices.npy", "actions.npy", "hands.npy")
# Checkpoints at 20 and 40, a metrics line every 5 steps.
TRAIN = ["--config=C4", "--features=4,4,4,4,4,8", "--m_layers=3", "--voxel_shape=8,8,4",
         "--num_steps=40", "--eval_every=20", "--checkpoint_every=20", "--log_every=5",
         "--steps_per_call=5", "--batch_size=4", "--seed=5", "--noprogress"]


def _generate(out):
  run_launcher("generate_data.py", f"--out={out}", *GENERATE)
  return str(out)


def _train(data, workdir):
  run_launcher("train.py", f"--data={data}", f"--workdir={workdir}", *TRAIN)
  return str(workdir)


def _kill_when(script, args, ready, timeout=600):
  """Starts ``script``, SIGKILLs it as soon as ``ready()`` holds; fails if it ends first."""
  proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "experiments", script), *args],
                          cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
  end = time.monotonic() + timeout
  try:
    while not ready():
      assert proc.poll() is None, f"{script} ended (status {proc.returncode}) before the kill"
      assert time.monotonic() < end, f"{script} not ready after {timeout} s"
      time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
  finally:
    proc.kill()
    proc.wait()
  assert proc.returncode == -signal.SIGKILL


def _read_json(path):
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def _metrics(workdir):
  """metrics.jsonl without its wall-clock column."""
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [{k: v for k, v in json.loads(l).items() if k != "steps_per_s"} for l in f]


def _logged_step(workdir, step):
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return False
  with open(path) as f:
    return any(l.endswith("\n") and json.loads(l).get("step") == step for l in f)


def _same_bytes(a, b):
  for name in ARRAYS:
    with open(os.path.join(a, name), "rb") as fa, open(os.path.join(b, name), "rb") as fb:
      assert fa.read() == fb.read(), name
  meta_a, meta_b = _read_json(os.path.join(a, "meta.json")), _read_json(os.path.join(b, "meta.json"))
  for meta in (meta_a, meta_b):
    meta.pop("generation")  # wall time and this run's own counts
  assert meta_a == meta_b


def _same_params(a, b):
  pa, ma = checkpoint.load_params(a, "last")
  pb, mb = checkpoint.load_params(b, "last")
  assert ma["step"] == mb["step"] == 40
  flat_a, flat_b = (sorted(_leaves(p)) for p in (pa, pb))
  assert [k for k, _ in flat_a] == [k for k, _ in flat_b]
  for (k, x), (_, y) in zip(flat_a, flat_b):
    assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), k
  assert _metrics(a) == _metrics(b)


def _leaves(tree, prefix=""):
  if isinstance(tree, dict):
    for k, v in tree.items():
      yield from _leaves(v, f"{prefix}/{k}")
  else:
    yield prefix, np.asarray(tree)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
  """A dataset generated and a run trained without interruption."""
  base = tmp_path_factory.mktemp("uninterrupted")
  data = _generate(base / "data")
  return data, _train(data, base / "run")


def test_same_seed_in_fresh_processes_gives_the_same_bytes(uninterrupted, tmp_path):
  data, run = uninterrupted
  _same_bytes(_generate(tmp_path / "data"), data)
  _same_params(_train(data, tmp_path / "run"), run)


def test_killed_generator_resumes_to_the_same_bytes(uninterrupted, tmp_path):
  out = tmp_path / "data"
  args = [f"--out={out}", *GENERATE]
  done = lambda: ((_read_json(out / "progress.json") or {}).get("chunks_done", 0) >= 1)
  _kill_when("generate_data.py", args, done)
  meta = _read_json(out / "meta.json")
  assert meta["complete"] is False  # killed while chunks were still being simulated
  assert 1 <= _read_json(out / "progress.json")["chunks_done"] < 4
  run_launcher("generate_data.py", *args)
  _same_bytes(str(out), uninterrupted[0])


def test_killed_trainer_resumes_to_the_same_bytes(uninterrupted, tmp_path):
  data, run = uninterrupted
  workdir = tmp_path / "run"
  args = [f"--data={data}", f"--workdir={workdir}", *TRAIN]
  _kill_when("train.py", args, lambda: _logged_step(workdir, 25))
  # Killed after step 25's metrics line, before the step-40 checkpoint.
  assert checkpoint.steps(str(workdir), "last") == [20]
  run_launcher("train.py", *args)
  _same_params(str(workdir), run)
