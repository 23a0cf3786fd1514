"""Tests of emdjax.data.compact: a float16 copy in small files that loads like the original."""

import os

import numpy as np
import pytest

from emdjax.data import compact, dataset

SPLITS = {"train": (0, 5), "test": (5, 6), "validation": (6, 7)}


def _dataset(path, same_start=True):
  gen = np.random.default_rng(0)
  w = dataset.DatasetWriter(path, {"a": 1}, 7, 3, 9, 2, SPLITS, extra={"seed": 0})
  flat = gen.uniform(-0.7, 0.7, (9, 3)).astype(np.float32)
  for c in range(w.num_chunks):
    sl = w.chunk_slice(c)
    n = sl.stop - sl.start
    v = gen.uniform(-1.4, 1.4, (n, 4, 9, 3)).astype(np.float32)
    v[:, 0] = flat
    if not same_start:
      v[0, 0, 0, 0] += 0.1
    w.write_chunk(c, v, gen.normal(size=(n, 3, 6)), np.ones((n, 3)), rejected=c)
  w.finalize({"generation": {"wall_s": 1.0}})


def test_pack_unpack_roundtrip(tmp_path):
  src, packed, out = (str(tmp_path / n) for n in ("src", "packed", "out"))
  _dataset(src)
  # 3 states x 9 vertices x 3 x 2 bytes = 162 bytes a sequence: 2 sequences a file.
  record = compact.pack(src, packed, max_file_mb=400 / 2**20)
  assert record["parts"] == [[0, 2], [2, 4], [4, 6], [6, 7]]
  assert sorted(os.listdir(packed)) == ["actions.npy", "hands.npy", "meta.json"] + [
      f"vertices_part{k:02d}.npy" for k in range(4)]
  assert 0 < record["max_abs_error_m"] <= 1.4 * 2**-11
  meta = compact.unpack(packed, out)
  assert meta["compact"]["dtype"] == "float16" and meta["complete"] is True
  for split in ("train", "test", "validation"):
    a, b = dataset.load(src, split), dataset.load(out, split)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.hands, b.hands)
    np.testing.assert_array_equal(a.vertices[:, 0], b.vertices[:, 0])  # exact
    np.testing.assert_allclose(a.vertices, b.vertices, rtol=0, atol=record["max_abs_error_m"])
  # The generator reopens the rebuilt copy as complete (it has no progress.json): a run
  # with the same spec returns at once instead of failing or writing.
  assert not os.path.exists(os.path.join(out, "progress.json"))
  again = dataset.DatasetWriter(out, {"a": 1}, 7, 3, 9, 2, SPLITS)
  assert again.complete and again.chunks_done == again.num_chunks == 4
  assert again.rejected == [0, 1, 2, 3]
  # Nothing is overwritten.
  with pytest.raises(FileExistsError):
    compact.pack(src, packed)
  with pytest.raises(FileExistsError):
    compact.unpack(packed, out)


def test_bad_inputs(tmp_path):
  src = str(tmp_path / "src")
  _dataset(src, same_start=False)
  with pytest.raises(ValueError, match="start state"):
    compact.pack(src, str(tmp_path / "p"))
  assert not os.path.exists(tmp_path / "p")
  with pytest.raises(ValueError, match="not a compact dataset"):
    compact.unpack(src, str(tmp_path / "o"))
  _dataset(str(tmp_path / "ok"))
  compact.pack(str(tmp_path / "ok"), str(tmp_path / "p2"))
  os.remove(tmp_path / "p2" / "vertices_part00.npy")
  with pytest.raises(ValueError, match="vertex parts"):
    compact.unpack(str(tmp_path / "p2"), str(tmp_path / "o2"))
