"""What the benchmark tasks share: timing, peak memory, a synthetic split, the table."""

from __future__ import annotations

import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from emdjax.data import dataset


def peak_memory() -> dict:
  """The process's peak host memory and, where the device reports it, its peak."""
  out = {"host_max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
  try:
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
      out["device_peak_mb"] = stats["peak_bytes_in_use"] / 2**20
  except Exception:  # pylint: disable=broad-except
    pass
  return out


def timed(fn, repeats):
  """``(first call's seconds, [seconds of each further call])`` of ``fn(r)`` for
  ``r = 0, 1, ..., repeats``, each until its result is ready."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn(0))
  first = time.perf_counter() - t0
  times = []
  for r in range(1, repeats + 1):
    t = time.perf_counter()
    jax.block_until_ready(fn(r))
    times.append(time.perf_counter() - t)
  return first, times


def per_call_ms(fn, args, k: int, repeats: int) -> float:
  """Median milliseconds of one ``fn(*args)`` (``k`` chained calls in one program,
  each input perturbed by the loop index so none is hoisted or shared)."""

  def loop(args):
    def body(i, acc):
      moved = jax.tree.map(lambda x: x + (1e-7 * i).astype(x.dtype) if jnp.issubdtype(
          x.dtype, jnp.floating) else x, args)
      out = fn(*moved)
      return acc + sum(jnp.sum(l.astype(jnp.float32)) for l in jax.tree.leaves(out))
    return jax.lax.fori_loop(0, k, body, jnp.float32(0))

  run = jax.jit(loop)
  _, times = timed(lambda r: run(args), repeats)
  return 1e3 * float(np.median(times)) / k


def synthetic_split(grid: int, sequences: int, seed: int):
  """A device-resident split of perturbed flat cloths (timing only)."""
  gen = np.random.default_rng(seed)
  u = np.linspace(-0.7, 0.7, grid, dtype=np.float32)
  ux, uy = np.meshgrid(u, u, indexing="ij")  # vertex ix * grid + iy, as the flexcomp grid
  flat = np.stack([ux.ravel(), uy.ravel(), np.full(grid * grid, 0.03, np.float32)], -1)
  vertices = flat + gen.normal(0, 0.05, (sequences, 4, grid * grid, 3)).astype(np.float32)
  actions = gen.uniform(-1, 1, (sequences, 3, 6)).astype(np.float32)
  hands = gen.integers(1, 3, (sequences, 3)).astype(np.int32)
  return jax.device_put(dataset.Split(vertices, actions, hands))


def table(rows: list[dict]) -> str:
  """The rows as one Markdown table of their scalar columns."""
  cols = []  # every row's scalar columns, in order of first appearance (tasks mix)
  for r in rows:
    cols += [c for c in r if c not in cols and not isinstance(r[c], dict)]
  lines = [" | ".join(cols), " | ".join("---" for _ in cols)]
  for r in rows:
    lines.append(" | ".join(f"{r.get(c):.4g}" if isinstance(r.get(c), float) else str(r.get(c))
                            for c in cols))
  return "\n".join(lines)
