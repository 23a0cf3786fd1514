"""Random manipulation sequences from the flat cloth, written as a resumable dataset.

Paper, Data Generation: every sequence starts flat; each of its ``length``
manipulations is one-handed or two-handed with probability ``1 - two_hand_prob`` /
``two_hand_prob``, grasps at random vertices of the current state (``grasp_mode``
"any": any vertex; "outline": vertices within ``outline_width`` of the outline of the
cloth's xy silhouette), and moves by a displacement uniform in
``[-max_displacement, max_displacement]^2``. After each manipulation the frame shifts
by its displacement (``backends.shift_to_next_frame``), and the dataset stores what
the network sees.

Randomness: sequence ``i`` of chunk ``c`` takes its first draw from
``rng.numpy_rng(seed, "data", c)`` (one generator per chunk, consumed in a fixed
order), and its ``a``-th redraw after a divergence from
``rng.numpy_rng(seed, "data", c, i, a)``. Grasp vertices are drawn as uniform
numbers mapped onto the candidate vertices of the state, so all numbers are drawn up
front and a resumed run draws exactly what an uninterrupted run draws.

Scheduling: every sequence of a pool advances on its own. With MJX
(``MjxSimulator.stream``) a freed slot takes the next ready manipulation at once (a
sequence's next one, or a redraw), so slots drain only at the end of the pool; other
simulators get everything ready in one ``simulate_grouped`` call (sorted by duration
and cut into batches), repeatedly. Results and random numbers do not depend on the
order, so both write the same dataset.
"""

from __future__ import annotations

import dataclasses
import heapq
import importlib.metadata
import platform
import time
from typing import Any

import numpy as np

from emdjax import rng
from emdjax.data import dataset
from emdjax.sim import backends
from emdjax.sim import cloth
from emdjax.sim import manipulation as manip
from emdjax.sim import sharded
from emdjax.sim.config import GenerateConfig, SimConfig


class Draws:
  """The random numbers of a set of sequences: ``[n, L]`` each."""

  def __init__(self, gen: np.random.Generator, n: int, config: GenerateConfig):
    l = config.length
    self.two_hand = gen.random((n, l)) < config.two_hand_prob
    self.pick = gen.random((n, l, 2))
    d = config.max_displacement
    self.displacement = gen.uniform(-d, d, size=(n, l, 2))

  def replace_row(self, i: int, other: "Draws", first_step: int = 0) -> None:
    """Row ``i``'s numbers of manipulations ``first_step..`` from ``other``'s row 0."""
    j = first_step
    self.two_hand[i, j:], self.pick[i, j:], self.displacement[i, j:] = (
        other.two_hand[0, j:], other.pick[0, j:], other.displacement[0, j:])


def outline_mask(vertices: np.ndarray, grid: int, width: float) -> np.ndarray:
  """Vertices within ``width`` (xy) of the outline of the cloth's silhouette.

  The silhouette is rasterised from the mesh (each quad sampled densely) at a cell
  of ``width / 2``; a vertex is on the outline when some empty cell lies within
  ``width`` of its cell.

  Args:
    vertices: [V, 3] metres.
    grid: vertices per side.
    width: metres.

  Returns:
    [V] bool (never all False: the extreme vertices are always on the outline).
  """
  x = vertices.reshape(grid, grid, 3)[..., :2]
  cell = width / 2
  # Sample each quad densely enough (<= cell / 2 apart) to leave no holes.
  edge = max(np.linalg.norm(np.diff(x, axis=0), axis=-1).max(),
             np.linalg.norm(np.diff(x, axis=1), axis=-1).max())
  t = np.linspace(0.0, 1.0, max(2, int(np.ceil(2 * edge / cell))), endpoint=False)
  pts = [x.reshape(-1, 2)]
  for a in t:
    for b in t:
      pts.append(((1 - a) * (1 - b) * x[:-1, :-1] + a * (1 - b) * x[1:, :-1] +
                  (1 - a) * b * x[:-1, 1:] + a * b * x[1:, 1:]).reshape(-1, 2))
  pts = np.concatenate(pts)
  r = 2  # cells within width
  lo = pts.min(axis=0) - (r + 1) * cell
  idx = np.floor((pts - lo) / cell).astype(np.int64)
  shape = idx.max(axis=0) + r + 2
  occupied = np.zeros(shape, bool)
  occupied[idx[:, 0], idx[:, 1]] = True
  # Box filter of the empty mask (integral image): any empty cell within r cells.
  empty = np.pad((~occupied).astype(np.int64), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
  vi = np.floor((vertices[:, :2] - lo) / cell).astype(np.int64)
  i0, i1 = vi[:, 0] - r, vi[:, 0] + r + 1
  j0, j1 = vi[:, 1] - r, vi[:, 1] + r + 1
  count = empty[i1, j1] - empty[i0, j1] - empty[i1, j0] + empty[i0, j0]
  return count > 0


def draw_actions(states: np.ndarray, draws: Draws, rows: np.ndarray, step: int,
             sim_config: SimConfig, gen_config: GenerateConfig):
  """Actions ``[n, 6]`` and hands ``[n]`` of ``step`` for sequences ``rows``."""
  n = len(rows)
  acts = np.zeros((n, 6))
  for k, (row, x) in enumerate(zip(rows, states)):
    if gen_config.grasp_mode == "outline":
      candidates = np.nonzero(outline_mask(x, sim_config.grid, gen_config.outline_width))[0]
    else:
      candidates = np.arange(len(x))
    pick = np.minimum((draws.pick[row, step] * len(candidates)).astype(np.int64),
                      len(candidates) - 1)
    g1 = x[candidates[pick[0]], :2]
    g2 = x[candidates[pick[1]], :2] if draws.two_hand[row, step] else g1
    acts[k] = [*g1, *g2, *draws.displacement[row, step]]
  hands = np.where(draws.two_hand[rows, step], 2, 1).astype(np.int32)
  return acts, hands


def simulate_grouped(simulator: backends.Simulator, vertices: np.ndarray,
                     actions: np.ndarray, batch_size: int) -> backends.SimResult:
  """``simulator.simulate`` over any number of worlds, batched by duration.

  Worlds are sorted by their manipulation's length in frames (stable), cut into
  batches of ``batch_size``, and the results put back in input order. A simulator
  that refills its own slots (``refills``: MJX) gets all worlds in one call.
  """
  if getattr(simulator, "refills", False):
    # The simulator fills its own slots (longest first) and keeps them busy.
    res = simulator.simulate(vertices, actions)
    _record_peaks(simulator)
    return res
  n = len(actions)
  frames = manip.num_frames(np.linalg.norm(actions[:, 4:6], axis=1), simulator.config)
  order = np.argsort(frames, kind="stable")
  parts = []
  for s in range(0, n, batch_size):
    sel = order[s:s + batch_size]
    parts.append((sel, simulator.simulate(vertices[sel], actions[sel])))
    _record_peaks(simulator)
  fields = {}
  for name in backends.SimResult._fields:
    first = np.asarray(getattr(parts[0][1], name))
    out = np.empty((n, *first.shape[1:]), first.dtype)
    for sel, res in parts:
      out[sel] = getattr(res, name)
    fields[name] = out
  return backends.SimResult(**fields)


def _record_peaks(simulator) -> None:
  """Keeps the largest MJX buffer demand and capacity seen (``peak_usage`` of every
  batch, where the backend reports one) in ``simulator.max_peak_usage``."""
  usage = getattr(simulator, "peak_usage", None)
  if not usage:
    return
  best = getattr(simulator, "max_peak_usage", None) or {}
  simulator.max_peak_usage = {k: max(v, best.get(k, v)) for k, v in usage.items()}


def _versions() -> dict:
  out = {"python": platform.python_version()}
  for pkg in ("numpy", "mujoco", "mujoco-mjx", "warp-lang", "jax", "emdjax"):
    try:
      out[pkg] = importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
      out[pkg] = None
  return out


class StopGeneration(RuntimeError):
  """Raised by the ``stop_after_chunks`` test hook (simulates a kill)."""


def generate(path: str, sim_config: SimConfig, gen_config: GenerateConfig,
             backend: str = "cpu", batch_size: int | None = None, progress: bool = True,
             pool_chunks: int | None = None, backend_options: dict | None = None,
             stop_after_chunks: int | None = None, devices: Any = None) -> dict[str, Any]:
  """Generates (or finishes) the dataset at ``path``.

  Args:
    path: output directory (created; an interrupted run there is resumed).
    sim_config: cloth and motion parameters.
    gen_config: sequence parameters, seed, chunking.
    backend: "cpu" or "mjx" (see ``backends.make_simulator``).
    batch_size: worlds per simulator call (default: ``chunk_size`` on the CPU; the
      compiled batch on MJX, e.g. 512 on an H100).
    progress: show a tqdm bar (rate, ETA).
    pool_chunks: chunks simulated together, so duration sorting has a large pool;
      written in order after the pool is done (default: cpu, enough for 4 batches;
      mjx, all chunks).
    backend_options: passed to the backend.
    stop_after_chunks: test hook, raises ``StopGeneration`` once this many chunks
      are on disk (a simulated kill).
    devices: split every simulator call over several simulators
      (``sharded.make_simulator``): for "mjx" a device spec ("all", "0,1", a count),
      for "cpu" a count; ``batch_size`` then counts the worlds of a call over all of
      them. It changes no numbers (each world is simulated alone), so a dataset may
      be resumed with other devices. None: one simulator.

  Returns:
    Summary dict: ``sequences``, ``generated`` (this run), ``rejected``, ``wall_s``,
    ``world_steps``, ``world_steps_per_s``, ``path``, and this run's
    ``rejected_reasons`` (counts per ``backends.DIVERGENCE_REASONS``; a rejection may
    have several) and ``rejected_at_step`` (rejections per manipulation index), also
    in ``meta.json["generation"]``.

  Raises:
    ValueError: ``path`` holds a different dataset (left untouched), or bad args.
    RuntimeError: a sequence diverged ``max_attempts`` times.
  """
  if backend not in backends.BACKENDS:
    raise ValueError(f"backend must be one of {backends.BACKENDS}, got {backend!r}")
  g = gen_config
  if batch_size is None:
    batch_size = g.chunk_size if backend == "cpu" else 256
  if not isinstance(batch_size, int) or batch_size < 1:
    raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
  if pool_chunks is None:
    # GPU: one pool, so each manipulation round needs ceil(N / batch_size) batches
    # (batches cost the same full or not). CPU: small pools keep resume granular.
    pool_chunks = (max(1, -(-4 * batch_size // g.chunk_size)) if backend == "cpu"
                   else -(-g.num_sequences // g.chunk_size))
  n = g.num_sequences
  splits = {"train": (0, g.num_train), "test": (g.num_train, g.num_train + g.num_test),
            "validation": (g.num_train + g.num_test, n)}
  spec = {"sim_config": dataclasses.asdict(sim_config),
          "generate_config": dataclasses.asdict(gen_config), "backend": backend}
  extra = {"seed": g.seed, "grid": sim_config.grid, "versions": _versions(),
           "sim_config": spec["sim_config"], "generate_config": spec["generate_config"],
           "backend": backend}
  writer = dataset.DatasetWriter(path, spec, n, g.length, sim_config.num_vertices,
                                 g.chunk_size, splits, extra=extra)
  t0 = time.perf_counter()
  summary = {"path": path, "sequences": n, "generated": 0, "world_steps": 0}
  if writer.complete:
    meta = writer.meta
    summary.update(rejected=meta["rejected"], wall_s=0.0, world_steps_per_s=0.0)
    return summary

  simulator = sharded.make_simulator(sim_config, backend, batch_size=batch_size,
                                     devices=devices, **(backend_options or {}))
  flat = cloth.flat_vertices(sim_config)
  bar = None
  if progress:
    import tqdm  # pylint: disable=g-import-not-at-top
    start_seq = writer.chunk_slice(writer.chunks_done).start if writer.chunks_done < writer.num_chunks else n
    bar = tqdm.tqdm(total=n, initial=start_seq, unit="seq", desc="generate", smoothing=0.1)
  counts = {"world_steps": 0}
  prior_rejected = sum(writer.rejected)  # chunks written by an earlier, resumed run
  rejections = {"reasons": dict.fromkeys(backends.DIVERGENCE_REASONS, 0),
                "at_step": [0] * g.length}
  try:
    for first in range(writer.chunks_done, writer.num_chunks, pool_chunks):
      chunks = list(range(first, min(first + pool_chunks, writer.num_chunks)))
      def emit(k, verts, acts, hands, rejected, chunks=chunks):
        writer.write_chunk(chunks[k], verts, acts, hands, rejected)
        summary["generated"] += len(acts)
        if bar is not None:
          bar.update(len(acts))
          # Why draws were redrawn and (MJX) dropped EPA contacts, so a log of a run
          # cut off before its summary still says so.
          why = ",".join(f"{k}:{v}" for k, v in rejections["reasons"].items() if v)
          extra = {"why": why} if why else {}
          if hasattr(simulator, "epa_horizon_worlds"):
            extra["epa_worlds"] = int(simulator.epa_horizon_worlds)
          if getattr(simulator, "slot_steps", 0):  # MJX: share of slot-steps in use
            extra["busy"] = f"{counts['world_steps'] / simulator.slot_steps:.0%}"
          rate = counts["world_steps"] / (time.perf_counter() - t0)
          # Redraws so far: those of chunks written by earlier runs, plus all of this
          # run's (also in chunks still running, like ``why``).
          bar.set_postfix(world_steps_per_s=f"{rate:.0f}",
                          rejected=prior_rejected + sum(rejections["at_step"]), **extra)
        if stop_after_chunks is not None and writer.chunks_done >= stop_after_chunks:
          raise StopGeneration(f"stopped after {writer.chunks_done} chunks (test hook)")

      _generate_pool(writer, chunks, simulator, flat, sim_config, g, batch_size, rejections,
                     emit, counts)
  finally:
    if bar is not None:
      bar.close()
  wall = time.perf_counter() - t0
  world_steps = counts["world_steps"]
  stats = {"generation": {"wall_s": wall, "world_steps": world_steps,
                          "world_steps_per_s": world_steps / max(wall, 1e-9),
                          "batch_size": batch_size, "resumed": summary["generated"] < n,
                          # this run's rejections (not those of an earlier, resumed part)
                          "rejected_reasons": rejections["reasons"],
                          "rejected_at_step": rejections["at_step"]}}
  if getattr(simulator, "max_peak_usage", None):
    # The largest per-batch demand of the MJX buffers: what to size them from next time.
    stats["generation"]["mjx_peak_usage"] = simulator.max_peak_usage
  if getattr(simulator, "slot_steps", 0):
    # MJX: slot-steps stepped (busy or idle) and the share of them in use.
    stats["generation"]["mjx_slot_steps"] = int(simulator.slot_steps)
    stats["generation"]["mjx_busy_fraction"] = world_steps / simulator.slot_steps
  if hasattr(simulator, "epa_horizon_worlds"):
    # Simulated worlds (kept or not) in which EPA dropped a contact (backends.py).
    stats["generation"]["mjx_epa_horizon_worlds"] = int(simulator.epa_horizon_worlds)
  meta = writer.finalize(stats)
  summary.update(rejected=meta["rejected"], wall_s=wall, world_steps=world_steps,
                 world_steps_per_s=world_steps / max(wall, 1e-9),
                 rejected_reasons=rejections["reasons"],
                 rejected_at_step=rejections["at_step"])
  return summary


def _generate_pool(writer, chunks, simulator, flat, sim_config, g, batch_size, rejections,
                   emit, counts):
  """Simulates the sequences of ``chunks`` together.

  Every sequence advances on its own: its next manipulation is ready as soon as the
  previous one is done, so a simulator with ``stream`` (MJX) keeps its slots busy
  across manipulation rounds and redraws; other simulators get everything ready at
  once (``simulate_grouped``), repeatedly. Results do not depend on the order (each
  manipulation is simulated alone), and neither do the random numbers (see the module
  doc), so the dataset is the same either way.

  Calls ``emit(k, vertices, actions, hands, rejected)`` for each chunk ``chunks[k]``,
  in order, as soon as it and the chunks before it are done. Each rejection is added
  to ``rejections`` (``reasons``: counts per divergence reason; ``at_step``: counts per
  manipulation index), and the world-steps simulated to ``counts["world_steps"]``, in
  place.
  """
  l = g.length
  sizes = [writer.chunk_slice(c).stop - writer.chunk_slice(c).start for c in chunks]
  draws = [Draws(rng.numpy_rng(g.seed, "data", c), s, g) for c, s in zip(chunks, sizes)]
  owner = np.concatenate([np.full(s, k) for k, s in enumerate(sizes)])  # pool row -> chunk
  local = np.concatenate([np.arange(s) for s in sizes])
  total = len(owner)
  bounds = np.concatenate([[0], np.cumsum(sizes)])
  verts = np.zeros((total, l + 1, sim_config.num_vertices, 3), np.float32)
  verts[:, 0] = flat
  cur = np.repeat(flat[None].astype(np.float64), total, axis=0)  # each one's state, float64
  acts = np.zeros((total, l, 6))  # float64 until written, as simulated
  hands = np.zeros((total, l), np.int32)
  step = np.zeros(total, np.int64)  # the manipulation each sequence is at
  attempts = np.zeros(total, np.int64)  # redraws so far
  fails_here = np.zeros(total, np.int64)  # failures in a row at ``step``
  rejected = np.zeros(len(chunks), np.int64)
  left = np.array(sizes)  # unfinished sequences per chunk
  emitted = [0]  # chunks handed to ``emit``
  ready = list(range(total))  # a heap of pool rows: earlier chunks go first
  heapq.heapify(ready)

  def pull(k):
    rows = np.array([heapq.heappop(ready) for _ in range(min(k, len(ready)))], np.int64)
    if not rows.size:
      return []
    a = np.zeros((rows.size, 6))
    h = np.zeros(rows.size, np.int32)
    # Sequences of one chunk share a draw table; map pool rows to (chunk, local).
    for kk, j in {(int(owner[r]), int(step[r])) for r in rows}:
      sel = (owner[rows] == kk) & (step[rows] == j)
      a[sel], h[sel] = draw_actions(cur[rows[sel]], draws[kk], local[rows[sel]], j, sim_config, g)
    acts[rows, step[rows]] = a
    hands[rows, step[rows]] = h
    return [(int(r), cur[r], a[i]) for i, r in enumerate(rows)]

  def redraw(row):
    kk, i = owner[row], local[row]
    rejected[kk] += 1
    attempts[row] += 1
    fails_here[row] += 1
    if attempts[row] >= g.max_attempts:
      seen = {name: n for name, n in rejections["reasons"].items() if n}
      raise RuntimeError(
          f"sequence {i} of chunk {chunks[kk]} diverged {g.max_attempts} times; the "
          f"SimConfig is unstable (try a smaller timestep or more solver iterations; "
          f"for 'not_at_rest', more settle_frames or a larger rest_speed). Rejections "
          f"so far by reason: {seen}")
    new = Draws(rng.numpy_rng(g.seed, "data", chunks[kk], int(i), int(attempts[row])), 1, g)
    if g.redraw == "manipulation" and fails_here[row] < g.step_redraws:
      draws[kk].replace_row(i, new, first_step=int(step[row]))
    else:  # a new sequence from the flat cloth
      draws[kk].replace_row(i, new)
      step[row] = 0
      fails_here[row] = 0
      cur[row] = flat

  def push(rows, res):
    rows = np.asarray(rows, np.int64)
    counts["world_steps"] += int(res.world_steps.sum())
    nxt = backends.shift_to_next_frame(res.vertices, acts[rows, step[rows]], res.grasped)
    bad = res.diverged
    if bad.any():
      why = backends.divergence_reasons(sim_config, res.vertices[bad], res.max_speed[bad],
                                        res.failed[bad], res.overflow[bad])
      for name, flags in why.items():
        rejections["reasons"][name] += int(flags.sum())
      for j in step[rows[bad]]:
        rejections["at_step"][int(j)] += 1
    for i, row in enumerate(rows):
      if bad[i]:
        redraw(row)
        heapq.heappush(ready, int(row))
        continue
      verts[row, step[row] + 1] = nxt[i]
      cur[row] = nxt[i]
      step[row] += 1
      fails_here[row] = 0
      if step[row] < l:
        heapq.heappush(ready, int(row))
      else:
        left[owner[row]] -= 1
    while emitted[0] < len(chunks) and left[emitted[0]] == 0:
      kk = emitted[0]
      sel = slice(bounds[kk], bounds[kk + 1])
      emit(kk, verts[sel], acts[sel].astype(np.float32), hands[sel], int(rejected[kk]))
      emitted[0] += 1

  if hasattr(simulator, "stream"):
    simulator.stream(pull, push)
    _record_peaks(simulator)
  else:
    while ready:
      items = pull(len(ready))
      keys = [it[0] for it in items]
      res = simulate_grouped(simulator, np.stack([it[1] for it in items]),
                             np.stack([it[2] for it in items]), batch_size)
      push(keys, res)
  if emitted[0] != len(chunks):
    raise AssertionError(f"{len(chunks) - emitted[0]} chunks left unfinished")
