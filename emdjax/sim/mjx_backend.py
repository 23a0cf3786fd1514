"""The MJX backend: ``MjxSimulator`` (MJX ``impl="warp"``, MuJoCo Warp), Warp settings.

``MjxSimulator`` runs worlds through a fixed number of slots of one compiled program
(``simulate`` for a known set of worlds, ``stream`` for worlds that become ready as
results come back), checks MuJoCo Warp's overflow bits, grows overflowing contact and
constraint buffers and halves the slots after an out-of-memory error. The helpers
choose Warp's CUDA graph mode (``GRAPH_MODES``) and kernel format (``prefer_cubin``),
drop its captured CUDA graphs (``clear_graph_cache``) and recognise out-of-memory
errors (``is_out_of_memory``). ``jax``, ``mujoco.mjx`` and ``warp`` are imported only
when used, so importing this module needs none of them.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import mujoco

import numpy as np

from emdjax.sim import cloth
from emdjax.sim import manipulation as manip
from emdjax.sim.config import SimConfig
from emdjax.sim.schedule import (Schedule, SimResult, checked_result, make_schedule,
                                 world_schedule)


# Overflow bits of MuJoCo Warp's Data.overflow (``OverflowType``) that the slots
# record: bits 0-7 are buffer overflows and mean a result is corrupt; bit 8
# (EPA_HORIZON) is not: EPA gives up on that one collision pair for that step and
# returns no contact (``collision_gjk._epa`` -> ``epa_phase`` returns FLOAT_MAX and 0
# contacts), and growing buffers cannot help, since the horizon is a constant of
# MuJoCo Warp (a full-size H100 dataset run met it in its first 512 worlds; growing
# the contact buffers for it ran out of memory). Such worlds are counted
# (``epa_horizon_worlds``) and kept; the solver's iteration-limit bits (1 << 9,
# 1 << 10) are not recorded at all.
_BUFFER_OVERFLOW_BITS = (1 << 9) - 1
_EPA_HORIZON_BIT = 1 << 8
_CORRUPT_BITS = _BUFFER_OVERFLOW_BITS & ~_EPA_HORIZON_BIT
_ROW_BITS = (1 << 0) | (1 << 1)  # nefc > njmax, njmax_nnz
_CONTACT_BITS = (1 << 2) | (1 << 3) | (1 << 4)  # broadphase, narrowphase, CCD


class MjxSimulator:
  """MJX ``impl="warp"``: ``batch_size`` world slots stepped by one compiled program.

  One program is compiled per simulator (each slot's step index is traced, so
  manipulations of any length reuse it). ``simulate`` takes any number of worlds and
  runs them through ``batch_size`` slots, ``chunk_steps`` physics steps per call; after
  each call the slots whose manipulation is done hand back their state and take the
  next manipulation (longest first), so slots do not idle while a batch's longest
  manipulation finishes. (With the generator's random displacements, fixed batches
  sorted by duration kept 76 % of the slot-steps busy for a round of 1,450 worlds in
  batches of 512, random batches ~60 %, near the H100 benchmark's 64 %; refilled
  slots idle only in the last few chunks.) A refilled slot starts from fresh Data,
  so its result does not depend on the world that ran there before. ``stream`` runs the
  same slots for a caller whose work appears as results come back (the generator: a
  sequence's next manipulation), so slots do not wait for a round of manipulations.
  The ``mjx.Model`` is an argument of the jitted function, never a closure constant
  (closing over it baked gigabytes of constants into the program).

  Contact buffers: ``naconmax`` counts contacts over all worlds and ``njmax``
  constraint rows per world; overflow corrupts the step, so every batch checks
  ``Data.overflow`` and flags the affected worlds (``SimResult.overflow``) and, with
  ``raise_on_overflow``, raises. Measured demand (BUILD_NOTES.md, "The GPU path"):
  about 1.7 V contacts and 6.5 V rows per world (V vertices) for a single lifted
  corner of a 41 x 41 cloth; on the 21 x 21 cloth folded, multi-layer states needed
  a broadphase of up to 6.3 V contacts per world (2,795 for V = 441) in the first
  manipulation of 725 worlds on an H100, while 512 random manipulations from the flat
  state peaked at 3.3 V. So the default is 10 V contacts (1.6x the highest demand
  measured) and 8 V rows (measured peak: 4.2 V). Overflow bit 8 (EPA_HORIZON, a
  dropped contact, not a full buffer) keeps the world and is only counted
  (``epa_horizon_worlds``, ``last_epa_horizon``).

  Growing buffers (``grow_on_overflow``, default on): every step records the peak
  demand of the pooled contact counters (``ncollision``, ``nacon``) and of the
  per-world rows (``nefc``). The worlds that overflowed are run again from their
  start with the overflowing buffer grown by ``grow_factor`` (at least to that factor
  of its peak; only XLA retraces, the Warp kernels are shape-generic and are not
  rebuilt), at most ``max_regrow`` times. ``peak_usage`` holds the last run's peaks
  and capacities.

  ``device``: the JAX device holding the model and every batch (default: the first);
  ``emdjax.sim.sharded`` builds one simulator per device.

  CUDA graphs (``graph_mode``, one of ``GRAPH_MODES``; default ``None`` = MJX's
  choice, ``"warp"`` on a GPU): in ``"warp"`` mode Warp captures one CUDA graph per
  set of buffer addresses its FFI calls see and keeps up to 32 of them, each holding
  its own scratch memory. The first full-size H100 dataset run (725 worlds, buffers
  grown to 5,590 contacts per world) died in ``wp_cuda_graph_create_exec`` with
  "out of memory" while 512 worlds with the same buffers had run with a 1.3 GB
  device peak. So every run through the slots ends by dropping the captured graphs
  (``warp.clear_jax_callable_graph_cache``: the next run recaptures them), and with
  ``shrink_on_oom`` (default on) a ``simulate`` call that fails with an out-of-memory
  error starts over with half the slots (a new program for the new ``batch_size``,
  which stays), at most ``max_shrink`` times.
  """

  backend = "mjx"
  refills = True  # simulate() keeps batch_size slots busy over any number of worlds

  def __init__(self, config: SimConfig, batch_size: int | None = None,
               naconmax_per_world: int | None = None, njmax: int | None = None,
               chunk_steps: int | None = None, raise_on_overflow: bool = True,
               compiler_options: dict | None = None, grow_on_overflow: bool = True,
               grow_factor: float = 2.0, max_regrow: int = 3, device: Any = None,
               graph_mode: str | None = None, shrink_on_oom: bool = True,
               max_shrink: int = 3):
    import jax  # pylint: disable=g-import-not-at-top
    from mujoco import mjx  # pylint: disable=g-import-not-at-top

    if not isinstance(batch_size, int) or batch_size < 1:
      raise ValueError(f"the mjx backend needs batch_size >= 1, got {batch_size!r}")
    v = config.num_vertices
    self.config = config
    self.batch_size = batch_size
    self.naconmax_per_world = naconmax_per_world or 10 * v
    self.njmax = njmax or 8 * v
    self.chunk_steps = chunk_steps or manip.steps_per_frame(config)
    for name, value in (("naconmax_per_world", self.naconmax_per_world),
                        ("njmax", self.njmax), ("chunk_steps", self.chunk_steps)):
      if not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not grow_factor > 1:
      raise ValueError(f"grow_factor must be > 1, got {grow_factor!r}")
    if not isinstance(max_regrow, int) or max_regrow < 0:
      raise ValueError(f"max_regrow must be an integer >= 0, got {max_regrow!r}")
    if not isinstance(max_shrink, int) or max_shrink < 0:
      raise ValueError(f"max_shrink must be an integer >= 0, got {max_shrink!r}")
    if graph_mode is not None and graph_mode not in GRAPH_MODES:
      raise ValueError(f"graph_mode must be None or one of {GRAPH_MODES}, got "
                       f"{graph_mode!r}")
    self.graph_mode = graph_mode
    self.shrink_on_oom = shrink_on_oom
    self.max_shrink = max_shrink
    self.shrinks = 0
    self.raise_on_overflow = raise_on_overflow
    self.grow_on_overflow = grow_on_overflow
    self.grow_factor = float(grow_factor)
    self.max_regrow = max_regrow
    self.peak_usage: dict[str, int] = {}
    self.epa_horizon_worlds = 0  # worlds whose EPA horizon overflowed, over all calls
    self.slot_steps = 0  # slot-steps stepped over all calls (busy or idle slots)
    self._regrows = 0
    self.last_epa_horizon = np.zeros(0, bool)  # per world of the last simulate call
    prefer_cubin()
    self.model = cloth.build_model(config)
    # MuJoCo Warp refuses the flag (it never auto-resets a world anyway).
    self.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    self.rest = cloth.vertex_rest_positions(self.model, config)
    mx = mjx.put_model(self.model, impl="warp", **_graph_mode_arg(graph_mode))
    # Silence MuJoCo Warp's per-step overflow prints: the overflow bits are read back
    # and reported once per batch below (the prints gave 13.5 M log lines in one
    # overflowing H100 run), and the iteration-limit ones are expected with a small
    # fixed solver budget.
    impl = mx.opt._impl  # pylint: disable=protected-access
    opt = mx.opt.replace(_impl=impl.replace(warn_overflow=0))
    # Commit every argument to one device: a mix of committed and uncommitted
    # arguments across calls compiles the program twice (measured).
    self.device = jax.devices()[0] if device is None else device
    self.mjx_model = jax.device_put(mx.replace(opt=opt), self.device)
    mj_model = self.model

    def init(qpos, naconmax, njmax):
      d = mjx.make_data(mj_model, impl="warp", naconmax=naconmax, njmax=njmax)
      return d.replace(qpos=qpos, qvel=qpos * 0)

    opts = {} if compiler_options is None else {"compiler_options": compiler_options}
    self._init = jax.jit(jax.vmap(init, in_axes=(0, None, None)), static_argnums=(1, 2),
                         **opts)
    self._advance = jax.jit(self._advance_impl, donate_argnums=(1,), **opts)
    self._reset = jax.jit(self._reset_impl, donate_argnums=(0,), **opts)
    self.compiled = False

  def _advance_impl(self, mjx_model, carry, schedule):
    """``chunk_steps`` steps of every world slot; a slot is frozen once its own step
    count ``k`` reaches its ``total``."""
    import jax  # pylint: disable=g-import-not-at-top
    import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
    from mujoco import mjx  # pylint: disable=g-import-not-at-top

    start, pinned, disp, move, total = schedule
    v = self.config.num_vertices
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    def body(carry, _):
      d, overflow, peak, k = carry
      offset, vel = manip.pin_targets(k.astype(start.dtype), disp, self.config, xp=jnp)
      moving = pinned & (k < move)[:, None]
      qpos = jnp.where(moving, start + jnp.tile(offset, (1, v)), d.qpos)
      qvel = jnp.where(moving, jnp.tile(vel, (1, v)), d.qvel)
      new = step(mjx_model, d.replace(qpos=qpos, qvel=qvel))
      active = (k < total)[:, None]
      new = new.replace(qpos=jnp.where(active, new.qpos, d.qpos),
                        qvel=jnp.where(active, new.qvel, d.qvel))
      bits = jnp.reshape(new._impl.overflow,  # pylint: disable=protected-access
                         (new.qpos.shape[0], -1))[:, 0].astype(jnp.int32)
      overflow = overflow | jnp.where(active[:, 0], bits & _BUFFER_OVERFLOW_BITS, 0)
      impl = new._impl  # pylint: disable=protected-access
      demand = jnp.stack([jnp.max(impl.ncollision), jnp.max(impl.nacon),
                          jnp.max(jnp.where(active[:, 0], impl.nefc, 0))]).astype(jnp.int32)
      return (new, overflow, jnp.maximum(peak, demand), k + active[:, 0]), None

    carry, _ = jax.lax.scan(body, carry, None, length=self.chunk_steps)
    return carry

  @staticmethod
  def _reset_impl(carry, fresh, mask, start):
    """Slots ``mask`` start over: fresh Data (per-world fields only; the contact pool
    is rebuilt every step), ``qpos = start``, zero velocity, overflow and step count."""
    import jax  # pylint: disable=g-import-not-at-top
    import jax.numpy as jnp  # pylint: disable=g-import-not-at-top

    d, overflow, peak, k = carry
    n = mask.shape[0]

    def pick(cur, new):
      if cur.ndim == 0 or cur.shape[0] != n:
        return cur
      return jnp.where(mask.reshape((n,) + (1,) * (cur.ndim - 1)), new, cur)

    d = jax.tree.map(pick, d, fresh)
    d = d.replace(qpos=jnp.where(mask[:, None], start, d.qpos),
                  qvel=jnp.where(mask[:, None], 0.0, d.qvel))
    return d, jnp.where(mask, 0, overflow), peak, jnp.where(mask, 0, k)

  def simulate(self, vertices, actions) -> SimResult:
    """See ``Simulator.simulate``. Any number of worlds: ``batch_size`` slots run at
    once and a slot whose manipulation is done takes the next one at the end of the
    chunk it finished in (longest manipulations first), so a call of many worlds of
    mixed durations keeps every slot busy until the last few."""
    c = self.config
    plan = make_schedule(c, vertices, actions)
    b, v = plan.pinned.shape
    worlds = np.nonzero(plan.total_steps > 0)[0]  # a world that grasps nothing never runs
    worlds = worlds[np.argsort(-plan.total_steps[worlds], kind="stable")]
    qpos = np.zeros((b, 3 * v))
    qvel = np.zeros((b, 3 * v))
    bits = np.zeros(b, np.int64)
    for attempt in range(self.max_regrow + 1):
      if worlds.size == 0:
        break
      try:
        qp, qv, bt, peak = self._run(plan, worlds)
      except Exception as e:  # pylint: disable=broad-except
        if not self._can_shrink(e):
          raise
        self._shrink(e)
        return self.simulate(vertices, actions)
      qpos[worlds], qvel[worlds], bits[worlds] = qp, qv, bt
      worlds = worlds[(bt & _CORRUPT_BITS) != 0]  # only corrupt worlds run again
      if (worlds.size == 0 or not self.grow_on_overflow or attempt == self.max_regrow
          or not self._grow(bits[worlds], peak)):
        break
    self.last_epa_horizon = (bits & _EPA_HORIZON_BIT) != 0  # [B], this call's worlds
    return self._result(plan, qpos, qvel, bits)

  def _result(self, plan: Schedule, qpos: np.ndarray, qvel: np.ndarray,
              bits: np.ndarray) -> SimResult:
    """The ``SimResult`` of ``plan``'s worlds from their final qpos, qvel [B, 3 V] (zero
    for worlds that never ran) and overflow bits [B]; counts the EPA-horizon worlds and,
    with ``raise_on_overflow``, raises for corrupt ones."""
    b, v = plan.pinned.shape
    overflow = (bits & _CORRUPT_BITS) != 0
    self.epa_horizon_worlds += int(np.count_nonzero(bits & _EPA_HORIZON_BIT))
    if overflow.any() and self.raise_on_overflow:
      raise RuntimeError(
          f"MJX buffer overflow (bits {int(np.bitwise_or.reduce(bits & _CORRUPT_BITS))}) in "
          f"worlds {np.nonzero(overflow)[0][:10]}; peak demand {self.peak_usage}; raise "
          f"naconmax_per_world ({self.naconmax_per_world}) or njmax ({self.njmax})")
    speeds = np.linalg.norm(qvel.reshape(b, v, 3), axis=-1).max(axis=1)
    return checked_result(self.config, plan, qpos.reshape(b, v, 3) + self.rest, speeds,
                   np.zeros(b, bool), overflow, plan.total_steps.copy())

  def _can_shrink(self, error: Exception) -> bool:
    """Whether ``error`` is an out-of-memory error that halving the slots may fix."""
    return (self.shrink_on_oom and self.batch_size > 1 and self.shrinks < self.max_shrink
            and is_out_of_memory(error))

  def _run(self, plan: Schedule, worlds: np.ndarray):
    """Rolls ``worlds`` (indices into ``plan``) through ``batch_size`` slots, refilled
    as they finish; returns their qpos, qvel [len(worlds), 3 V] float64, overflow bits
    [len(worlds)] and the peak buffer demand [3]."""
    v = self.config.num_vertices
    out_q = np.zeros((len(worlds), 3 * v))
    out_v = np.zeros((len(worlds), 3 * v))
    out_b = np.zeros(len(worlds), np.int64)
    queue = list(range(len(worlds)))[::-1]  # rows of ``worlds``; pop() takes the next

    def take(k):
      rows = [queue.pop() for _ in range(min(k, len(queue)))]
      return [(r, self._job(world_schedule(plan, worlds[r]))) for r in rows]

    def give(rows, qp, qv, bt):
      out_q[rows], out_v[rows], out_b[rows] = qp, qv, bt

    peak = self._slot_loop(take, give, {})
    return out_q, out_v, out_b, peak

  def _job(self, world: Schedule) -> tuple:
    """Slot inputs of one world (``world_schedule``): start qpos [3 V], pinned [3 V],
    (dx, dy), move steps, total steps."""
    return ((world.vertices - self.rest).reshape(-1), np.repeat(world.pinned, 3),
            world.actions[4:6], world.move_steps, world.total_steps)

  def _slot_loop(self, take: Callable[[int], list], give: Callable[..., None],
                 inflight: dict) -> np.ndarray:
    """Runs jobs through ``batch_size`` slots until none is left.

    Args:
      take: ``take(k)`` returns at most ``k`` jobs ``(key, self._job(...))`` ready now
        (fewer or none is fine: it is asked again whenever a slot frees up, so a job
        may be created by ``give``).
      give: ``give(keys, qpos, qvel, bits)`` receives the jobs that finished in one
        chunk: keys (list), qpos, qvel [n, 3 V] float64, overflow bits [n] int64.
      inflight: filled with ``key -> job`` for the jobs in the slots (what an
        exception interrupted; empty after a normal return).

    Returns:
      The peak buffer demand [3] int64 (``ncollision``, ``nacon``, ``nefc``), also
      stored with the capacities in ``peak_usage``.
    """
    import jax  # pylint: disable=g-import-not-at-top
    import jax.numpy as jnp  # pylint: disable=g-import-not-at-top

    n, v = self.batch_size, self.config.num_vertices
    slot = [None] * n  # the key each slot runs, None for none
    start = np.zeros((n, 3 * v), np.float32)
    pinned = np.zeros((n, 3 * v), bool)
    disp = np.zeros((n, 2), np.float32)
    move = np.zeros(n, np.int32)
    total = np.zeros(n, np.int32)
    inflight.clear()

    def load(slots):
      jobs = take(len(slots))
      for i, s in enumerate(slots):
        if i < len(jobs):
          key, job = jobs[i]
          slot[s] = key
          inflight[key] = job
          start[s], pinned[s], disp[s], move[s], total[s] = job
        else:  # nothing to run: a flat cloth at rest that never steps
          slot[s] = None
          start[s], pinned[s], disp[s], move[s], total[s] = 0.0, False, 0.0, 0, 0

    def schedule():
      return jax.device_put((jnp.asarray(start), jnp.asarray(pinned), jnp.asarray(disp),
                             jnp.asarray(move), jnp.asarray(total)), self.device)

    load(list(range(n)))
    sched = schedule()
    fresh = self._init(jnp.zeros((n, 3 * v), jnp.float32), self.naconmax_per_world * n,
                       self.njmax)
    carry = jax.device_put((self._init(sched[0], self.naconmax_per_world * n, self.njmax),
                            jnp.zeros(n, jnp.int32), jnp.zeros(3, jnp.int32),
                            jnp.zeros(n, jnp.int32)), self.device)
    busy = np.array([key is not None for key in slot])
    while busy.any():
      carry = self._advance(self.mjx_model, carry, sched)
      self.compiled = True
      self.slot_steps += n * self.chunk_steps
      k = np.asarray(jax.device_get(carry[3]))
      done = busy & (k >= total)
      if not done.any():
        continue
      # Fetch only what is needed: the whole Data holds large constraint buffers.
      qp, qv, bt = jax.device_get((carry[0].qpos, carry[0].qvel, carry[1]))
      finished = np.nonzero(done)[0]
      keys = [slot[s] for s in finished]
      for key in keys:
        del inflight[key]
      give(keys, np.asarray(qp[finished], np.float64), np.asarray(qv[finished], np.float64),
           np.asarray(bt[finished], np.int64))
      # Finished slots and idle ones take what is ready now (``give`` may have made
      # new jobs).
      free = done | ~busy
      load(list(np.nonzero(free)[0]))
      busy = np.array([key is not None for key in slot])
      sched = schedule()
      carry = self._reset(carry, fresh, jnp.asarray(free), sched[0])
    peak = np.asarray(jax.device_get(carry[2]), np.int64)
    del carry, fresh
    clear_graph_cache()
    self.peak_usage = {
        "ncollision": int(peak[0]), "nacon": int(peak[1]), "nefc": int(peak[2]),
        "naconmax": self.naconmax_per_world * n, "njmax": self.njmax}
    return peak

  def stream(self, pull: Callable[[int], list], push: Callable[[list, SimResult], None]
             ) -> None:
    """Simulates manipulations as they become ready, until none is left.

    Unlike ``simulate``, the caller need not know all worlds up front: a slot that
    frees up asks ``pull`` for more, so the next manipulation of a sequence can start
    as soon as the previous one is done, while other sequences are still running (no
    slot waits for a round of manipulations to finish). Each world is simulated
    exactly as by ``simulate`` (fresh Data, same schedule), so results do not depend
    on the order or the company.

    Args:
      pull: ``pull(k)`` returns at most ``k`` ready items ``(key, vertices [V, 3],
        action [6])`` (keys hashable and unique among unfinished items; none is fine:
        it is asked again whenever a slot frees up or a result was pushed).
      push: ``push(keys, result)`` receives finished items with their ``SimResult``
        (batch ``len(keys)``), in completion order; it may make new items for
        ``pull``. An item that grasps nothing is pushed at once, unchanged.

    Buffer overflows: worlds with corrupt overflow bits are held back and, once
    nothing else is left, rerun with grown buffers (as ``simulate``: at most
    ``max_regrow`` times); after that they are pushed with ``overflow`` set, or
    raise with ``raise_on_overflow``. Out of device memory: with ``shrink_on_oom``
    the slots are halved and the interrupted items start over.
    """
    c = self.config
    rows: dict = {}  # key -> its world's ``world_schedule``, while unfinished
    front: list = []  # (key, job) to run before anything new: reruns, interrupted
    held: dict = {}  # key -> (qpos, qvel, bits) of worlds to rerun with grown buffers

    def finish(keys, qp, qv, bits):
      plan = Schedule(*(np.stack(f) for f in zip(*(rows.pop(k) for k in keys))))
      push(keys, self._result(plan, qp, qv, bits))

    def take(k):
      out = [front.pop(0) for _ in range(min(k, len(front)))]
      while len(out) < k:
        items = pull(k - len(out))
        if not items:
          break
        plan = make_schedule(c, np.stack([it[1] for it in items]),
                             np.stack([it[2] for it in items]))
        idle = []
        for i, (key, _, _) in enumerate(items):
          rows[key] = world_schedule(plan, i)
          if plan.total_steps[i] > 0:
            out.append((key, self._job(rows[key])))
          else:
            idle.append(key)
        if idle:  # nothing grasped: the state stays as it is, at once
          zeros = np.zeros((len(idle), 3 * c.num_vertices))
          finish(idle, zeros, zeros, np.zeros(len(idle), np.int64))
      return out

    def give(keys, qp, qv, bits):
      corrupt = (bits & _CORRUPT_BITS) != 0
      if self.grow_on_overflow and corrupt.any() and self._regrows < self.max_regrow:
        for i in np.nonzero(corrupt)[0]:
          held[keys[i]] = (qp[i], qv[i], bits[i])
        keep = np.nonzero(~corrupt)[0]
        keys, qp, qv, bits = [keys[i] for i in keep], qp[keep], qv[keep], bits[keep]
      if keys:
        finish(keys, qp, qv, bits)

    self._regrows = 0
    inflight: dict = {}
    while True:
      try:
        peak = self._slot_loop(take, give, inflight)
      except Exception as e:  # pylint: disable=broad-except
        if not self._can_shrink(e):
          raise
        self._shrink(e)
        front[:0] = list(inflight.items())
        continue
      if not held:
        return
      keys = list(held)
      qp, qv, bits = (np.stack(f) for f in zip(*(held[k] for k in keys)))
      held.clear()
      self._regrows += 1
      if self._grow(bits, peak):
        front.extend((key, self._job(rows[key])) for key in keys)
      else:  # nothing can help: they finish as they are
        finish(keys, qp, qv, bits)
        self._regrows = self.max_regrow
        front.extend(take(self.batch_size))  # what finishing them made ready, if any
        if not front:
          return

  def _shrink(self, error: Exception) -> None:
    """Halves ``batch_size`` after an out-of-memory ``error`` (see the class doc)."""
    import gc  # pylint: disable=g-import-not-at-top
    old = self.batch_size
    self.batch_size = max(1, old // 2)
    self.shrinks += 1
    clear_graph_cache()
    gc.collect()
    first = str(error).strip().splitlines()[0][:200] if str(error).strip() else ""
    warnings.warn(
        f"MJX batch of {old} worlds ran out of device memory ({type(error).__name__}: "
        f"{first}); running it as batches of {self.batch_size}", RuntimeWarning,
        stacklevel=3)

  def _grow(self, bits: np.ndarray, peak: np.ndarray) -> bool:
    """Grows the buffers named by the overflow ``bits`` by ``grow_factor``.

    Contact overflows (broadphase, narrowphase, CCD, which follows ``naconmax``) grow
    the contacts per world, row overflows (``nefc``, ``njmax_nnz``) grow ``njmax``;
    each to at least ``grow_factor`` x its recorded peak demand. The flex collision
    path clamps its counters at the capacity, so the peak can understate the demand
    and the growth is geometric. Other corrupting bits (height field, contact match
    sensor, islands) name buffers this class does not size: nothing grows.

    Returns:
      whether a buffer grew (a rerun can help).
    """
    n, f = self.batch_size, self.grow_factor
    seen = int(np.bitwise_or.reduce(bits & _CORRUPT_BITS))
    old = (self.naconmax_per_world, self.njmax)
    if seen & _CONTACT_BITS:
      need = int(np.ceil(f * max(peak[0], peak[1]) / n))
      self.naconmax_per_world = max(int(np.ceil(f * old[0])), need)
    if seen & _ROW_BITS:
      self.njmax = max(int(np.ceil(f * old[1])), int(np.ceil(f * peak[2])))
    if not seen & (_CONTACT_BITS | _ROW_BITS):
      return False
    warnings.warn(
        f"MJX buffers overflowed (bits {seen}, peak demand {self.peak_usage}); rerunning "
        f"the batch with naconmax_per_world {old[0]} -> {self.naconmax_per_world}, njmax "
        f"{old[1]} -> {self.njmax}", RuntimeWarning, stacklevel=3)
    return True


# CUDA graph capture modes of MJX warp (``warp.JaxCallableGraphMode`` names, lower
# case); ``None`` leaves MJX's default ("warp" on a GPU, "jax" on Warp's CPU device).
GRAPH_MODES = ("none", "jax", "warp", "warp_staged", "warp_staged_ex")


def _graph_mode_arg(graph_mode: str | None) -> dict:
  """``mjx.put_model`` keyword for ``graph_mode`` (empty for MJX's default)."""
  if graph_mode is None:
    return {}
  import warp  # pylint: disable=g-import-not-at-top
  return {"graph_mode": getattr(warp.JaxCallableGraphMode, graph_mode.upper())}


def prefer_cubin() -> None:
  """Makes Warp build (and look up) CUDA kernels as CUBIN unless a format was chosen.

  Warp's automatic choice is PTX when the driver is newer than its bundled toolkit
  (the driver then JIT-compiles it at load) and CUBIN otherwise; a kernel cache built
  ahead of time without a GPU (``scripts/warp_aot.py``) holds CUBIN, so the GPU must
  ask for CUBIN to find it. The format does not enter Warp's module hash.
  """
  import warp  # pylint: disable=g-import-not-at-top
  if warp.config.cuda_output is None:
    warp.config.cuda_output = "cubin"


def clear_graph_cache() -> None:
  """Drops the CUDA graphs Warp captured for its JAX calls (and their scratch
  memory); a no-op without Warp or where nothing was captured."""
  try:
    import warp  # pylint: disable=g-import-not-at-top
  except ImportError:
    return
  clear = getattr(warp, "clear_jax_callable_graph_cache", None)
  if clear is not None:
    clear()


def is_out_of_memory(error: BaseException) -> bool:
  """Whether ``error`` (a Warp, CUDA or XLA error) says the device ran out of
  memory (XLA: RESOURCE_EXHAUSTED; CUDA/Warp: "out of memory", "failed to
  allocate")."""
  text = f"{type(error).__name__}: {error}".lower()
  # Warp's allocator raises "Failed to allocate N bytes on device" (its "out of
  # memory" goes to stderr only; seen on an H100).
  return ("out of memory" in text or "resource_exhausted" in text or
          "failed to allocate" in text or "oom" in text.split())

