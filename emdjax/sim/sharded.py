"""One batch of worlds split over several simulators (one per GPU), gathered in order.

``ShardedSimulator`` is a ``backends.Simulator`` made of several simulators of one
``SimConfig``. ``simulate`` cuts its B worlds into contiguous shares (sizes differ
by at most one), each simulator rolls its share, all at once from a thread each,
and the results are concatenated in input order. Each world's result depends only on
its own inputs (backends.py: a world steps exactly its own number of steps whatever
its batch-mates do), so a deterministic backend (C MuJoCo) gives the same bytes as
one simulator of the whole batch, and MJX warp on GPUs gives results of the same
statistics (GPU contact and constraint reductions are not bitwise deterministic).

On GPUs the threads mostly wait: each MJX part dispatches its device's steps
asynchronously and blocks (GIL released) in the final ``device_get``. (The world axis
of one MJX program could instead be split with ``shard_map``, but ``MjxSimulator``
owns its compiled program and pools contacts over the worlds of a call: one
simulator per device keeps it unchanged.) On the CPU backend a split gains nothing
over one simulator, whose ``mujoco.batch`` pool already uses every core; it is there
to check the split, byte for byte, without a GPU.

``make_simulator(config, backend, batch_size, devices)`` builds one: for ``"mjx"``
one ``MjxSimulator`` per device of ``devices`` (``emdjax.parallel.select_devices``
spec), for ``"cpu"`` ``devices`` C MuJoCo simulators sharing the CPU threads
(useful to check the split; a single C MuJoCo simulator already uses every core).
``batch_size`` is the worlds of one ``simulate`` call over all devices, so data
generation with the same ``batch_size`` groups the worlds into the same calls as a
one-device run (``generate.simulate_grouped``) and writes the same dataset.

This module imports JAX only for the ``"mjx"`` backend.
"""

from __future__ import annotations

import concurrent.futures
import os
from typing import Any, Sequence

import numpy as np

from emdjax.sim import backends
from emdjax.sim.config import SimConfig


class ShardedSimulator:
  """Several simulators of one config acting as one (``backends.Simulator``).

  Attributes:
    config: the shared ``SimConfig``.
    backend: the shared backend name.
    simulators: the parts, in the order their shares are cut.
    batch_size: worlds per call over all parts (the sum of the parts' batch sizes,
      None when some part takes any batch size).
  """

  def __init__(self, simulators: Sequence[backends.Simulator]):
    simulators = list(simulators)
    if not simulators:
      raise ValueError("simulators must hold at least one simulator")
    configs = {s.config for s in simulators}
    kinds = {s.backend for s in simulators}
    if len(configs) != 1 or len(kinds) != 1:
      raise ValueError(f"simulators must share one SimConfig and backend, got "
                       f"{len(configs)} configs and backends {sorted(kinds)}")
    self.simulators = simulators
    self.config = simulators[0].config
    self.backend = simulators[0].backend
    sizes = [getattr(s, "batch_size", None) for s in simulators]
    self.batch_size = None if None in sizes else int(sum(sizes))
    # Parts that refill their own slots (MJX) take any number of worlds per call.
    self.refills = all(getattr(sim, "refills", False) for sim in simulators)
    self._pool = concurrent.futures.ThreadPoolExecutor(
        max_workers=len(simulators), thread_name_prefix="sim-shard")

  @property
  def peak_usage(self) -> dict[str, int]:
    """The largest buffer demand and capacity of any part's last batch (MJX parts
    record them in ``peak_usage``; {} for parts that do not)."""
    out: dict[str, int] = {}
    for sim in self.simulators:
      for key, value in getattr(sim, "peak_usage", {}).items():
        out[key] = max(out.get(key, value), value)
    return out

  @property
  def epa_horizon_worlds(self) -> int:
    """Worlds of all parts whose EPA horizon overflowed (MJX parts count them;
    ``AttributeError`` when no part does, as for a C MuJoCo simulator)."""
    parts = [sim for sim in self.simulators if hasattr(sim, "epa_horizon_worlds")]
    if not parts:
      raise AttributeError("no part of this simulator counts EPA horizon overflows")
    return int(sum(sim.epa_horizon_worlds for sim in parts))

  def shares(self, num_worlds: int) -> list[slice]:
    """The contiguous share of each part in a call of ``num_worlds`` worlds (sizes
    differ by at most one, the first ones larger).

    Raises:
      ValueError: ``num_worlds`` exceeds ``batch_size`` (unless the parts refill).
    """
    if not self.refills and self.batch_size is not None and num_worlds > self.batch_size:
      raise ValueError(f"got {num_worlds} worlds, more than this simulator's batch_size "
                       f"{self.batch_size}")
    base, extra = divmod(num_worlds, len(self.simulators))
    out, start = [], 0
    for i in range(len(self.simulators)):
      stop = start + base + (i < extra)
      out.append(slice(start, stop))
      start = stop
    return out

  def simulate(self, vertices, actions) -> backends.SimResult:
    """See ``backends.Simulator.simulate``: the parts' results, in input order."""
    vertices = np.asarray(vertices)
    actions = np.asarray(actions)
    if vertices.ndim < 1 or actions.ndim < 1 or len(vertices) != len(actions):
      raise ValueError(f"vertices [B, V, 3] and actions [B, 6] must share B, got shapes "
                       f"{vertices.shape} and {actions.shape}")
    work = [(sim, part) for sim, part in zip(self.simulators, self.shares(len(actions)))
            if part.stop > part.start]
    if len(work) == 1:
      return work[0][0].simulate(vertices[work[0][1]], actions[work[0][1]])
    futures = [self._pool.submit(sim.simulate, vertices[part], actions[part])
               for sim, part in work]
    results = [f.result() for f in futures]
    return backends.SimResult(*(np.concatenate([getattr(r, name) for r in results])
                                for name in backends.SimResult._fields))


def make_simulator(config: SimConfig, backend: str = "cpu", batch_size: int | None = None,
                   devices: Any = None, **backend_options: Any) -> backends.Simulator:
  """A simulator whose batches are split over ``devices``.

  Args:
    config: the cloth and motion parameters.
    backend: ``"cpu"`` or ``"mjx"`` (see ``backends.make_simulator``).
    batch_size: worlds per ``simulate`` call over all devices (required for
      ``"mjx"``, where each device compiles ``ceil(batch_size / D)`` worlds).
    devices: None: exactly ``backends.make_simulator`` (one simulator). For
      ``"mjx"``, a ``parallel.select_devices`` spec (``"all"``, ``"0,1"``, a count)
      or a sequence of JAX devices. For ``"cpu"``, a count of C MuJoCo simulators
      (``"all"`` is refused: CPU cores are not devices), the ``nthread`` threads
      (0: all CPUs) split between them.
    **backend_options: passed to every part (see ``backends.make_simulator``).

  Returns:
    A ``backends.Simulator`` (a ``ShardedSimulator`` when ``devices`` is given).

  Raises:
    ValueError: a bad ``devices`` or ``batch_size``, or as ``backends.make_simulator``.
  """
  if devices is None:
    return backends.make_simulator(config, backend, batch_size=batch_size, **backend_options)
  if backend == "cpu":
    return ShardedSimulator(_cpu_parts(config, batch_size, devices, backend_options))
  if backend == "mjx":
    return ShardedSimulator(_mjx_parts(config, batch_size, devices, backend_options))
  raise ValueError(f"backend must be one of {backends.BACKENDS}, got {backend!r}")


def _cpu_parts(config, batch_size, devices, options) -> list[backends.Simulator]:
  count = devices
  if isinstance(count, str) and count.strip().isdigit():
    count = int(count)
  if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
    raise ValueError(f"devices must be a count >= 1 of C MuJoCo simulators for the cpu "
                     f"backend, got {devices!r}")
  count = int(count)
  nthread = options.pop("nthread", 0) or (os.cpu_count() or 1)
  part = None if batch_size is None else -(-batch_size // count)
  return [backends.CpuSimulator(config, batch_size=part,
                                nthread=max(1, nthread // count), **options)
          for _ in range(count)]


def _mjx_parts(config, batch_size, devices, options) -> list[backends.Simulator]:
  import jax  # pylint: disable=g-import-not-at-top
  from emdjax import parallel  # pylint: disable=g-import-not-at-top

  if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
    raise ValueError(f"the mjx backend needs batch_size >= 1, got {batch_size!r}")
  if isinstance(devices, (list, tuple)) and devices and isinstance(devices[0], jax.Device):
    chosen = list(devices)
  else:
    chosen = parallel.select_devices(devices)
  part = -(-batch_size // len(chosen))
  return [backends.MjxSimulator(config, batch_size=part, device=device, **options)
          for device in chosen]


__all__ = ["ShardedSimulator", "make_simulator"]
