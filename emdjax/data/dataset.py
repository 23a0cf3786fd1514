"""The on-disk dataset of manipulation sequences, and its in-memory split.

A dataset is a directory:

* ``meta.json``: format version, every ``SimConfig`` and ``GenerateConfig`` field, the
  seed, library versions, grid and vertex count, split ranges and sizes, rejected
  (diverged and redrawn) sequence counts, generation stats, and ``"complete": true``
  once every array is written and flushed (written last, atomically).
* ``vertices.npy`` float32 ``[N, L + 1, V, 3]``: state ``i`` of each sequence in the
  network frame of that state (frame shifted by each grasping manipulation's
  displacement; ``emdjax.sim.backends.shift_to_next_frame``).
* ``actions.npy`` float32 ``[N, L, 6]``: manipulation ``i`` in the frame of state
  ``i``; a one-handed manipulation has ``g2 == g1``.
* ``hands.npy`` int32 ``[N, L]``: hands used (1 or 2).
* ``progress.json`` (while generating): chunks written, and per-chunk rejected counts.

Sequences ``[0, num_train)`` are the training split, then ``num_test`` test
sequences, then ``num_val`` validation sequences.

Writing is resumable: arrays are preallocated ``.npy`` memmaps, a chunk is flushed
before ``progress.json`` (replaced atomically) records it, and a restarted writer
with the same ``spec`` continues after the last recorded chunk. A directory holding a
dataset of another spec is refused and left untouched.
"""

from __future__ import annotations

import json
import os
from typing import Any, NamedTuple

import jax
import numpy as np

FORMAT_VERSION = 1
SPLITS = ("train", "test", "validation")
_ALIASES = {"val": "validation", "valid": "validation"}
_ARRAYS = ("vertices", "actions", "hands")


class Split(NamedTuple):
  """One split (train, test or validation) of a dataset: a pytree of arrays.

  vertices: [N, L + 1, V, 3] float32, metres; state ``i`` of sequence ``n`` in the
    network's frame of that state (the frame shifts by each manipulation's
    displacement, paper Data Generation). ``V = grid**2``, vertex ``ix * grid + iy``.
  actions: [N, L, 6] float32, ``(g1x, g1y, g2x, g2y, dx, dy)`` of manipulation ``i``
    in the frame of state ``i``; a one-handed manipulation has ``g2 == g1``.
  hands: [N, L] int32, number of hands used (1 or 2).
  """

  vertices: jax.typing.ArrayLike
  actions: jax.typing.ArrayLike
  hands: jax.typing.ArrayLike


class IncompleteDatasetError(RuntimeError):
  """The directory holds a dataset whose generation has not finished."""


def _write_json(path: str, obj: Any) -> None:
  """Writes JSON atomically: a reader sees the old or the new file, never half."""
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=2, sort_keys=True)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def _read_json(path: str) -> Any:
  with open(path) as f:
    return json.load(f)


def load_meta(path: str) -> dict:
  """The metadata of the dataset at ``path`` (complete or not).

  Raises:
    FileNotFoundError: if ``path/meta.json`` does not exist.
  """
  meta_path = os.path.join(path, "meta.json")
  if not os.path.isfile(meta_path):
    raise FileNotFoundError(f"no dataset at {path!r} (missing meta.json)")
  return _read_json(meta_path)


def split_range(meta: dict, split: str) -> tuple[int, int]:
  """``(start, stop)`` sequence indices of ``split`` ("train", "test", "validation").

  Raises:
    ValueError: naming the split if it is unknown.
  """
  name = _ALIASES.get(split, split)
  if name not in SPLITS:
    raise ValueError(f"split must be one of {SPLITS} (or 'val'), got {split!r}")
  start, stop = meta["splits"][name]
  return int(start), int(stop)


def _check_format(meta: dict, path: str) -> None:
  """Raises ``ValueError`` unless the dataset's ``format_version`` is this code's."""
  if meta.get("format_version") != FORMAT_VERSION:
    raise ValueError(f"dataset at {path!r} has format_version "
                     f"{meta.get('format_version')!r}; this code reads {FORMAT_VERSION}")


def load(path: str, split: str) -> Split:
  """One split of a complete dataset, memory-mapped (nothing is read until used).

  Args:
    path: the dataset directory.
    split: "train", "test" or "validation" ("val").

  Returns:
    A ``Split`` of read-only ``np.memmap`` slices.

  Raises:
    FileNotFoundError: no dataset at ``path``.
    IncompleteDatasetError: generation of this dataset has not finished.
    ValueError: unknown split or an unsupported format version.
  """
  meta = load_meta(path)
  if meta.get("complete") is not True:
    raise IncompleteDatasetError(
        f"dataset at {path!r} is incomplete (generation was interrupted or is running); "
        f"rerun the generator with the same arguments to finish it")
  _check_format(meta, path)
  start, stop = split_range(meta, split)
  arrays = [np.load(os.path.join(path, f"{name}.npy"), mmap_mode="r")[start:stop]
            for name in _ARRAYS]
  return Split(*arrays)


def finished_vertices(path: str) -> np.ndarray:
  """Vertex states of the sequences written so far, of a dataset complete or not.

  For benchmarks and probes that need realistic (folded) cloth states before a
  dataset is finished; training and evaluation use ``load``, which refuses an
  incomplete dataset.

  Returns:
    A read-only memory map [N, L + 1, V, 3] of the first ``chunks_done`` chunks.

  Raises:
    FileNotFoundError: no dataset at ``path``.
    ValueError: an unsupported format version, or no chunk written yet.
  """
  meta = load_meta(path)
  _check_format(meta, path)
  if meta.get("complete") is True:
    done = int(meta["num_sequences"])
  else:
    progress = _read_json(os.path.join(path, "progress.json"))
    done = min(int(progress["chunks_done"]) * int(meta["chunk_size"]),
               int(meta["num_sequences"]))
  if done == 0:
    raise ValueError(f"dataset at {path!r} has no finished sequence yet")
  return np.load(os.path.join(path, "vertices.npy"), mmap_mode="r")[:done]


class DatasetWriter:
  """Preallocated, resumable writer of one dataset directory.

  ``spec`` is the JSON-able description that must match for a resume (configs,
  seed, chunking); ``extra`` (versions, backend) is stored but not compared.
  """

  def __init__(self, path: str, spec: dict, num_sequences: int, length: int,
               num_vertices: int, chunk_size: int, splits: dict[str, tuple[int, int]],
               extra: dict | None = None):
    if chunk_size < 1:
      raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    self.path = path
    self.spec = json.loads(json.dumps(spec))  # normalized (tuples -> lists)
    self.num_sequences = num_sequences
    self.chunk_size = chunk_size
    self.num_chunks = -(-num_sequences // chunk_size)
    self.shapes = {
        "vertices": ((num_sequences, length + 1, num_vertices, 3), np.float32),
        "actions": ((num_sequences, length, 6), np.float32),
        "hands": ((num_sequences, length), np.int32),
    }
    meta_path = os.path.join(path, "meta.json")
    if os.path.exists(path) and not os.path.isdir(path):
      raise ValueError(f"output path {path!r} exists and is not a directory")
    if os.path.isfile(meta_path):
      meta = _read_json(meta_path)
      if meta.get("spec") != self.spec or meta.get("format_version") != FORMAT_VERSION:
        diff = _spec_diff(meta.get("spec", {}), self.spec)
        raise ValueError(
            f"output path {path!r} holds a different dataset (differs in: {diff}); "
            f"choose another path or delete it")
      self.complete = meta.get("complete") is True
      self._meta = meta
      if self.complete and "rejected_per_chunk" in meta:
        # A complete dataset records its chunks in meta.json; a copy rebuilt by
        # compact.unpack has no progress.json.
        self.rejected = [int(r) for r in meta["rejected_per_chunk"]]
      else:
        progress = _read_json(os.path.join(path, "progress.json"))
        self.rejected = [int(r) for r in progress["rejected"]]
      mode = "r" if self.complete else "r+"
      self._arrays = {n: np.load(os.path.join(path, f"{n}.npy"), mmap_mode=mode)
                      for n in _ARRAYS}
      return
    if os.path.isdir(path) and os.listdir(path):
      raise ValueError(f"output path {path!r} is a non-empty directory without a dataset "
                       f"(no meta.json); refusing to write into it")
    os.makedirs(path, exist_ok=True)
    self.complete = False
    self.rejected = []
    self._meta = {
        "format_version": FORMAT_VERSION, "complete": False, "spec": self.spec,
        "num_sequences": num_sequences, "length": length, "num_vertices": num_vertices,
        "chunk_size": chunk_size, "num_chunks": self.num_chunks,
        "splits": {k: list(v) for k, v in splits.items()},
        "split_sizes": {k: v[1] - v[0] for k, v in splits.items()},
        **(extra or {}),
    }
    # Meta first (complete: false), so a half-created directory is recognised.
    _write_json(meta_path, self._meta)
    self._arrays = {}
    for name, (shape, dtype) in self.shapes.items():
      arr = np.lib.format.open_memmap(os.path.join(path, f"{name}.npy"), mode="w+",
                                      dtype=dtype, shape=shape)
      arr.flush()
      self._arrays[name] = arr
    _write_json(os.path.join(path, "progress.json"), {"chunks_done": 0, "rejected": []})

  @property
  def chunks_done(self) -> int:
    """Chunks fully written and flushed."""
    return len(self.rejected)

  def chunk_slice(self, chunk: int) -> slice:
    """Sequence indices of chunk ``chunk``."""
    return slice(chunk * self.chunk_size,
                 min((chunk + 1) * self.chunk_size, self.num_sequences))

  def write_chunk(self, chunk: int, vertices: np.ndarray, actions: np.ndarray,
                  hands: np.ndarray, rejected: int) -> None:
    """Writes and flushes chunk ``chunk`` (must be the next one), then records it."""
    if self.complete:
      raise RuntimeError(f"dataset at {self.path!r} is complete; nothing to write")
    if chunk != self.chunks_done:
      raise ValueError(f"chunk {chunk} written out of order; next is {self.chunks_done}")
    sl = self.chunk_slice(chunk)
    n = sl.stop - sl.start
    for name, value in (("vertices", vertices), ("actions", actions), ("hands", hands)):
      shape, dtype = self.shapes[name]
      value = np.asarray(value)
      if value.shape != (n, *shape[1:]):
        raise ValueError(f"chunk {chunk} {name} has shape {value.shape}, expected "
                         f"{(n, *shape[1:])}")
      self._arrays[name][sl] = value.astype(dtype)
      self._arrays[name].flush()
    self.rejected.append(int(rejected))
    _write_json(os.path.join(self.path, "progress.json"),
                {"chunks_done": self.chunks_done, "rejected": self.rejected})

  def finalize(self, stats: dict | None = None) -> dict:
    """Marks the dataset complete (after checking every chunk is written); returns meta."""
    if self.complete:
      return self._meta
    if self.chunks_done != self.num_chunks:
      raise RuntimeError(f"{self.chunks_done} of {self.num_chunks} chunks written")
    meta = dict(self._meta)
    meta["rejected"] = int(sum(self.rejected))
    meta["rejected_per_chunk"] = self.rejected
    meta.update(stats or {})
    meta["complete"] = True
    _write_json(os.path.join(self.path, "meta.json"), meta)
    self._meta = meta
    self.complete = True
    return meta

  @property
  def meta(self) -> dict:
    return self._meta


def _spec_diff(old: dict, new: dict, prefix: str = "") -> str:
  """Names of the differing keys of two nested dicts."""
  keys = sorted(set(old) | set(new))
  out = []
  for k in keys:
    a, b = old.get(k), new.get(k)
    if isinstance(a, dict) and isinstance(b, dict):
      d = _spec_diff(a, b, prefix + k + ".")
      if d:
        out.append(d)
    elif a != b:
      out.append(f"{prefix}{k}: {a!r} -> {b!r}")
  return ", ".join(out) or "format version"
