r"""Benchmarks; one function per task in ``TASKS``.

Simulation throughput (world-steps/s, vertex-steps/s, first-call compile time,
buffer overflows, peak memory), CPU here and MJX warp on the GPU:
  python experiments/benchmark.py --task=sim --backend=cpu --grid=15,21 --worlds=2,8
  python experiments/benchmark.py --task=sim --backend=mjx --grid=21,31,41 \
      --worlds=256,512,1024 --out=sim_bench.json

``--steps=N`` runs a fixed lift-and-drag of exactly N physics steps per world (no
settling); ``--steps=0`` runs random manipulations from the flat state (the dataset's
first-step mix; each world runs its own length, a batch runs to its longest).
Kernel launches per training step and planner iteration, read from the compiled
programs (no timing; ``--target=h100`` compiles for an H100 without one, in the
environment of ``scripts/setup_aot_env.sh``):
  python experiments/benchmark.py --task=kernels --target=local --grid=21

With ``--steps > 0`` there is no settling, so the ``diverged`` column (which includes
"not at rest") counts every world; it is meaningful only with ``--steps=0``.
"""

import dataclasses
import itertools
import json
import resource
import sys
import time

from absl import app
from absl import flags
import numpy as np

# The sim config is plain Python; MuJoCo itself is imported only by the sim task, so
# the train and plan tasks run where MuJoCo is not installed.
from emdjax import _cli
from emdjax.eval import tables
from emdjax.sim.config import SimConfig

_TASK = flags.DEFINE_string("task", "sim", "which benchmark to run")
_OUT = flags.DEFINE_string("out", None, "write the results as JSON here (an existing file "
                           "is refused before any work, unless --overwrite)")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "replace an existing --out file")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "simulator backend")
_GRID = flags.DEFINE_list("grid", ["21"], "grid sizes")
_WORLDS = flags.DEFINE_list("worlds", ["2"], "worlds per batch")
_STEPS = flags.DEFINE_integer("steps", 100, "physics steps per world (0: random manipulations)")
_TIMESTEP = flags.DEFINE_float("timestep", SimConfig.timestep, "physics timestep, s")
_REST = flags.DEFINE_float("rest_speed", SimConfig.rest_speed, "sim: the rest check's "
                           "threshold, m/s (rows count the worlds above it as diverged)")
_ITERS = flags.DEFINE_integer("solver_iterations", SimConfig.solver_iterations, "solver iterations")
_LS = flags.DEFINE_integer("ls_iterations", SimConfig.ls_iterations, "line-search iterations")
_REPEATS = flags.DEFINE_integer("repeats", 2, "timed calls after the first")
_NTHREAD = flags.DEFINE_integer("nthread", 0, "cpu threads (0: all)")
_NACON = flags.DEFINE_integer("naconmax_per_world", None, "mjx contacts per world")
_NJMAX = flags.DEFINE_integer("njmax", None, "mjx constraint rows per world")
_GRAPH_MIN = flags.DEFINE_integer("xla_gpu_graph_min_graph_size", None,
                                  "XLA GPU compiler option (the MJX warp benchmark uses 1)")
_SEED = flags.DEFINE_integer("seed", 0, "seed of the random manipulations")
_START_DATA = flags.DEFINE_string(
    "start_data", None, "sim: start the manipulations from stored states of this dataset "
    "(complete or not, e.g. a cut-off generation) instead of the flat cloth; grasp points "
    "at random vertices of each state")
_START_STATE = flags.DEFINE_integer("start_state", 1, "sim, with --start_data: which state "
                                    "of the stored sequences (0 flat, 1-2 folded)")
_SLOTS = flags.DEFINE_integer(
    "slots", None, "sim, mjx: simulator slots (batch_size; refilled as manipulations "
    "finish); default: one per world")
_GRAPH_MODE = flags.DEFINE_list(
    "graph_mode", ["default"], "sim, mjx: CUDA graph modes to time, 'default' (MJX's "
    "choice) or names of emdjax.sim.backends.GRAPH_MODES")


def _peak_memory() -> dict:
  out = {"host_max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
  try:
    import jax  # pylint: disable=g-import-not-at-top
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
      out["device_peak_mb"] = stats["peak_bytes_in_use"] / 2**20
  except Exception:  # pylint: disable=broad-except
    pass
  return out


def _start_states(config: SimConfig, worlds: int, gen: np.random.Generator,
                  start_data: str | None, start_state: int) -> np.ndarray:
  """[worlds, V, 3] start states: the flat cloth, or stored states of ``start_data``."""
  from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
  from emdjax.sim import cloth  # pylint: disable=g-import-not-at-top
  v = config.num_vertices
  if start_data is None:
    return np.broadcast_to(cloth.flat_vertices(config), (worlds, v, 3)).copy()
  stored = dataset.finished_vertices(start_data)
  if stored.shape[2] != v:
    raise ValueError(f"--start_data {start_data!r} holds {stored.shape[2]} vertices per "
                     f"state, the {config.grid} x {config.grid} cloth has {v}")
  if not 0 <= start_state < stored.shape[1]:
    raise ValueError(f"--start_state must be in [0, {stored.shape[1] - 1}], got "
                     f"{start_state}")
  rows = gen.choice(stored.shape[0], size=worlds, replace=worlds > stored.shape[0])
  return np.asarray(stored[np.sort(rows), start_state], np.float64)


def _workload(config: SimConfig, worlds: int, steps: int, seed: int,
              start_data: str | None = None, start_state: int = 1):
  """Start states and actions for one batch."""
  gen = np.random.default_rng(seed)
  v = config.num_vertices
  start = _start_states(config, worlds, gen, start_data, start_state)
  pick = gen.integers(0, v, size=(worlds, 2))
  two = gen.random(worlds) < 0.5
  idx = np.arange(worlds)
  g1 = start[idx, pick[:, 0], :2]
  g2 = np.where(two[:, None], start[idx, pick[:, 1], :2], g1)
  if steps > 0:
    # Horizontal travel of exactly `steps` steps (at least the lift), random direction.
    length = max(steps * config.timestep / config.frame_dt * config.speed, config.lift_height)
    angle = gen.uniform(0, 2 * np.pi, worlds)
    disp = length * np.stack([np.cos(angle), np.sin(angle)], axis=1)
  else:
    disp = gen.uniform(-1.4, 1.4, size=(worlds, 2))
  actions = np.concatenate([g1, g2, disp], axis=1)
  return start, actions


def _divergence_breakdown(sim, res) -> dict:
  """Why the last call's worlds diverged, and (MJX) how many had an EPA contact
  dropped, overall and among the diverged ones (is EPA behind the rest-check
  failures?)."""
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  reasons = backends.divergence_reasons(sim.config, res.vertices, res.max_speed,
                                        res.failed, res.overflow)
  out = {"diverged_reasons": {k: int(v.sum()) for k, v in reasons.items() if v.any()}}
  moved = res.max_speed[res.grasped]
  if moved.size:  # fastest vertex at the end (the rest check compares it to rest_speed)
    out["end_speed_m_s"] = {q: float(np.percentile(moved, p))
                            for q, p in (("p50", 50), ("p90", 90), ("max", 100))}
  epa = getattr(sim, "last_epa_horizon", None)
  if epa is not None and len(epa) == len(res.diverged):
    out["epa_worlds"] = int(epa.sum())
    out["diverged_with_epa"] = int((epa & res.diverged).sum())
  return out


def sim_task() -> list[dict]:
  """World-steps/s per grid and batch size."""
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  rows = []
  modes = [None if m == "default" else m for m in _GRAPH_MODE.value]
  if _BACKEND.value == "cpu":
    modes = [None]
  for grid, worlds, mode in itertools.product(map(int, _GRID.value),
                                              map(int, _WORLDS.value), modes):
    config = SimConfig(grid=grid, timestep=_TIMESTEP.value, rest_speed=_REST.value,
                       solver_iterations=_ITERS.value,
                       ls_iterations=_LS.value,
                       settle_frames=0 if _STEPS.value > 0 else SimConfig.settle_frames)
    options = {}
    if _BACKEND.value == "cpu":
      options["nthread"] = _NTHREAD.value
    else:
      options["raise_on_overflow"] = False
      if _NACON.value:
        options["naconmax_per_world"] = _NACON.value
      if _NJMAX.value:
        options["njmax"] = _NJMAX.value
      if mode is not None:
        options["graph_mode"] = mode
      if _GRAPH_MIN.value is not None:
        options["compiler_options"] = {
            "xla_gpu_graph_min_graph_size": _GRAPH_MIN.value}
    t0 = time.perf_counter()
    slots = _SLOTS.value if _BACKEND.value == "mjx" and _SLOTS.value else worlds
    sim = backends.make_simulator(config, _BACKEND.value, batch_size=slots, **options)
    x, a = _workload(config, worlds, _STEPS.value, _SEED.value, _START_DATA.value,
                     _START_STATE.value)
    res = sim.simulate(x, a)
    first = time.perf_counter() - t0
    times, overflow, diverged = [], bool(res.overflow.any()), int(res.diverged.sum())
    for _ in range(_REPEATS.value):
      t = time.perf_counter()
      res = sim.simulate(x, a)
      times.append(time.perf_counter() - t)
      overflow |= bool(res.overflow.any())
    wall = float(np.median(times)) if times else first
    steps = int(res.world_steps.sum())
    # Slot-steps if every slot ran until the longest manipulation (slots == worlds).
    padded = int(res.world_steps.max()) * worlds
    row = {
        "backend": _BACKEND.value, "grid": grid, "vertices": config.num_vertices,
        "worlds": worlds, "slots": slots, "graph_mode": mode or "default",
        "start": (f"state {_START_STATE.value} of {_START_DATA.value}" if _START_DATA.value
                  else "flat"),
        "timestep": config.timestep, "rest_speed": config.rest_speed,
        "solver_iterations": config.solver_iterations, "ls_iterations": config.ls_iterations,
        "steps_per_world": int(res.world_steps.max()), "world_steps": steps,
        "wall_s": wall, "world_steps_per_s": steps / wall,
        "vertex_steps_per_s": steps * config.num_vertices / wall,
        "padded_world_steps_per_s": padded / wall,
        "first_call_s": first, "overflow": overflow, "diverged": diverged,
        **_divergence_breakdown(sim, res),
        "naconmax_per_world": getattr(sim, "naconmax_per_world", None),
        "njmax": getattr(sim, "njmax", None), "oom_shrinks": getattr(sim, "shrinks", 0),
        "buffer_peaks": getattr(sim, "peak_usage", None), **_peak_memory(),
    }
    rows.append(row)
    print(json.dumps(row), flush=True)
  return rows


_CONFIG = flags.DEFINE_string("config", "C4", "train/plan: paper configuration")
_WORKDIR = flags.DEFINE_string("workdir", None, "plan: trained run to plan with (default: "
                               "random init)")
_BATCH = flags.DEFINE_integer("batch_size", 16, "train: batch size")
_STEPS_PER_CALL = flags.DEFINE_list("steps_per_call", ["100"], "train: steps per jitted call")
_PLAN_LENGTHS = flags.DEFINE_list("plan_lengths", ["1", "2", "3"], "plan: plan lengths")
_PLAN_BATCH = flags.DEFINE_list("plan_batch", ["64", "256"], "plan: tasks per plan_batch call")
_MODE = flags.DEFINE_enum("mode", None, ["latent", "voxel"], "plan: planner mode "
                          "(default: the configuration's)")
_PLAN_BUDGETS = flags.DEFINE_list("plan_budgets", [], "plan: search budgets "
                                  "INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL] to time "
                                  "(default: the config's, the paper's 10x100, with "
                                  "--plan_patience)")
_PARTS_K = flags.DEFINE_integer("parts_calls", 50, "train_parts: chained calls per timing")
_PATIENCE = flags.DEFINE_integer("plan_patience", None, "plan: stagnation patience (default: "
                                 "the configuration's; = max iterations times a full search)")
_CHECK_EVERY = flags.DEFINE_list("plan_check_every", [], "plan: PlanConfig.check_every "
                                  "values to time (iterations per while-loop trip, i.e. "
                                  "per device->host stop test; default: the config's)")
_GRAD_MODE = flags.DEFINE_list("grad_mode", ["reverse", "forward"], "plan: action-gradient "
                                "modes to time (PlanConfig.grad_mode)")
_SEEDS = flags.DEFINE_list("seeds", ["1"], "train: seeds trained side by side on the "
                            "first device (emdjax.train.multi; 1 = trainer.train's step)")
_CONV_IMPL = flags.DEFINE_list("conv_impl", ["xla", "gemm"], "train/train_parts: "
                                "ModelConfig.conv_impl values to time")
_SAMPLE_AHEAD = flags.DEFINE_list("sample_ahead", ["0"], "train/train_parts: TrainConfig."
                                   "sample_ahead values of the whole-step rows (0: each "
                                   "step samples its own batch)")
_MERGE_PULLBACKS = flags.DEFINE_list("merge_pullbacks", ["1"], "train: TrainConfig."
                                     "merge_pullbacks values of the rows (1: loss_c's "
                                     "pullback through M vmapped with loss_s's; 0: "
                                     "two passes)")
_FLAT_PARAMS = flags.DEFINE_list("flat_params", ["auto"], "train/kernels: TrainConfig."
                                 "flat_params values of the rows (1: the steps carry the "
                                 "parameters as one flat vector; 0: as the tree; auto: "
                                 "by the platform, the target's for kernels)")
_FOLD_BIASES = flags.DEFINE_list("fold_biases", ["1"], "train/kernels: TrainConfig."
                                  "fold_biases values of the rows (1, the default: M's "
                                  "biases are rows of its stacked kernels; acts only "
                                  "with flat_params)")
_CANDIDATE_SEARCH = flags.DEFINE_list("candidate_search", ["auto"], "train: AugmentConfig."
                                      "candidate_search values of the rows (how the "
                                      "failure rows' off-cloth points are found: loop, "
                                      "all, auto)")
_COMPUTE_DTYPE = flags.DEFINE_list("compute_dtype", ["float32"], "train/train_parts/plan: "
                                   "ModelConfig.compute_dtype values to time")
_FEATURES = flags.DEFINE_list("features", None, "train/train_parts/plan/kernels: encoder "
                              "feature maps replacing the configuration's (a small model, "
                              "e.g. 2,2,2,2,2,4; rows name it)")
_M_LAYERS = flags.DEFINE_integer("m_layers", None, "train/train_parts/plan/kernels: layers "
                                 "of M replacing the configuration's (rows name it)")
_PAPER_STEPS = 1_250_000


def _experiment():
  """The --config experiment with --features and --m_layers applied; its name says so."""
  from emdjax import configs  # pylint: disable=g-import-not-at-top
  e = configs.experiment(_CONFIG.value)
  sizes = {}
  if _FEATURES.value:
    sizes["features"] = _cli.int_list(_FEATURES.value, "features")
  if _M_LAYERS.value is not None:
    sizes["m_layers"] = _M_LAYERS.value
  if not sizes:
    return e
  name = e.name + "".join(f" {k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"
                          for k, v in sizes.items())
  return dataclasses.replace(e, name=name, model=dataclasses.replace(e.model, **sizes))


def _flat_values() -> list[bool | str]:
  """``--flat_params`` as TrainConfig.flat_params values ("auto" kept)."""
  values = []
  for f in _FLAT_PARAMS.value:
    if f not in ("0", "1", "auto"):
      raise ValueError(f"--flat_params values must be 0, 1 or auto, got {f!r}")
    values.append("auto" if f == "auto" else f == "1")
  return values


def _fold_values() -> list[bool]:
  """``--fold_biases`` as TrainConfig.fold_biases values."""
  if any(f not in ("0", "1") for f in _FOLD_BIASES.value):
    raise ValueError(f"--fold_biases values must be 0 or 1, got {_FOLD_BIASES.value}")
  return [f == "1" for f in _FOLD_BIASES.value]


def _repeats_a_row(flat: bool, fold: bool) -> bool:
  """Whether a row with resolved ``flat_params`` and this ``fold_biases`` value is the
  same program as an earlier one: fold_biases acts only with flat_params, so the tree
  runs once (with the first ``--fold_biases`` value)."""
  return not flat and fold != _fold_values()[0]


def _timed(fn, repeats):
  import jax  # pylint: disable=g-import-not-at-top
  t0 = time.perf_counter()
  jax.block_until_ready(fn(0))
  first = time.perf_counter() - t0
  times = []
  for r in range(1, repeats + 1):
    t = time.perf_counter()
    jax.block_until_ready(fn(r))
    times.append(time.perf_counter() - t)
  return first, times


def _synthetic_split(grid: int, sequences: int, seed: int):
  """A device-resident split of perturbed flat cloths (timing only)."""
  import jax  # pylint: disable=g-import-not-at-top
  from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
  gen = np.random.default_rng(seed)
  u = np.linspace(-0.7, 0.7, grid, dtype=np.float32)
  ux, uy = np.meshgrid(u, u, indexing="ij")  # vertex ix * grid + iy, as the flexcomp grid
  flat = np.stack([ux.ravel(), uy.ravel(), np.full(grid * grid, 0.03, np.float32)], -1)
  vertices = flat + gen.normal(0, 0.05, (sequences, 4, grid * grid, 3)).astype(np.float32)
  actions = gen.uniform(-1, 1, (sequences, 3, 6)).astype(np.float32)
  hands = gen.integers(1, 3, (sequences, 3)).astype(np.int32)
  return jax.device_put(dataset.Split(vertices, actions, hands))


def train_task() -> list[dict]:
  """Train steps/s (sampling from a device-resident split inside the jitted scan) and
  batch-sampling time alone; the paper-scale schedule's projected wall time."""
  import jax  # pylint: disable=g-import-not-at-top
  from emdjax.data import augment, voxel  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  from emdjax.train import trainer  # pylint: disable=g-import-not-at-top
  e = _experiment()
  rows = []
  for grid in map(int, _GRID.value):
    vc = dataclasses.replace(e.voxel, subdivide=voxel.subdivision_for(
        SimConfig(grid=grid).spacing, e.voxel))
    split = _synthetic_split(grid, 2000, _SEED.value)
    sample = jax.jit(augment.sample_batch, static_argnums=(2, 3))
    key = jax.random.key(_SEED.value)
    augment_configs = {s: data_config.AugmentConfig(batch_size=_BATCH.value,
                                                    candidate_search=s)
                       for s in _CANDIDATE_SEARCH.value}
    sample_ms = {}  # the sampler alone, once per candidate search
    for s, ac in augment_configs.items():
      _, times_s = _timed(lambda r, ac=ac: sample(jax.random.fold_in(key, r), split, vc, ac),
                          max(_REPEATS.value, 20))
      sample_ms[s] = 1e3 * float(np.median(times_s))
    for k, impl, seeds, cd, ahead, merge, search, flat, fold in itertools.product(
        map(int, _STEPS_PER_CALL.value), _CONV_IMPL.value, map(int, _SEEDS.value),
        _COMPUTE_DTYPE.value, map(int, _SAMPLE_AHEAD.value),
        [bool(int(m)) for m in _MERGE_PULLBACKS.value], _CANDIDATE_SEARCH.value,
        _flat_values(), _fold_values()):
      ac = augment_configs[search]
      mc = dataclasses.replace(e.model, conv_impl=impl, compute_dtype=cd)
      tc = dataclasses.replace(e.train, sample_ahead=ahead, merge_pullbacks=merge,
                               flat_params=flat, fold_biases=fold)
      flat = trainer.resolve_flat_params(tc)  # the row says what ran
      if _repeats_a_row(flat, fold):
        continue
      sample_fn = lambda d, kk, ac=ac: augment.sample_batch(kk, d, vc, ac)
      if seeds == 1:
        run = trainer.make_train_steps(mc, tc, sample_fn, k)
        state = [trainer.init_state(mc, tc)]

        def call(_, run=run, state=state):
          state[0], losses = run(state[0], split)
          return losses
      else:  # S seeds side by side (vmap), as emdjax.train.multi.train_seeds runs them
        from emdjax import parallel, rng  # pylint: disable=g-import-not-at-top
        from emdjax.train import multi  # pylint: disable=g-import-not-at-top
        mesh = parallel.make_mesh(jax.devices()[:1])
        run = multi.make_multi_train_steps(mc, tc, sample_fn, k, mesh)
        one = trainer.init_state(mc, tc)
        # Placed as train_seeds places them: inputs with the shardings the outputs
        # get, or the second call compiles again (measured: a 5x slower "step").
        stacked, keys = parallel.shard_leading(
            (jax.tree.map(lambda x: jax.numpy.stack([x] * seeds), one),
             jax.numpy.stack([rng.stream(i, "augment") for i in range(seeds)])), mesh)
        state = [stacked]
        data = jax.device_put(split, parallel.replicated(mesh))

        def call(_, run=run, state=state, keys=keys, data=data):
          state[0], losses = run(state[0], keys, data)
          return losses

      first, times = _timed(call, _REPEATS.value)
      per_step = float(np.median(times)) / k
      row = {"task": "train", "config": e.name, "grid": grid, "batch_size": ac.batch_size,
             "steps_per_call": k, "conv_impl": impl, "compute_dtype": cd, "seeds": seeds,
             "sample_ahead": ahead, "merge_pullbacks": merge,
             "flat_params": flat, "fold_biases": fold and flat,
             "candidate_search": search, "first_call_s": first,
             "steps_per_s": 1.0 / per_step, "seed_steps_per_s": seeds / per_step,
             "paper_schedule_min": _PAPER_STEPS * per_step / 60,
             "sample_batch_ms": sample_ms[search],
             "device": jax.devices()[0].device_kind, **_peak_memory()}
      rows.append(row)
      print(json.dumps(row), flush=True)
  return rows


def _per_call_ms(fn, args, k: int, repeats: int) -> float:
  """Median milliseconds of one ``fn(*args)`` (``k`` chained calls in one program,
  each input perturbed by the loop index so none is hoisted or shared)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top

  def loop(args):
    def body(i, acc):
      moved = jax.tree.map(lambda x: x + (1e-7 * i).astype(x.dtype) if jnp.issubdtype(
          x.dtype, jnp.floating) else x, args)
      out = fn(*moved)
      return acc + sum(jnp.sum(l.astype(jnp.float32)) for l in jax.tree.leaves(out))
    return jax.lax.fori_loop(0, k, body, jnp.float32(0))

  run = jax.jit(loop)
  _, times = _timed(lambda r: run(args), repeats)
  return 1e3 * float(np.median(times)) / k


def train_parts_task() -> list[dict]:
  """Where a C4 training step's time goes: each module's forward + backward (f32 and
  bf16), the sampler, the whole gradient computation, and whole steps per unroll; per
  conv_impl and compute_dtype."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from emdjax import rng  # pylint: disable=g-import-not-at-top
  from emdjax.data import augment, voxel  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.train import losses, trainer  # pylint: disable=g-import-not-at-top
  e = _experiment()
  grid = int(_GRID.value[0])
  vc = dataclasses.replace(e.voxel, subdivide=voxel.subdivision_for(
      SimConfig(grid=grid).spacing, e.voxel))
  ac = data_config.AugmentConfig(batch_size=_BATCH.value)
  split = _synthetic_split(grid, 2000, _SEED.value)
  key = jax.random.key(_SEED.value)
  batch = jax.jit(augment.sample_batch, static_argnums=(2, 3))(key, split, vc, ac)
  params = emd.init(rng.stream(_SEED.value, "init"), e.model)
  k, reps = _PARTS_K.value, max(_REPEATS.value, 3)
  device = jax.devices()[0].device_kind
  rows = []

  def add(part, ms, **extra):
    rows.append({"task": "train_parts", "part": part, "ms": ms, "batch_size": ac.batch_size,
                 "device": device, **extra})
    print(json.dumps(rows[-1]), flush=True)

  add("sample_batch", _per_call_ms(
      lambda kk: augment.sample_batch(jax.random.wrap_key_data(kk.astype(jnp.uint32)), split,
                                      vc, ac),
      (jax.random.key_data(key).astype(jnp.float32),), k, reps))
  vg = lambda f: jax.grad(lambda *a: jnp.sum(f(*a)), argnums=(0, 1))
  names = losses.loss_names(e.train)
  # Whole steps first (they decide the training settings), then the parts.
  for impl, cd, unroll, ahead in itertools.product(
      _CONV_IMPL.value, _COMPUTE_DTYPE.value, (1, 4), [int(a) for a in _SAMPLE_AHEAD.value]):
    mc = dataclasses.replace(e.model, conv_impl=impl, compute_dtype=cd)
    tc = dataclasses.replace(e.train, scan_unroll=unroll, sample_ahead=ahead)
    run = trainer.make_train_steps(mc, tc, lambda d, kk: augment.sample_batch(kk, d, vc, ac),
                                   200)
    state = [trainer.init_state(mc, tc)]

    def call(_, run=run, state=state):
      state[0], out = run(state[0], split)
      return out

    first, times = _timed(call, reps)
    add("train step (sampling + grads + update)", 1e3 * float(np.median(times)) / 200,
        scan_unroll=unroll, sample_ahead=ahead, conv_impl=impl, compute_dtype=cd,
        first_call_s=first)
  for impl, cd in itertools.product(_CONV_IMPL.value, _COMPUTE_DTYPE.value):
    mc = dataclasses.replace(e.model, conv_impl=impl, compute_dtype=cd)
    enc = lambda p, s, mc=mc: jax.vmap(emd.encode, (None, 0, None))(p, s, mc)
    man = lambda p, c, a, mc=mc: jax.vmap(emd.manipulate, (None, 0, 0, None))(p, c, a, mc)
    c = enc(params, batch.s_before)
    # dtype: of every array (parameters and inputs cast: all of it runs in bfloat16);
    # compute_dtype: the model's own path (float32 arrays, bfloat16 product operands).
    for dtype in (jnp.float32, jnp.bfloat16) if cd == "float32" else (jnp.float32,):
      cast = lambda t, dtype=dtype: jax.tree.map(lambda x: x.astype(dtype), t)
      p, sb, cc, act = cast(params), cast(batch.s_before), cast(c), cast(batch.action)
      tag = {"dtype": jnp.dtype(dtype).name, "compute_dtype": cd, "conv_impl": impl}
      add("encoder fwd", _per_call_ms(enc, (p, sb), k, reps), **tag)
      add("encoder fwd+bwd", _per_call_ms(vg(enc), (p, sb), k, reps), **tag)
      sb2 = jnp.concatenate([sb, sb])
      add("encoder fwd+bwd, 2x batch", _per_call_ms(vg(enc), (p, sb2), k, reps), **tag)
      if impl == _CONV_IMPL.value[0]:  # M has no convolution
        add("manipulator fwd+bwd", _per_call_ms(vg(man), (p, cc, act), k, reps), **tag)
      for mode in ("transpose", "resize"):
        mcm = dataclasses.replace(mc, upsample=mode)
        dm = lambda p, c, mcm=mcm: jax.vmap(emd.decode, (None, 0, None))(p, c, mcm)
        add(f"decoder fwd+bwd ({mode})", _per_call_ms(vg(dm), (p, cc), k, reps), **tag)
    add("loss_grads (all losses)", _per_call_ms(
        lambda p, b, mc=mc: losses.loss_grads(p, b, mc, names)[1], (params, batch), k, reps),
        conv_impl=impl, compute_dtype=cd)
  return rows


_PREPARE = flags.DEFINE_list("prepare", ["1"], "plan/kernels: 1 = the planner stacks M's "
                             "kernels once before its loop (emd.prepare, the default), "
                             "0 = in every iteration")


def _plan_combinations(model_config, base):
  """``(n, plan config, model, compute dtype, prepare)`` for every combination of the
  plan flags (lengths, budgets, check_every, gradient modes, dtypes, prepare)."""
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.plan import config as plan_config  # pylint: disable=g-import-not-at-top
  budgets = _PLAN_BUDGETS.value or [plan_config.budget_name(base)]
  checks = [int(c) for c in _CHECK_EVERY.value] or [base.check_every]
  for n, budget, check, grad_mode, cd, prep in itertools.product(
      map(int, _PLAN_LENGTHS.value), budgets, checks, _GRAD_MODE.value, _COMPUTE_DTYPE.value,
      [bool(int(p)) for p in _PREPARE.value]):
    pc = dataclasses.replace(plan_config.with_budget(base, budget), grad_mode=grad_mode,
                             check_every=check)
    model = emd.make_model(dataclasses.replace(model_config, compute_dtype=cd))
    yield n, pc, (model if prep else model._replace(prepare=None)), cd, prep


def plan_task() -> list[dict]:
  """Plan latency per length (one task) and plan_batch throughput, with FLOP counts."""
  import jax  # pylint: disable=g-import-not-at-top
  from emdjax import rng  # pylint: disable=g-import-not-at-top
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.plan import config as plan_config  # pylint: disable=g-import-not-at-top
  from emdjax.plan import planner  # pylint: disable=g-import-not-at-top
  if _WORKDIR.value:
    from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
    e, params, _ = runs.load_run(_WORKDIR.value)
  else:
    e = _experiment()
    params = emd.init(rng.stream(_SEED.value, "init"), e.model)
  pc = dataclasses.replace(e.plan, mode=_MODE.value or e.plan.mode,
                           patience=_PATIENCE.value or e.plan.patience)
  gen = np.random.default_rng(_SEED.value)
  shape = tuple(e.model.voxel_shape)
  vox = lambda *b: (gen.uniform(size=b + shape) > 0.93).astype(np.float32)
  key = rng.stream(_SEED.value, "plan")
  rows = []
  base = pc
  # One task (and one batch of tasks per size) for every combination, so that the
  # iteration counts and early stops of different budgets and flags compare.
  start, goal = jax.device_put(vox()), jax.device_put(vox())
  batches = {b: (jax.device_put(vox(b)), jax.device_put(vox(b)))
             for b in map(int, _PLAN_BATCH.value)}
  for n, pc, model, cd, prep in _plan_combinations(e.model, base):
    grad_mode, check = pc.grad_mode, pc.check_every
    flops = planner.plan_flops(e.model, n, pc)
    first, times = _timed(lambda r: planner.plan(model, params, start, goal, n,
                                                 jax.random.fold_in(key, r), pc).plan,
                          max(_REPEATS.value, 20))
    iters = int(planner.plan(model, params, start, goal, n, key, pc).iterations)
    lat = float(np.median(times))
    rows.append({"task": "plan", "config": e.name, "mode": pc.mode, "grad_mode": grad_mode,
                 "budget": plan_config.budget_name(pc), "check_every": check,
                 "compute_dtype": cd, "prepare": prep, "n": n, "tasks": 1,
                 "first_call_s": first, "latency_ms": 1e3 * lat,
                 "latency_std_ms": 1e3 * float(np.std(times)), "iterations": iters,
                 "gflop_per_plan_max": flops.max_total / 1e9,
                 "achieved_tflops": flops.max_total / lat / 1e12 * iters / pc.max_iterations,
                 "device": jax.devices()[0].device_kind})
    print(json.dumps(rows[-1]), flush=True)
    for b, (starts, goals) in batches.items():
      first, times = _timed(lambda r: planner.plan_batch(
          model, params, starts, goals, n, jax.random.split(jax.random.fold_in(key, r), b),
          pc).plan, _REPEATS.value)
      wall = float(np.median(times))
      rows.append({"task": "plan_batch", "config": e.name, "mode": pc.mode,
                   "grad_mode": grad_mode, "budget": plan_config.budget_name(pc),
                   "check_every": check, "compute_dtype": cd, "prepare": prep, "n": n,
                   "tasks": b, "first_call_s": first, "plans_per_s": b / wall,
                   "gflop_per_plan_max": flops.max_total / 1e9,
                   "achieved_tflops": b * flops.max_total / wall / 1e12,
                   "device": jax.devices()[0].device_kind})
      print(json.dumps(rows[-1]), flush=True)
  return rows


_TARGET = flags.DEFINE_enum("target", "local", ["local", "h100"], "kernels: compile for "
                            "this machine's backend, or deviceless for an H100 (needs "
                            "scripts/setup_aot_env.sh's environment)")


def _top(counter: dict, k: int = 8) -> dict:
  return dict(sorted(counter.items(), key=lambda kv: -kv[1])[:k])


def kernels_task() -> list[dict]:
  """Kernel launches per training step and per planner iteration, read from the
  compiled programs (``emdjax.hlo``); no timing, so no device is needed with
  ``--target=h100``. Loops of unknown trip count (the sampler's candidate search,
  the planner's early-stopping search) count one iteration."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from emdjax import hlo, rng  # pylint: disable=g-import-not-at-top
  from emdjax.data import augment, dataset, voxel  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  from emdjax.plan import config as plan_config  # pylint: disable=g-import-not-at-top
  from emdjax.plan import planner  # pylint: disable=g-import-not-at-top
  from emdjax.train import trainer  # pylint: disable=g-import-not-at-top
  try:
    sharding = hlo.deviceless_gpu_sharding() if _TARGET.value == "h100" else None
  except RuntimeError as err:  # no CUDA plugin here: a usage error that says so
    raise ValueError(str(err)) from err
  device = "H100 (deviceless compile)" if sharding else jax.devices()[0].device_kind
  e = _experiment()
  rows = []

  def row(program, counts, per, unit, **fields):
    loop = counts.largest_loop()
    r = {"task": "kernels", "program": program, "config": e.name, **fields,
         f"launches_per_{unit}": per, "launches_outside_loops": counts.launches,
         "top_scopes": _top(loop.body.by_scope if loop else counts.by_scope),
         "by_opcode": (loop.body.by_opcode if loop else counts.by_opcode),
         "target": _TARGET.value, "device": device}
    rows.append(r)
    print(json.dumps(r), flush=True)

  for grid in map(int, _GRID.value):
    vc = dataclasses.replace(e.voxel, subdivide=voxel.subdivision_for(
        SimConfig(grid=grid).spacing, e.voxel))
    split = hlo.specs(dataset.Split(
        jax.ShapeDtypeStruct((2000, 4, grid * grid, 3), jnp.float32),
        jax.ShapeDtypeStruct((2000, 3, 6), jnp.float32),
        jax.ShapeDtypeStruct((2000, 3), jnp.int32)), sharding)
    for k, impl, cd, ahead, merge, search, flat, fold in itertools.product(
        map(int, _STEPS_PER_CALL.value), _CONV_IMPL.value, _COMPUTE_DTYPE.value,
        map(int, _SAMPLE_AHEAD.value), [bool(int(m)) for m in _MERGE_PULLBACKS.value],
        _CANDIDATE_SEARCH.value, _flat_values(), _fold_values()):
      if search == "auto":  # as the target's backend resolves it, not this machine's
        search = data_config.AUTO_CANDIDATE_SEARCH.get(
            "cuda" if sharding else jax.default_backend(), "all")
      if flat == "auto":  # likewise
        flat = trainer.AUTO_FLAT_PARAMS.get("gpu" if sharding else jax.default_backend(), True)
      if _repeats_a_row(flat, fold):
        continue
      ac = data_config.AugmentConfig(batch_size=_BATCH.value, candidate_search=search)
      mc = dataclasses.replace(e.model, conv_impl=impl, compute_dtype=cd)
      tc = dataclasses.replace(e.train, sample_ahead=ahead, merge_pullbacks=merge,
                               flat_params=flat, fold_biases=fold)
      sample_fn = lambda d, kk, ac=ac: augment.sample_batch(kk, d, vc, ac)
      run = trainer.make_train_steps(mc, tc, sample_fn, k)
      state = hlo.specs(jax.eval_shape(lambda mc=mc, tc=tc: trainer.init_state(mc, tc)),
                        sharding)
      counts = hlo.count(run.lower(state, split).compile().as_text())
      row("train_steps", counts, counts.total() / k, "step", grid=grid, steps_per_call=k,
          conv_impl=impl, compute_dtype=cd, sample_ahead=ahead, merge_pullbacks=merge,
          flat_params=flat, fold_biases=fold and flat, candidate_search=search,
          batch_size=ac.batch_size)
  params = hlo.specs(jax.eval_shape(lambda: emd.init(rng.stream(0, "init"), e.model)),
                     sharding)
  voxels = hlo.specs(jax.ShapeDtypeStruct(tuple(e.model.voxel_shape), jnp.float32),
                     sharding)
  key = hlo.specs(jax.eval_shape(lambda: jax.random.key(0)), sharding)
  base = dataclasses.replace(e.plan, mode=_MODE.value or e.plan.mode)
  for n, pc, model, cd, prep in _plan_combinations(e.model, base):
    check = pc.check_every
    fn = jax.jit(lambda p, s, g, kk, n=n, pc=pc, model=model:
                 planner.plan(model, p, s, g, n, kk, pc).plan)
    counts = hlo.count(fn.lower(params, voxels, voxels, key).compile().as_text())
    loop = counts.largest_loop()
    # One while iteration runs check_every search iterations (unrolled).
    row("plan", counts, loop.per_iteration() / check, "iteration", n=n,
        mode=pc.mode, budget=plan_config.budget_name(pc), check_every=check,
        grad_mode=pc.grad_mode, compute_dtype=cd, prepare=prep)
  return rows


def _table(rows: list[dict]) -> str:
  cols = []  # every row's scalar columns, in order of first appearance (tasks mix)
  for r in rows:
    cols += [c for c in r if c not in cols and not isinstance(r[c], dict)]
  lines = [" | ".join(cols), " | ".join("---" for _ in cols)]
  for r in rows:
    lines.append(" | ".join(f"{r.get(c):.4g}" if isinstance(r.get(c), float) else str(r.get(c))
                            for c in cols))
  return "\n".join(lines)


TASKS = {"sim": sim_task, "train": train_task, "train_parts": train_parts_task,
         "plan": plan_task, "kernels": kernels_task}



def _checks():
  if _TASK.value not in TASKS:
    _cli.refuse(f"--task must be one of {sorted(TASKS)}, got {_TASK.value!r}")
  if _OUT.value:
    _cli.new_outputs([_OUT.value], _OVERWRITE.value)
  if _TASK.value != "sim":
    _experiment()  # a bad size fails here
  if _TASK.value == "plan" and _WORKDIR.value:
    _cli.trained_run(_WORKDIR.value)
  if _TASK.value == "sim" and _START_DATA.value:
    _cli.dataset(_START_DATA.value, complete=False)


def main(argv):
  del argv
  try:
    rows = TASKS[_TASK.value]()
  except (ValueError, FileNotFoundError) as err:  # named by the error
    raise app.UsageError(str(err)) from err
  print(_table(rows))
  if _OUT.value:
    tables.write_json(_OUT.value, {"task": _TASK.value, "command": " ".join(sys.argv),
                                   "rows": rows}, overwrite=_OVERWRITE.value)


if __name__ == "__main__":
  _cli.run(main, _checks)
