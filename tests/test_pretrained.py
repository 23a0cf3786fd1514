"""emdjax.pretrained: export a run in bfloat16, load it back checked; the quickstart's
default job on a model exported from a tiny run."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from emdjax import configs, pretrained
from emdjax.data import config as data_config
from emdjax.model.config import ModelConfig
from emdjax.train import config as train_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A cloth fine enough to fold onto itself, small enough to simulate in moments.
TINY_SIM = configs.SimConfig(grid=9, size=0.6)


def _launch(script, *args, check=True):
  proc = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", script), *args],
                        cwd=ROOT, capture_output=True, text=True, timeout=900,
                        env={**os.environ, "JAX_PLATFORMS": "cpu"})
  if check:
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
  return proc


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  """A tiny C MuJoCo dataset (9 x 9 cloth) and a run of a tiny C4 on it: initialised
  params saved as the best checkpoint of step 2, and a training log up to step 4 (what a
  run brought home with its best checkpoint and log holds)."""
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.sim import generate  # pylint: disable=g-import-not-at-top
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  root = tmp_path_factory.mktemp("pretrained")
  data = str(root / "data")
  generate.generate(data, TINY_SIM,
                    configs.GenerateConfig(num_train=4, num_test=4, num_val=2, chunk_size=10,
                                           max_displacement=0.6), progress=False)
  e = configs.experiment("C4")
  shape = (8, 8, 4)
  e = dataclasses.replace(
      e, model=ModelConfig(features=(4, 4, 8, 8, 8, 16), voxel_shape=shape, m_layers=3),
      voxel=data_config.VoxelConfig(shape=shape),
      train=dataclasses.replace(e.train, num_steps=4))
  run = str(root / "run")
  checkpoint.save(run, "best", 2, {"params": emd.init(jax.random.key(0), e.model)},
                  {"experiment": e.name, "config": dataclasses.asdict(e), "seed": 0,
                   "step": 2})
  with open(os.path.join(run, "metrics.jsonl"), "w") as f:
    for step in (2, 4):
      f.write(json.dumps({"step": step, "loss_s": 0.5, "steps_per_s": 4.0}) + "\n")
    f.write(json.dumps({"step": 4, "val_loss_s": 0.5}) + "\n")
  return data, run, root


def _export(tiny, out, **kwargs):
  data, run, _ = tiny
  return pretrained.export(run, "tiny", out, data=data, command="python train.py --tiny",
                           device="cpu: test", **kwargs)


def test_bfloat16_bits_round_trip():
  x = np.array([1.0, -2.5, 3.1415927, 1e-30, 65504.0, 0.0], np.float32)
  bits = pretrained.to_bfloat16_bits(x)
  assert bits.dtype == np.uint16
  back = pretrained.from_bfloat16_bits(bits)
  np.testing.assert_array_equal(back, np.asarray(jax.numpy.asarray(x, jax.numpy.bfloat16),
                                                 np.float32))
  # bfloat16 keeps 8 significant bits: relative rounding at most 2**-8.
  assert np.all(np.abs(back - x) <= 2.0**-8 * np.abs(x))
  assert back[0] == 1.0 and back[1] == -2.5 and back[5] == 0.0
  with pytest.raises(ValueError, match="uint16"):
    pretrained.from_bfloat16_bits(x)


def test_round_trip(tiny, tmp_path):
  from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
  data, run, _ = tiny
  goal = pretrained.Task(np.zeros((81, 3), np.float32), np.ones((81, 3), np.float32),
                         np.full((2, 6), 0.5, np.float32))
  path = _export(tiny, tmp_path, tasks={"g": goal}, task_info={"g": {"note": "a test goal"}})
  assert path == tmp_path / "tiny"
  exp_run, params_run, meta_run = runs.load_run(run)
  exp, params = pretrained.load("tiny", tmp_path)
  assert exp == exp_run
  flat_a = jax.tree_util.tree_leaves_with_path(params_run)
  flat_b = dict(jax.tree_util.tree_leaves_with_path(params))
  assert len(flat_a) == len(flat_b)
  for key, a in flat_a:
    b = np.asarray(flat_b[key])
    a = np.asarray(a)
    assert b.dtype == np.float32 and b.shape == a.shape, key
    assert np.all(np.abs(b - a) <= 2.0**-8 * np.abs(a)), key
  meta = pretrained.load_meta("tiny", tmp_path)
  assert meta["training"]["command"] == "python train.py --tiny"
  assert meta["training"]["device"] == "cpu: test"
  assert meta["training"]["steps"] == 4 and meta["params"]["step"] == meta_run["step"]
  assert meta["training"]["wall_s"] == pytest.approx(1.0)  # 4 logged steps at 4 steps/s
  assert meta["dataset"]["sha256"] == pretrained.dataset_hash(data)
  assert meta["dataset"]["name"] == "data"
  assert configs.SimConfig.from_dict(meta["sim_config"]) == TINY_SIM
  assert meta["voxel_config"]["shape"] == [8, 8, 4]
  assert set(meta["files"]) == {"encoder.npz", "manipulator.npz", "decoder.npz", "tasks.npz"}
  for name, info in meta["files"].items():
    assert info["sha256"] == pretrained.sha256(path / name)
  # Plain NumPy reads the files: uint16 bits of bfloat16.
  with np.load(path / "encoder.npz") as z:
    assert all(z[k].dtype == np.uint16 for k in z.files)
  tasks = pretrained.load_tasks("tiny", tmp_path)
  assert list(tasks) == ["g"]
  np.testing.assert_array_equal(tasks["g"].goal, goal.goal)
  np.testing.assert_array_equal(tasks["g"].actions, goal.actions)
  assert meta["tasks"]["g"] == {"steps": 2, "note": "a test goal"}


def test_corrupted_and_missing_files_are_named_with_their_hash(tiny, tmp_path):
  path = _export(tiny, tmp_path)
  meta = pretrained.load_meta("tiny", tmp_path)
  raw = bytearray((path / "manipulator.npz").read_bytes())
  raw[len(raw) // 2] ^= 0xFF
  (path / "manipulator.npz").write_bytes(bytes(raw))
  want = meta["files"]["manipulator.npz"]["sha256"]
  with pytest.raises(pretrained.PretrainedFileError,
                     match=f"corrupted .*manipulator.npz: sha256 [0-9a-f]{{64}}, expected {want}"):
    pretrained.load("tiny", tmp_path)
  os.remove(path / "decoder.npz")
  want = meta["files"]["decoder.npz"]["sha256"]
  with pytest.raises(pretrained.PretrainedFileError,
                     match=f"missing .*decoder.npz \\(expected sha256 {want}\\)"):
    pretrained.load("tiny", tmp_path)
  os.remove(path / "meta.json")
  with pytest.raises(pretrained.PretrainedFileError, match="missing .*tiny/meta.json"):
    pretrained.load("tiny", tmp_path)
  with pytest.raises(pretrained.PretrainedFileError, match="no shipped model 'other'"):
    pretrained.load("other", tmp_path)


def test_size_limits_and_overwrite_are_enforced(tiny, tmp_path):
  from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
  _, run, _ = tiny
  _, params, _ = runs.load_run(run)
  biggest = max(x.size for x in jax.tree.leaves(params))
  # A per-file limit below the largest leaf is refused, and nothing is left behind.
  with pytest.raises(ValueError, match="alone needs"):
    _export(tiny, tmp_path, max_file_bytes=2 * biggest)
  assert not (tmp_path / "tiny").exists() and not list(tmp_path.iterdir())
  # A module larger than the file limit is cut into several files, each within it.
  limit = 2 * biggest + 5000
  module_bytes = [2 * sum(x.size for x in jax.tree.leaves(m)) for m in params.values()]
  assert max(module_bytes) > limit  # so that some module needs several files
  path = _export(tiny, tmp_path, max_file_bytes=limit)
  meta = pretrained.load_meta("tiny", tmp_path)
  assert all(info["bytes"] <= limit for info in meta["files"].values())
  assert len(meta["files"]) > 3
  exp, loaded = pretrained.load("tiny", tmp_path)
  assert jax.tree.structure(loaded) == jax.tree.structure(params)
  # The total limit.
  total = sum(p.stat().st_size for p in path.iterdir())
  with pytest.raises(ValueError, match="over the 1000-byte limit"):
    _export(tiny, tmp_path, overwrite=True, max_total_bytes=1000)
  assert sum(p.stat().st_size for p in path.iterdir()) == total  # the old copy stays
  with pytest.raises(FileExistsError, match="refusing to overwrite"):
    _export(tiny, tmp_path)
  _export(tiny, tmp_path, overwrite=True)
  assert len(pretrained.load_meta("tiny", tmp_path)["files"]) == 3


def test_shipped_models_fit_the_limits_and_their_hashes():
  root = pretrained.MODELS_DIR
  shipped = sorted(p.name for p in root.iterdir() if (p / "meta.json").is_file()) \
      if root.is_dir() else []
  if not shipped:
    pytest.skip("no shipped model in emdjax/pretrained_models yet")
  for name in shipped:
    meta = pretrained.load_meta(name)  # checks every sha256
    sizes = [p.stat().st_size for p in (root / name).iterdir()]
    assert max(sizes) <= pretrained.MAX_FILE_BYTES and sum(sizes) <= pretrained.MAX_TOTAL_BYTES
    assert meta["training"]["command"] and meta["training"]["device"]


def test_shipped_model_loads_with_its_stored_speed_only_fields():
  # C4-small's meta.json names speed switches its config classes lack (conv_impl;
  # merge_pullbacks, scan_unroll, steps_per_call, flat_params, ...; check_every,
  # grad_mode): dropped on read, the other fields kept.
  meta = pretrained.load_meta("C4-small")
  exp, params = pretrained.load("C4-small")
  assert exp.name == "C4-small" and params["manipulator"]
  for section in ("model", "train", "plan"):
    stored = dict(meta["experiment"][section])
    speed = train_config.SPEED_ONLY_STORED_FIELDS[section]
    assert set(speed) <= set(stored), section
    for field in speed:
      del stored[field]
    got = json.loads(json.dumps(dataclasses.asdict(getattr(exp, section))))
    assert got == stored, section


def test_quickstart_names_a_missing_model(tmp_path):
  proc = _launch("quickstart.py", f"--models_dir={tmp_path}", "--model=nothing_here",
                 f"--out={tmp_path / 'out'}", check=False)
  assert proc.returncode != 0
  assert "missing" in proc.stderr and "nothing_here/meta.json" in proc.stderr
  assert "export_pretrained.py" in proc.stderr
  assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_export_launcher_then_quickstart(tiny, tmp_path):
  data, run, _ = tiny
  models = tmp_path / "models"
  args = [f"--run={run}", f"--data={data}", f"--out={models}", "--name=tiny",
          "--train_command=python experiments/train.py --tiny", "--train_device=cpu: test"]
  out = _launch("export_pretrained.py", *args).stdout
  assert "wrote" in out and "dataset_1-0" in out and "thirds_half" in out
  refused = _launch("export_pretrained.py", *args, check=False)
  assert refused.returncode != 0 and "--overwrite" in refused.stderr
  meta = json.loads((models / "tiny" / "meta.json").read_text())
  assert list(meta["tasks"]) == ["half_x", "half_y", "diagonal", "antidiagonal", "quarter",
                                 "thirds_half", "dataset_1-0", "dataset_2-0"]
  qs = tmp_path / "qs"
  flags = [f"--models_dir={models}", "--model=tiny", f"--out={qs}", "--plan_budget=2x3",
           "--gif=half_x"]
  out = _launch("quickstart.py", *flags).stdout
  for goal in meta["tasks"]:
    assert goal in out
  assert "do nothing" in out and "scripted" in out and "planned" in out
  for f in ("folds_table.md", "folds_table.csv", "folds_planned.png", "folds_3d.png",
            "plan_half_x.gif", "folds_report.json"):
    assert (qs / f).stat().st_size > 100, f
  report = json.loads((qs / "folds_report.json").read_text())
  assert set(report["goals"]) == set(meta["tasks"])
  for g in report["goals"].values():
    assert 0.0 <= g["error"] <= 1.0 and 0.0 <= g["do_nothing"] <= 1.0
  # The scripted folds re-executed reach their goals (up to the simulator's noise).
  for name in ("half_x", "diagonal", "quarter"):
    assert report["goals"][name]["scripted"] < 0.5 * report["goals"][name]["do_nothing"]
  assert (qs / "folds_table.md").read_text().startswith("# Closed-loop planning")
  again = _launch("quickstart.py", *flags, check=False)
  assert again.returncode != 0 and "--overwrite" in again.stderr
  bad = _launch("quickstart.py", *flags, "--goals=half_x,half_z", check=False)
  assert bad.returncode != 0 and "unknown ['half_z']; shipped goals: half_x" in bad.stderr
