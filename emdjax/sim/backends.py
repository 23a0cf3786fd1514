"""Batched cloth manipulation behind one interface, on two backends.

``make_simulator(config, "cpu")`` steps C MuJoCo (``mujoco.batch.Batch``: one
``mj_step`` per world per call, on a thread pool); ``make_simulator(config, "mjx")``
steps MJX ``impl="warp"`` (MuJoCo Warp) over a ``jax.vmap`` of worlds, on the GPU or
on Warp's CPU device. Both run the schedule of ``emdjax.sim.manipulation``:

* Pinning: the pinned vertices' ``qpos`` are overwritten with ``start + offset(t)``
  and their ``qvel`` with the finite-difference velocity to the next step's offset
  before every physics step, per world (MuJoCo equalities are fixed at compile time
  and cannot grasp arbitrary vertices).
* Each world runs exactly ``num_move_steps + num_settle_steps`` steps whatever the
  other worlds of its batch do (a finished world is frozen), so results do not depend
  on the batch a manipulation landed in.
* A manipulation that grasps nothing returns its input unchanged.

Start states have zero velocity. Results are world-frame settled positions; the
network-frame step (shift by the displacement) is ``make_step_fn``.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Callable, NamedTuple, Protocol

import mujoco
import mujoco.batch  # noqa: F401  (registers mujoco.batch)

import numpy as np

from emdjax.sim import cloth
from emdjax.sim import manipulation as manip
from emdjax.sim.config import SimConfig

BACKENDS = ("cpu", "mjx")


class SimResult(NamedTuple):
  """Outcome of one batch of manipulations.

  vertices: [B, V, 3] float64 metres, settled positions, world frame of the input.
  grasped: [B] bool, some vertex was pinned.
  diverged: [B] bool, non-finite, outside ``max_abs_coord``, not at rest
    (``max_speed > rest_speed``) after settling, or a MuJoCo error / buffer overflow.
  max_speed: [B] float64 m/s, fastest vertex at the end.
  world_steps: [B] int64, physics steps simulated for each world.
  overflow: [B] bool, an MJX contact/constraint buffer overflowed (always False on
    the CPU backend, whose buffers grow).
  failed: [B] bool, MuJoCo reported an error for the world (C backend).
  ``divergence_reasons(config, vertices, max_speed, failed, overflow)`` says which
  check flagged a diverged world.
  """

  vertices: np.ndarray
  grasped: np.ndarray
  diverged: np.ndarray
  max_speed: np.ndarray
  world_steps: np.ndarray
  overflow: np.ndarray
  failed: np.ndarray


class Simulator(Protocol):
  """What both backends provide."""

  config: SimConfig
  backend: str

  def simulate(self, vertices, actions) -> SimResult:
    """Runs ``actions [B, 6]`` from ``vertices [B, V, 3]`` (at rest)."""


class _Plan(NamedTuple):
  """Per-world schedule derived from inputs (host side)."""

  vertices: np.ndarray  # [B, V, 3] float64
  actions: np.ndarray  # [B, 6]
  pinned: np.ndarray  # [B, V] bool
  grasped: np.ndarray  # [B] bool
  move_steps: np.ndarray  # [B] int64
  total_steps: np.ndarray  # [B] int64, 0 when nothing is grasped


def _plan(config: SimConfig, vertices, actions) -> _Plan:
  x = manip.check_vertices(vertices, config.num_vertices)
  a = manip.check_actions(actions, batch=x.shape[0])
  pinned = manip.grasp_mask(x, a, config.pick_radius, config.snap_radius)
  grasped = pinned.any(axis=1)
  move = manip.num_move_steps(np.linalg.norm(a[:, 4:6], axis=1), config)
  total = np.where(grasped, move + manip.num_settle_steps(config), 0)
  return _Plan(x, a, pinned, grasped, move, total)


def _world(plan: _Plan, w: int) -> _Plan:
  """World ``w`` of ``plan`` (each field without its batch axis)."""
  return _Plan(*(f[w] for f in plan))


DIVERGENCE_REASONS = ("non_finite", "outside", "not_at_rest", "sim_error", "overflow")


def divergence_reasons(config: SimConfig, vertices: np.ndarray, speeds: np.ndarray,
                       failed: np.ndarray, overflow: np.ndarray) -> dict[str, np.ndarray]:
  """Per world ``[B]`` bool, why a settled state counts as diverged.

  Keys ``DIVERGENCE_REASONS``: non-finite positions or speed; a vertex outside
  ``max_abs_coord``; fastest vertex above ``rest_speed`` after settling (finite states
  only); a MuJoCo error (``failed``); an MJX buffer overflow. A world may have several.
  """
  finite = np.all(np.isfinite(vertices), axis=(1, 2)) & np.isfinite(speeds)
  inside = np.all(np.abs(np.nan_to_num(vertices, nan=np.inf)) <= config.max_abs_coord,
                  axis=(1, 2))
  return {"non_finite": ~finite, "outside": finite & ~inside,
          "not_at_rest": finite & (np.nan_to_num(speeds, nan=np.inf) > config.rest_speed),
          "sim_error": np.asarray(failed, bool), "overflow": np.asarray(overflow, bool)}


def _checks(config: SimConfig, plan: _Plan, vertices: np.ndarray, speeds: np.ndarray,
            failed: np.ndarray, overflow: np.ndarray, world_steps: np.ndarray) -> SimResult:
  """Puts back ungrasped inputs and flags divergence."""
  vertices = np.where(plan.grasped[:, None, None], vertices, plan.vertices)
  speeds = np.where(plan.grasped, speeds, 0.0)
  reasons = divergence_reasons(config, vertices, speeds, failed, overflow)
  diverged = np.any(np.stack(list(reasons.values())), axis=0)
  return SimResult(vertices, plan.grasped, diverged, speeds, world_steps, overflow, failed)


class CpuSimulator:
  """C MuJoCo, worlds stepped on ``nthread`` threads by ``mujoco.batch.Batch``."""

  backend = "cpu"

  def __init__(self, config: SimConfig, batch_size: int | None = None, nthread: int = 0):
    if nthread < 0:
      raise ValueError(f"nthread must be >= 0 (0: all CPUs), got {nthread}")
    self.config = config
    self.batch_size = batch_size
    self.nthread = nthread or (os.cpu_count() or 1)
    self.model = cloth.build_model(config)
    self.rest = cloth.vertex_rest_positions(self.model, config)

  def simulate(self, vertices, actions) -> SimResult:
    """See ``Simulator.simulate``; any batch size (``batch_size`` is a hint only)."""
    return self._simulate(_plan(self.config, vertices, actions), 0)[0]

  def trajectory(self, vertices, actions, every: int | None = None
                 ) -> tuple[SimResult, "Recording"]:
    """``simulate``, also recording the cloth while it moves (for videos and viewers).

    Args:
      vertices: [B, V, 3] start states (at rest), world frame.
      actions: [B, 6].
      every: physics steps between recorded frames (default: one animation frame,
        ``manipulation.steps_per_frame``).

    Returns:
      ``(result, recording)``: ``result`` equals ``simulate``'s bit for bit;
      ``recording.frames [T, B, V, 3]`` holds the positions at physics steps
      ``recording.steps`` = 0, every, 2 every, ... and the last step of the longest
      world (a finished world holds its settled state, one that grasps nothing its
      input).
    """
    every = manip.steps_per_frame(self.config) if every is None else every
    if not (isinstance(every, (int, np.integer)) and every >= 1):
      raise ValueError(f"every must be an integer >= 1 (physics steps), got {every!r}")
    plan = _plan(self.config, vertices, actions)
    result, frames, steps = self._simulate(plan, int(every))
    return result, Recording(np.stack(frames), np.asarray(steps), plan.pinned,
                             np.where(plan.grasped, plan.move_steps, 0), plan.actions,
                             result.grasped)

  def _simulate(self, plan: _Plan, every: int):
    """The batch's simulation; with ``every > 0`` also its frames and their step
    indices (see ``trajectory``)."""
    c = self.config
    b, v = plan.pinned.shape
    out = plan.vertices.copy()
    frames, steps = ([out.copy()], [0]) if every else (None, None)
    speeds = np.zeros(b)
    failed = np.zeros(b, bool)
    steps_done = np.zeros(b, np.int64)
    todo = np.nonzero(plan.grasped)[0]
    if todo.size:
      batch = mujoco.batch.Batch(self.model, nsim=todo.size,
                                 nthread=min(self.nthread, todo.size))
      batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE.value)
      qpos, qvel = batch.bind("qpos"), batch.bind("qvel")
      positions = lambda: np.asarray(qpos).reshape(todo.size, v, 3) + self.rest
      start = plan.vertices[todo] - self.rest  # [n, V, 3] qpos of the start state
      qpos[:] = start.reshape(todo.size, -1)
      qvel[:] = 0.0
      pinned = plan.pinned[todo]
      move = plan.move_steps[todo]
      total = plan.total_steps[todo]
      disp = plan.actions[todo, 4:6]
      alive = np.ones(todo.size, bool)
      last = int(total.max())
      for k in range(last):
        moving = np.nonzero((k < move) & alive)[0]
        if moving.size:
          offset, vel = manip.pin_targets(k, disp[moving], c)
          q = qpos[moving].reshape(moving.size, v, 3)
          w = qvel[moving].reshape(moving.size, v, 3)
          m = pinned[moving]
          q = np.where(m[..., None], start[moving] + offset[:, None], q)
          w = np.where(m[..., None], np.broadcast_to(vel[:, None], w.shape), w)
          qpos[moving] = q.reshape(moving.size, -1)
          qvel[moving] = w.reshape(moving.size, -1)
        active = np.nonzero((k < total) & alive)[0]
        try:
          batch.step(ids=active)
        except mujoco.batch.SimulationError as e:
          alive[e.ids] = False
        steps_done[todo[active]] += 1
        if every and ((k + 1) % every == 0 or k + 1 == last):
          frame = out.copy()
          frame[todo] = positions()
          frames.append(frame)
          steps.append(k + 1)
      failed[todo] = ~alive
      out[todo] = positions()
      speeds[todo] = np.linalg.norm(np.asarray(qvel).reshape(todo.size, v, 3), axis=-1).max(1)
    result = _checks(c, plan, out, speeds, failed, np.zeros(b, bool), steps_done)
    return result, frames, steps


class Recording(NamedTuple):
  """One recorded batch of manipulations (``CpuSimulator.trajectory``).

  frames: [T, B, V, 3] float64 world-frame positions.
  steps: [T] int, the physics step of each frame (0: the start state).
  pinned: [B, V] bool, the grasped vertices.
  move_steps: [B] int, steps with the hands holding (0 when nothing is grasped).
  actions: [B, 6] as simulated.
  grasped: [B] bool.
  """

  frames: np.ndarray
  steps: np.ndarray
  pinned: np.ndarray
  move_steps: np.ndarray
  actions: np.ndarray
  grasped: np.ndarray

  def held(self) -> np.ndarray:
    """[T, B, V] bool: the vertices in the hands at each frame."""
    holding = self.steps[:, None] < self.move_steps[None, :]  # [T, B]
    return holding[..., None] & self.pinned[None]


class RecordingSimulator:
  """Wraps a ``CpuSimulator``: ``simulate`` as usual, keeping every call's frames.

  ``make_batch_step_fn(RecordingSimulator(sim))`` executes plans exactly as the
  wrapped simulator does and leaves in ``recorded`` one ``Recording`` per call, with
  the actions as simulated (after the step's grasp unwrapping), for
  ``emdjax.eval.render.cloth_video`` or a viewer.
  """

  def __init__(self, simulator: CpuSimulator, every: int | None = None):
    if not hasattr(simulator, "trajectory"):
      raise TypeError(f"{type(simulator).__name__} cannot record trajectories "
                      "(use the cpu backend)")
    self.simulator = simulator
    self.config = simulator.config
    self.backend = simulator.backend
    self.every = every
    self.recorded: list[Recording] = []

  def simulate(self, vertices, actions) -> SimResult:
    result, recording = self.simulator.trajectory(vertices, actions, self.every)
    self.recorded.append(recording)
    return result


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
  measured) and 8 V rows (measured peak: 4.2 V). Overflow bit 8 (EPA_HORIZON, a dropped contact, not a full buffer) keeps
  the world and is only counted (``epa_horizon_worlds``, ``last_epa_horizon``).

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
    plan = _plan(c, vertices, actions)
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

  def _result(self, plan: _Plan, qpos: np.ndarray, qvel: np.ndarray,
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
    return _checks(self.config, plan, qpos.reshape(b, v, 3) + self.rest, speeds,
                   np.zeros(b, bool), overflow, plan.total_steps.copy())

  def _can_shrink(self, error: Exception) -> bool:
    """Whether ``error`` is an out-of-memory error that halving the slots may fix."""
    return (self.shrink_on_oom and self.batch_size > 1 and self.shrinks < self.max_shrink
            and is_out_of_memory(error))

  def _run(self, plan: _Plan, worlds: np.ndarray):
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
      return [(r, self._job(_world(plan, worlds[r]))) for r in rows]

    def give(rows, qp, qv, bt):
      out_q[rows], out_v[rows], out_b[rows] = qp, qv, bt

    peak = self._slot_loop(take, give, {})
    return out_q, out_v, out_b, peak

  def _job(self, world: _Plan) -> tuple:
    """Slot inputs of one world (``_world``): start qpos [3 V], pinned [3 V], (dx, dy),
    move steps, total steps."""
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
    rows: dict = {}  # key -> its world's _Plan row (``_world``), while unfinished
    front: list = []  # (key, job) to run before anything new: reruns, interrupted
    held: dict = {}  # key -> (qpos, qvel, bits) of worlds to rerun with grown buffers

    def finish(keys, qp, qv, bits):
      plan = _Plan(*(np.stack(f) for f in zip(*(rows.pop(k) for k in keys))))
      push(keys, self._result(plan, qp, qv, bits))

    def take(k):
      out = [front.pop(0) for _ in range(min(k, len(front)))]
      while len(out) < k:
        items = pull(k - len(out))
        if not items:
          break
        plan = _plan(c, np.stack([it[1] for it in items]), np.stack([it[2] for it in items]))
        idle = []
        for i, (key, _, _) in enumerate(items):
          rows[key] = _world(plan, i)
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


def make_simulator(config: SimConfig, backend: str = "cpu", batch_size: int | None = None,
                   **backend_options: Any) -> Simulator:
  """A batched cloth simulator.

  Args:
    config: the cloth and motion parameters.
    backend: ``"cpu"`` (C MuJoCo on threads; option ``nthread``, 0 = all CPUs) or
      ``"mjx"`` (MJX warp; options ``naconmax_per_world``, ``njmax``, ``chunk_steps``,
      ``raise_on_overflow``, ``compiler_options``, ``graph_mode``, ``shrink_on_oom``;
      see ``MjxSimulator``).
    batch_size: worlds per call; required for ``"mjx"``, where it is the number of
      slots of the one compiled program (any number of worlds runs through them,
      refilled as manipulations finish; unused slots hold a resting flat cloth).
    **backend_options: passed to the backend.

  Returns:
    An object with ``simulate(vertices [B, V, 3], actions [B, 6]) -> SimResult``.
  """
  if backend == "cpu":
    return CpuSimulator(config, batch_size=batch_size, **backend_options)
  if backend == "mjx":
    return MjxSimulator(config, batch_size=batch_size, **backend_options)
  raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


def shift_to_next_frame(settled: np.ndarray, actions: np.ndarray,
                        grasped: np.ndarray) -> np.ndarray:
  """Network frame of the next state: ``settled - (dx, dy, 0)`` when grasped.

  Args:
    settled: [B, V, 3] world-frame (current frame) settled positions.
    actions: [B, 6].
    grasped: [B] bool.

  Returns:
    [B, V, 3] positions in the frame of the next state.
  """
  shift = np.zeros((len(actions), 1, 3))
  shift[:, 0, :2] = np.where(grasped[:, None], actions[:, 4:6], 0.0)
  return settled - shift


def make_batch_step_fn(simulator: Simulator, strict: bool = True,
                       grasp_period: float | None = None
                       ) -> Callable[[Any, Any], np.ndarray]:
  """``step(vertices [B, V, 3], actions [B, 6]) -> next [B, V, 3]`` (network frames).

  Args:
    simulator: a batched simulator (``make_simulator``).
    strict: raise RuntimeError naming the worlds whose simulation diverged (data
      generation, tests). With ``strict=False`` (executing plans for evaluation, where
      a planner may propose wild actions) a diverged world keeps its simulated state
      when that is finite, or its input state otherwise, and a warning names them.
    grasp_period: executing plans made on the wrapped voxel view: each grasp point
      first moves to its periodic image nearest the cloth (``manip.unwrap_grasps``;
      the viewport's ``2 * half_extent``). None: grasp points are taken as given.
  """
  if grasp_period is not None and not (np.isfinite(grasp_period) and grasp_period > 0):
    raise ValueError(f"grasp_period must be a finite number > 0 or None, got {grasp_period!r}")

  def step(vertices, actions) -> np.ndarray:
    a = manip.check_actions(actions)
    x = np.asarray(vertices, np.float64)
    if grasp_period is not None:
      a = manip.unwrap_grasps(x, a, grasp_period)
    result = simulator.simulate(x, a)
    bad = np.nonzero(result.diverged)[0]
    if bad.size and strict:
      raise RuntimeError(f"simulation diverged in worlds {bad}")
    out = shift_to_next_frame(result.vertices, a, result.grasped)
    if bad.size:
      broken = ~np.all(np.isfinite(out.reshape(out.shape[0], -1)), axis=1)
      out[broken] = x[broken]
      warnings.warn(f"simulation diverged (non-finite, out of the scene or not at rest) in "
                    f"worlds {bad}; non-finite ones ({np.nonzero(broken)[0]}) keep their "
                    f"input state", RuntimeWarning, stacklevel=2)
    return out.astype(np.float32)

  step.grasp_period = grasp_period  # read by reports.check_grasp_period
  return step


def make_step_fn(simulator: Simulator) -> Callable[[Any, Any], np.ndarray]:
  """``step(vertices [V, 3], action [6]) -> next_vertices [V, 3]`` float32 (network frame).

  For closed-loop execution: the next state is shifted by the displacement when
  something was grasped (``shift_to_next_frame``). Accepts NumPy or JAX arrays.
  """
  batch_step = make_batch_step_fn(simulator)

  def step(vertices, action) -> np.ndarray:
    x = np.asarray(vertices, np.float64)
    a = np.asarray(action, np.float64)
    if x.ndim != 2 or a.shape != (manip.ACTION_SIZE,):
      raise ValueError(f"step takes vertices [V, 3] and action [6], got {x.shape} and "
                       f"{a.shape}")
    return batch_step(x[None], a[None])[0]

  return step
