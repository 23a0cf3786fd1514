"""What the tests share: one tiny model size, a tiny dataset and a tiny run built once
per test process (pytest's session scope), and JAX's persistent compilation cache.

The cache lives outside the checkout, in ``~/.cache/emdjax/jax_compilation_cache``,
so a fresh clone on the same machine finds the programs an earlier run compiled;
``JAX_COMPILATION_CACHE_DIR`` set beforehand chooses another place. It is set before
JAX is imported, so the launcher subprocesses the tests start inherit it. A program
compiled once (by a test, a worker or an earlier run) is read back instead of
compiled again.
"""

import csv
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(
    os.path.expanduser("~"), ".cache", "emdjax", "jax_compilation_cache"))
# Small programs too: most of the suite's compiles take well under JAX's default 1 s.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

from emdjax.model.config import ModelConfig  # pylint: disable=g-import-not-at-top,wrong-import-position

# The tests' one tiny model: the paper's structure at 8 x 8 x 4 voxels and small widths.
TINY_MODEL = ModelConfig(features=(4, 4, 8, 8, 8, 16), voxel_shape=(8, 8, 4), m_layers=3)
# The launchers' tiny model: the paper's 32 x 32 x 16 voxels, the smallest widths.
TINY_FEATURES = (2, 2, 2, 2, 2, 4)
TINY_FEATURES_FLAG = "--features=" + ",".join(map(str, TINY_FEATURES))
# The tiny generated dataset's cloth: 5 x 5 vertices, 0.35 m apart.
TINY_GRID = 5


def run_launcher(script, *args, timeout=1800, check=True, env=None):
  """Runs ``experiments/<script>`` as a user types it (CPU); its stdout, or with
  ``check=False`` the finished process whatever its exit status."""
  proc = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", script), *args],
                        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                        env={**os.environ, "JAX_PLATFORMS": "cpu", **(env or {})})
  if not check:
    return proc
  assert proc.returncode == 0, f"{script} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
  return proc.stdout


def csv_rows(path):
  """The rows of a table CSV, without its '#' provenance lines."""
  with open(path) as f:
    return [r for r in csv.reader(f) if r and not r[0].startswith("#")]


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
  """A tiny dataset from the generate launcher: 6 train, 6 test, 2 validation sequences
  of a 5 x 5 cloth."""
  out = tmp_path_factory.mktemp("data") / "tiny"
  run_launcher("generate_data.py", f"--out={out}", f"--grid={TINY_GRID}", "--num_train=6",
               "--num_test=6", "--num_val=2", "--chunk_size=7", "--progress=false")
  return str(out)


def save_run(run: str, exp, params) -> str:
  """``params`` saved as the best checkpoint of a run of ``exp`` in ``run``."""
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  checkpoint.save(run, "best", 0, {"params": params}, {
      "experiment": exp.name, "config": dataclasses.asdict(exp), "seed": 0, "step": 0})
  return run


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
  """An initialised C4 net of the launchers' tiny widths, saved as a run's best
  checkpoint with the voxel subdivision training on ``tiny_data`` would pick."""
  import jax  # pylint: disable=g-import-not-at-top
  from emdjax import configs  # pylint: disable=g-import-not-at-top
  from emdjax.data import voxel  # pylint: disable=g-import-not-at-top
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.sim.config import SimConfig  # pylint: disable=g-import-not-at-top
  exp = configs.experiment("C4")
  spacing = SimConfig(grid=TINY_GRID).spacing
  exp = dataclasses.replace(
      exp, model=dataclasses.replace(exp.model, features=TINY_FEATURES),
      voxel=dataclasses.replace(exp.voxel, subdivide=voxel.subdivision_for(spacing, exp.voxel)))
  run = str(tmp_path_factory.mktemp("runs") / "C4")
  return save_run(run, exp, emd.init(jax.random.key(0), exp.model))


def write_flat_dataset(path, num=6, length=3, grid=6, seed=0):
  """A complete hand-made dataset of flat cloths, slightly shifted per step: enough for
  the sampler and the loader, without a simulator."""
  from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
  rs = np.random.default_rng(seed)
  splits = {"train": (0, 4), "test": (4, 5), "validation": (5, 6)}
  w = dataset.DatasetWriter(str(path), {"tiny": True}, num, length, grid * grid, num, splits)
  xs = np.linspace(-0.5, 0.5, grid)
  flat = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.full((grid, grid), 0.02)], -1)
  vertices = np.broadcast_to(flat.reshape(1, 1, -1, 3), (num, length + 1, grid * grid, 3))
  vertices = vertices + rs.normal(0, 0.01, vertices.shape) * [1, 1, 0]
  actions = rs.uniform(-0.5, 0.5, (num, length, 6))
  w.write_chunk(0, vertices, actions, np.ones((num, length)), rejected=0)
  w.finalize()
  return str(path)


@pytest.fixture(scope="session")
def flat_data(tmp_path_factory):
  """``write_flat_dataset`` once per test process (read-only for the tests)."""
  return write_flat_dataset(tmp_path_factory.mktemp("flat") / "data")
