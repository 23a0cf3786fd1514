"""A compact copy of a dataset that fits the device machine's transfer limits.

Datasets are generated on the GPU machine, whose files come back in pieces of at most
16 MiB (``../shared/gpu/README.md``). ``pack`` writes a complete dataset as

* ``meta.json``: the dataset's metadata, plus a ``compact`` record of how it was packed,
* ``actions.npy``, ``hands.npy``: unchanged,
* ``vertices_partK.npy``: float16 vertex positions of states ``1..L`` (state 0 of every
  sequence is the flat spread cloth, checked and not stored), cut along the sequence
  axis into files of at most ``max_file_mb`` MiB.

float16 keeps 11 significant bits: positions within 1.4 m of the origin round to
at most 0.5 mm (the voxels are 4.4 cm wide). ``unpack`` rebuilds a dataset directory
that ``dataset.load`` reads (float32 vertices, state 0 restored exactly); its
``meta.json`` records the packing in ``compact``.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
from typing import Any

import numpy as np

from emdjax.data import dataset

_PART = "vertices_part{:02d}.npy"


def _flat_state(vertices: np.memmap) -> np.ndarray:
  """State 0 shared by every sequence, or ValueError if the sequences differ there."""
  first = np.asarray(vertices[0, 0])
  for start in range(0, vertices.shape[0], 256):
    block = np.asarray(vertices[start:start + 256, 0])
    if not np.array_equal(block, np.broadcast_to(first, block.shape)):
      raise ValueError("pack: the sequences do not share one start state; this format "
                       "stores state 0 once")
  return first


def pack(src: str, dst: str, max_file_mb: float = 15.0) -> dict[str, Any]:
  """Writes the compact copy of the complete dataset ``src`` into the new dir ``dst``.

  Returns:
    The ``compact`` record (parts, sizes, maximum rounding error in metres).

  Raises:
    FileExistsError: ``dst`` exists (nothing is overwritten).
    IncompleteDatasetError, FileNotFoundError: ``src`` is not a complete dataset.
  """
  meta = dataset.load_meta(src)
  if meta.get("complete") is not True:
    raise dataset.IncompleteDatasetError(f"pack: dataset at {src!r} is incomplete")
  if os.path.exists(dst):
    raise FileExistsError(f"pack: {dst!r} exists; choose a new directory")
  vertices = np.load(os.path.join(src, "vertices.npy"), mmap_mode="r")
  flat = _flat_state(vertices)
  n = vertices.shape[0]
  per_sequence = (vertices.shape[1] - 1) * int(np.prod(vertices.shape[2:])) * 2
  rows = max(1, int(max_file_mb * 2**20 // per_sequence))
  tmp = dst + ".partial"
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  parts, error = [], 0.0
  for k, start in enumerate(range(0, n, rows)):
    block = np.asarray(vertices[start:start + rows, 1:], np.float32)
    half = block.astype(np.float16)
    error = max(error, float(np.max(np.abs(half.astype(np.float32) - block), initial=0.0)))
    np.save(os.path.join(tmp, _PART.format(k)), half)
    parts.append([start, min(start + rows, n)])
  for name in ("actions", "hands"):
    shutil.copyfile(os.path.join(src, f"{name}.npy"), os.path.join(tmp, f"{name}.npy"))
  record = {"parts": parts, "dtype": "float16", "state0": flat.tolist(),
            "shape": list(vertices.shape), "max_abs_error_m": error}
  with open(os.path.join(tmp, "meta.json"), "w") as f:
    json.dump({**meta, "compact": record}, f, indent=2, sort_keys=True)
  os.replace(tmp, dst)
  return record


def unpack(src: str, dst: str) -> dict[str, Any]:
  """Rebuilds the dataset directory ``dst`` from the compact copy ``src``.

  Returns:
    The rebuilt dataset's metadata.

  Raises:
    FileExistsError: ``dst`` exists.
    ValueError: ``src`` is not a compact copy, or a part is missing or misshapen.
  """
  meta = dataset.load_meta(src)
  record = meta.get("compact")
  if not isinstance(record, dict):
    raise ValueError(f"unpack: {src!r} is not a compact dataset (no 'compact' in meta.json)")
  if os.path.exists(dst):
    raise FileExistsError(f"unpack: {dst!r} exists; choose a new directory")
  shape = tuple(record["shape"])
  found = sorted(glob.glob(os.path.join(src, "vertices_part*.npy")))
  if len(found) != len(record["parts"]):
    raise ValueError(f"unpack: {src!r} holds {len(found)} vertex parts, meta.json lists "
                     f"{len(record['parts'])}")
  tmp = dst + ".partial"
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  out = np.lib.format.open_memmap(os.path.join(tmp, "vertices.npy"), mode="w+",
                                  dtype=np.float32, shape=shape)
  out[:, 0] = np.asarray(record["state0"], np.float32)
  for k, (start, stop) in enumerate(record["parts"]):
    part = np.load(os.path.join(src, _PART.format(k)))
    if part.shape != (stop - start, shape[1] - 1, *shape[2:]):
      raise ValueError(f"unpack: {_PART.format(k)} has shape {part.shape}, expected "
                       f"{(stop - start, shape[1] - 1, *shape[2:])}")
    out[start:stop, 1:] = part.astype(np.float32)
  out.flush()
  del out
  for name in ("actions", "hands"):
    shutil.copyfile(os.path.join(src, f"{name}.npy"), os.path.join(tmp, f"{name}.npy"))
  meta = dict(meta)
  meta["compact"] = {k: v for k, v in record.items() if k != "state0"}
  meta["compact"]["unpacked_from"] = os.path.abspath(src)
  with open(os.path.join(tmp, "meta.json"), "w") as f:
    json.dump(meta, f, indent=2, sort_keys=True)
  os.replace(tmp, dst)
  return meta
