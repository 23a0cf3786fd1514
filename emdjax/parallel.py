"""Several local devices: which ones, a 1-D mesh over them, a leading axis split on it.

Three places outgrow one device (issue 8): data generation (worlds), ablation
training (seeds) and batch planning (tasks). Each has a leading axis of independent
items, so all three use one shape of parallelism: a 1-D ``jax.sharding.Mesh`` whose
single axis splits that leading axis into equal contiguous shares, one per device.

- ``select_devices(spec)`` turns a flag (``"all"``, a count ``"2"``, a list of
  indices ``"0,1"``) into devices of ``jax.local_devices()``.
- ``make_mesh(devices)`` is the 1-D mesh; ``batch_sharding`` / ``replicated`` its
  two shardings (split the leading axis / a full copy on every device).
- ``pad_to_multiple`` repeats the last item so the leading axis divides the device
  count; ``unpad`` drops the repeats again. Repeating a real item (rather than
  adding zeros) keeps padded rows valid inputs: no NaN, no division by zero, and a
  typed PRNG key array pads like any other array.

One device is the identity case: callers fall back to their one-device code path,
so results there are exactly those of the code before this module.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np

AXIS = "batch"


def _local(devices: Sequence[jax.Device] | None) -> list[jax.Device]:
  return list(jax.local_devices() if devices is None else devices)


def select_devices(spec: str | int | Sequence[int] | None = "all",
                   available: Sequence[jax.Device] | None = None) -> list[jax.Device]:
  """The devices a ``--devices`` flag names.

  Args:
    spec: ``"all"`` or None (every local device); a count, as an int or a string of
      digits (``4``, ``"4"``: the first four); or indices into ``available``, as a
      sequence of ints or a comma-separated string (``"0,1"``; ``"1,"`` for device 1
      alone).
    available: the devices to choose from (default: ``jax.local_devices()``).

  Returns:
    The chosen devices, in the order given (a count keeps the local order).

  Raises:
    ValueError: naming ``devices`` for an unparsable spec, a count below 1 or above
      the number available, an index out of range, or a repeated index.
  """
  pool = _local(available)
  if spec is None or (isinstance(spec, str) and spec.strip().lower() == "all"):
    return pool
  if isinstance(spec, bool):
    raise ValueError(f"devices must be 'all', a count or indices, got {spec!r}")
  if isinstance(spec, (int, np.integer)):
    return _first(pool, int(spec))
  if isinstance(spec, str):
    text = spec.strip()
    if "," not in text:
      if not text.isdigit():
        raise ValueError(f"devices must be 'all', a count like '4' or indices like '0,1', "
                         f"got {spec!r}")
      return _first(pool, int(text))
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts or not all(p.isdigit() for p in parts):
      raise ValueError(f"devices indices must be non-negative integers separated by "
                       f"commas, got {spec!r}")
    indices = [int(p) for p in parts]
  else:
    indices = list(spec)
    if any(isinstance(i, bool) or not isinstance(i, (int, np.integer)) for i in indices):
      raise ValueError(f"devices indices must be integers, got {spec!r}")
    indices = [int(i) for i in indices]
    if not indices:
      raise ValueError("devices must name at least one device, got an empty sequence")
  bad = [i for i in indices if not 0 <= i < len(pool)]
  if bad:
    raise ValueError(f"devices indices {bad} are out of range: {len(pool)} device(s) "
                     f"available ({_names(pool)})")
  if len(set(indices)) != len(indices):
    raise ValueError(f"devices indices must not repeat, got {indices}")
  return [pool[i] for i in indices]


def _first(pool: list[jax.Device], count: int) -> list[jax.Device]:
  if count < 1:
    raise ValueError(f"devices count must be >= 1, got {count}")
  if count > len(pool):
    raise ValueError(f"devices count {count} exceeds the {len(pool)} device(s) available "
                     f"({_names(pool)})")
  return pool[:count]


def _names(pool: Sequence[jax.Device]) -> str:
  return ", ".join(f"{d.platform}:{d.id}" for d in pool)


def make_mesh(devices: Sequence[jax.Device], axis_name: str = AXIS) -> jax.sharding.Mesh:
  """A 1-D mesh over ``devices`` with the single axis ``axis_name``.

  Raises:
    ValueError: ``devices`` is empty or repeats a device.
  """
  devices = list(devices)
  if not devices:
    raise ValueError("devices must hold at least one device")
  if len({(d.platform, d.id) for d in devices}) != len(devices):
    raise ValueError(f"devices must not repeat a device, got {_names(devices)}")
  return jax.sharding.Mesh(np.array(devices, dtype=object), (axis_name,))


def as_mesh(devices=None) -> jax.sharding.Mesh:
  """A 1-D mesh over a sequence of devices, or a 1-D mesh returned as is; None: all
  local devices.

  Raises:
    ValueError: a mesh of more than one axis, or as ``make_mesh``.
  """
  if isinstance(devices, jax.sharding.Mesh):
    if len(devices.axis_names) != 1:
      raise ValueError(f"devices must be a 1-D mesh, got axes {devices.axis_names}")
    return devices
  return make_mesh(select_devices("all") if devices is None else devices)


def batch_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  """Leading axis split over the mesh's (single) axis, the rest whole."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(mesh.axis_names[0]))


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  """A full copy on every device of the mesh."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def leading_size(tree: Any) -> int:
  """The common leading-axis length of every leaf of ``tree``.

  Raises:
    ValueError: ``tree`` has no array leaves, a scalar leaf, or leaves of different
      leading lengths.
  """
  leaves = jax.tree.leaves(tree)
  if not leaves:
    raise ValueError("tree must hold at least one array")
  sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
  if None in sizes:
    raise ValueError("tree leaves must all have a leading axis (found a scalar)")
  if len(sizes) != 1:
    raise ValueError(f"tree leaves must share one leading length, got {sorted(sizes)}")
  return sizes.pop()


def padded_size(n: int, multiple: int) -> int:
  """``n`` rounded up to a multiple of ``multiple`` (both >= 1)."""
  for name, value in (("n", n), ("multiple", multiple)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
      raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
  return -(-int(n) // int(multiple)) * int(multiple)


def pad_to_multiple(tree: Any, multiple: int) -> tuple[Any, int]:
  """Pads every leaf's leading axis to a multiple of ``multiple`` by repeating its
  last item.

  Args:
    tree: pytree of arrays (NumPy or JAX, typed PRNG keys included) sharing a
      leading length ``n >= 1``.
    multiple: e.g. the device count.

  Returns:
    ``(padded, n)``: the padded tree (unchanged when ``n`` already divides) and the
    original length, for ``unpad``.
  """
  n = leading_size(tree)
  total = padded_size(n, multiple)
  if total == n:
    return tree, n
  index = np.minimum(np.arange(total), n - 1)
  return jax.tree.map(lambda x: x[index], tree), n


def unpad(tree: Any, n: int) -> Any:
  """The first ``n`` items of every leaf (undoes ``pad_to_multiple``)."""
  return jax.tree.map(lambda x: x[:n], tree)


def shard_leading(tree: Any, mesh: jax.sharding.Mesh) -> Any:
  """``tree`` on the mesh, each leaf's leading axis split into equal shares.

  Raises:
    ValueError: the leading length does not divide the mesh size (pad first).
  """
  n = leading_size(tree)
  if n % mesh.size:
    raise ValueError(f"tree leading length {n} is not a multiple of the {mesh.size} "
                     f"devices; pad it with pad_to_multiple first")
  return jax.device_put(tree, batch_sharding(mesh))


__all__ = [
    "AXIS", "batch_sharding", "leading_size", "make_mesh", "pad_to_multiple",
    "padded_size", "replicated", "select_devices", "shard_leading", "unpad",
]
