"""Tests of emdjax.data.dataset: splits, memmap loading, writer safety."""

import os

import numpy as np
import pytest

from emdjax.data import dataset

SPLITS = {"train": (0, 3), "test": (3, 4), "validation": (4, 5)}


def _write(path, spec=None, chunks=None):
  w = dataset.DatasetWriter(path, spec or {"a": 1}, 5, 2, 4, 2, SPLITS, extra={"seed": 0})
  for c in range(w.chunks_done, w.num_chunks if chunks is None else chunks):
    sl = w.chunk_slice(c)
    n = sl.stop - sl.start
    v = np.arange(sl.start, sl.stop, dtype=np.float32)[:, None, None, None] * np.ones((n, 3, 4, 3))
    w.write_chunk(c, v, np.zeros((n, 2, 6)), np.ones((n, 2)), rejected=c)
  return w


def test_roundtrip_and_splits(tmp_path):
  path = str(tmp_path / "d")
  w = _write(path)
  meta = w.finalize({"extra_stat": 1})
  assert meta["rejected"] == 0 + 1 + 2 and meta["complete"] is True
  assert dataset.split_range(dataset.load_meta(path), "val") == (4, 5)
  train = dataset.load(path, "train")
  assert isinstance(train, dataset.Split)
  assert isinstance(train.vertices, np.memmap)  # memory-mapped, not read
  np.testing.assert_array_equal(train.vertices[:, 0, 0, 0], [0, 1, 2])
  np.testing.assert_array_equal(dataset.load(path, "test").vertices[:, 0, 0, 0], [3])
  np.testing.assert_array_equal(dataset.load(path, "validation").vertices[:, 0, 0, 0], [4])
  assert train.hands.dtype == np.int32 and train.actions.dtype == np.float32
  with pytest.raises(ValueError, match="split must be one of"):
    dataset.load(path, "dev")


def test_incomplete_is_not_loadable_and_resumes(tmp_path):
  path = str(tmp_path / "d")
  _write(path, chunks=1)
  with pytest.raises(dataset.IncompleteDatasetError):
    dataset.load(path, "train")
  w = dataset.DatasetWriter(path, {"a": 1}, 5, 2, 4, 2, SPLITS)
  assert w.chunks_done == 1 and not w.complete
  with pytest.raises(ValueError, match="out of order"):
    w.write_chunk(2, np.zeros((1, 3, 4, 3)), np.zeros((1, 2, 6)), np.ones((1, 2)), 0)
  with pytest.raises(RuntimeError, match="chunks written"):
    w.finalize()
  _write(path).finalize()
  np.testing.assert_array_equal(dataset.load(path, "train").vertices[:, 0, 0, 0], [0, 1, 2])


def test_finished_vertices_of_a_dataset_complete_or_not(tmp_path):
  path = str(tmp_path / "d")
  w = _write(path, chunks=0)
  with pytest.raises(ValueError, match="no finished sequence"):
    dataset.finished_vertices(path)
  _write(path, chunks=2)  # 4 of 5 sequences
  got = dataset.finished_vertices(path)
  assert got.shape == (4, 3, 4, 3) and isinstance(got, np.memmap)
  np.testing.assert_array_equal(got[:, 0, 0, 0], [0, 1, 2, 3])
  _write(path).finalize()
  assert dataset.finished_vertices(path).shape[0] == 5
  with pytest.raises(FileNotFoundError, match="no dataset"):
    dataset.finished_vertices(str(tmp_path / "nothing"))
  del w


def test_refusals(tmp_path):
  path = str(tmp_path / "d")
  _write(path).finalize()
  with pytest.raises(ValueError, match="different dataset.*a: 1 -> 2"):
    dataset.DatasetWriter(path, {"a": 2}, 5, 2, 4, 2, SPLITS)
  with pytest.raises(FileNotFoundError, match="no dataset"):
    dataset.load(str(tmp_path / "nothing"), "train")
  f = tmp_path / "file"
  f.write_text("x")
  with pytest.raises(ValueError, match="not a directory"):
    dataset.DatasetWriter(str(f), {"a": 1}, 5, 2, 4, 2, SPLITS)
  w = dataset.DatasetWriter(str(tmp_path / "e"), {"a": 1}, 5, 2, 4, 2, SPLITS)
  with pytest.raises(ValueError, match="vertices has shape"):
    w.write_chunk(0, np.zeros((2, 3, 5, 3)), np.zeros((2, 2, 6)), np.ones((2, 2)), 0)
  assert w.chunks_done == 0
  assert os.path.exists(os.path.join(path, "progress.json"))
