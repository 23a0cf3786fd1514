"""End-to-end test of experiments/train.py on a tiny hand-made dataset and model."""

import json
import os

import pytest

from emdjax.train import checkpoint

from conftest import run_launcher


def _run(*args):
  return run_launcher("train.py", *args, check=False)


def _tiny_run_flags(data, tmp_path):
  """The launcher flags of a tiny C4 run on ``data`` in ``tmp_path``."""
  return [f"--data={data}", f"--workdir={tmp_path / 'run'}", "--config=C4",
          "--features=4,4,4,4,4,8", "--m_layers=3", "--voxel_shape=8,8,4",
          "--eval_every=4", "--log_every=4", "--checkpoint_every=4", "--steps_per_call=4",
          "--batch_size=4", "--noprogress"]


@pytest.mark.slow
def test_launcher_trains_and_resumes(flat_data, tmp_path):
  common = _tiny_run_flags(flat_data, tmp_path)
  first = _run(*common, "--num_steps=4")
  assert first.returncode == 0, first.stderr[-3000:]
  # Resumed with the batches sampled ahead (a speed switch: allowed).
  second = _run(*common, "--num_steps=8", "--sample_ahead=2")
  assert second.returncode == 0, second.stderr[-3000:]
  assert "done: step=8" in second.stdout
  records = [json.loads(l) for l in open(tmp_path / "run" / "metrics.jsonl")]
  assert [r["step"] for r in records if "val_loss_s" in r] == [4, 8]
  params, meta = checkpoint.load_params(str(tmp_path / "run"))
  assert meta["config"]["model"]["features"] == [4, 4, 4, 4, 4, 8]
  assert "sample_ahead" not in meta["config"]["train"]  # a speed switch: not stored
  assert os.path.isfile(tmp_path / "run" / "curves.png")


def test_launcher_refuses_a_bad_speed_switch(tmp_path):
  out = _run("--config=C4", f"--data={tmp_path}", f"--workdir={tmp_path / 'run'}",
             "--sample_ahead=-1")
  assert out.returncode != 0
  assert "PerfConfig.sample_ahead" in out.stderr


def test_launcher_unknown_config(tmp_path):
  out = _run("--config=C9", f"--data={tmp_path}", f"--workdir={tmp_path / 'run'}")
  assert out.returncode != 0
  assert "unknown configuration 'C9'" in out.stderr


@pytest.mark.slow
def test_launcher_compute_dtype_is_recorded_and_refused_on_resume(flat_data, tmp_path):
  common = _tiny_run_flags(flat_data, tmp_path) + ["--num_steps=4"]
  first = _run(*common, "--compute_dtype=bfloat16")
  assert first.returncode == 0, first.stderr[-3000:]
  _, meta = checkpoint.load_params(str(tmp_path / "run"))
  assert meta["config"]["model"]["compute_dtype"] == "bfloat16"
  again = _run(*common[:-1], "--num_steps=8")  # float32 now: other numbers
  assert again.returncode != 0 and "model.compute_dtype" in again.stderr
