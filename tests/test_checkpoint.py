"""Tests of emdjax.train.checkpoint: round trip, missing, corrupt and mismatched checkpoints."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax.model import emd
from emdjax.train import checkpoint

from conftest import TINY_MODEL as TINY


def _meta(cfg, step):
  return {"experiment": "tiny", "config": {"model": dataclasses.asdict(cfg)}, "seed": 0,
          "step": step, "versions": checkpoint.versions()}


@pytest.fixture(scope="module")
def params():
  return jax.jit(emd.init, static_argnums=1)(jax.random.key(0), TINY)


def test_round_trip_and_load_params(tmp_path, params):
  for step in (5, 10, 15):
    checkpoint.save(str(tmp_path), "last", step, {"params": params, "train_state": {
        "step": jnp.int32(step)}}, _meta(TINY, step))
  assert checkpoint.steps(str(tmp_path), "last") == [10, 15]  # two kept
  checkpoint.save(str(tmp_path), "best", 10, {"params": params}, _meta(TINY, 10))
  loaded, meta = checkpoint.load_params(str(tmp_path), "best")
  jax.tree.map(np.testing.assert_array_equal, loaded, params)
  assert meta["step"] == 10 and meta["versions"]["jax"] == jax.__version__
  assert checkpoint.model_config_from_dict(meta["config"]["model"]) == TINY
  last, meta = checkpoint.load_params(str(tmp_path), "last")
  assert meta["step"] == 15
  checkpoint.delete_after(str(tmp_path), "last", 10)
  assert checkpoint.steps(str(tmp_path), "last") == [10]


def test_missing_checkpoint(tmp_path):
  with pytest.raises(FileNotFoundError, match="no 'best' checkpoint"):
    checkpoint.load_params(str(tmp_path / "nothing"))
  with pytest.raises(ValueError, match="kind must be one of"):
    checkpoint.steps(str(tmp_path), "newest")


def test_other_shape_is_an_error(tmp_path, params):
  checkpoint.save(str(tmp_path), "best", 1, {"params": params}, _meta(TINY, 1))
  bigger = dataclasses.replace(TINY, features=(4, 4, 4, 4, 4, 16))
  with pytest.raises(ValueError, match="does not fit"):
    checkpoint.restore(str(tmp_path), "best", {"params": emd.abstract_params(bigger)})
  # Metadata claiming another configuration than the arrays: caught too.
  checkpoint.save(str(tmp_path), "best", 2, {"params": params}, _meta(bigger, 2))
  with pytest.raises(ValueError, match="does not fit"):
    checkpoint.load_params(str(tmp_path))


def test_corrupt_checkpoint_is_an_error(tmp_path, params):
  checkpoint.save(str(tmp_path), "best", 1, {"params": params}, _meta(TINY, 1))
  state_dir = tmp_path / "checkpoints" / "best" / "1" / "params"
  for root, _, files in os.walk(state_dir):
    for f in files:
      with open(os.path.join(root, f), "wb") as fh:
        fh.write(b"garbage")
  with pytest.raises(ValueError, match="corrupt"):
    checkpoint.load_params(str(tmp_path))
  meta_dir = tmp_path / "checkpoints" / "best" / "1" / "metadata"
  for root, _, files in os.walk(meta_dir):
    for f in files:
      with open(os.path.join(root, f), "w") as fh:
        fh.write("{not json")
  with pytest.raises(ValueError, match="unreadable metadata"):
    checkpoint.load_params(str(tmp_path))
