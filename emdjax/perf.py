"""Speed switches: how the training steps, the sampler and the planner run, not what
they compute.

``PerfConfig`` holds every switch; ``resolve(platform)`` gives the measured choice for a
JAX platform (BUILD_NOTES.md, "Speed switches"). The functions that read a switch take
``perf: PerfConfig | None = None`` (None: ``resolve()``, the default platform's
choice). No switch changes the function computed: the same batches, losses and plans,
up to float rounding where a field says so. None is stored with a run's
configuration, so a run may resume with other values (bit-identical only within one
value, as across platforms).
"""

from __future__ import annotations

import dataclasses

import jax

from emdjax import _validate as v

CANDIDATE_SEARCHES = ("loop", "all")
GRAD_MODES = ("reverse", "forward")


@dataclasses.dataclass(frozen=True)
class PerfConfig:
  """The speed switches (module docstring); build it with ``resolve``.

  Fields:
    flat_params: the steps of one training call carry the parameters as one flat
      vector (unflattened into the parameter tree for each step's forward pass,
      updated as one vector), M's transitions stacked and padded as its GEMMs read
      them, ``[out, in]``, beside it (``trainer.flatten_params``). The same numbers
      (bit for bit for the Manhattan rules on the CPU; C7's SGD may round its last
      bit otherwise); compiled for an H100, ~69 fewer kernel launches per C4 step than
      updating 51 parameter arrays one by one, but 7 % slower on the 2-core CPU (extra
      copies).
    fold_biases: with ``flat_params``, M's biases carried as one more row of its
      stacked kernels, met by a 1 in the stacked input
      (``emd.stack_transitions(fold_bias=True)``), so each bias is added inside its
      GEMM and its gradient comes out of the weight-gradient GEMM instead of a
      reduction of its own (192.6 -> 183.7 launches per C4 step, deviceless H100
      compile). The same function summed in another order: float rounding differs
      from the tree's (False: bit for bit the tree's numbers). With compute_dtype
      "bfloat16" the folded biases are GEMM operands, so they are also rounded to
      bfloat16 in the forward pass (unfolded, the bias is added in float32); the
      stored parameters stay float32. No effect without ``flat_params``.
    steps_per_call: training steps per jitted call (a ``lax.scan`` with the batch
      sampling inside).
    eval_batch_size: validation examples per chunk.
    sample_ahead: batches of this many steps are sampled by one vmapped sampler call
      before those steps run (0: each step samples its own inside the scan). Same
      keys, so the same batches; costs this many batches of device memory.
    candidate_search: how the sampler tests the failure-point candidates (the same
      point either way): "loop" one at a time in a ``lax.while_loop`` (about 2 tests
      on average; the cheapest on a CPU), "all" at once (no data-dependent loop,
      which on a GPU costs a device-to-host sync per iteration).
    check_every: planner iterations per while-loop trip (the stop test runs once per
      trip). Results do not depend on it; on a GPU larger values save the per-trip
      device-to-host round trip.
    grad_mode: how the planner's action gradient is computed: "reverse" (one
      backward pass through E M^n [D]) or "forward" (forward mode: the 6 n action
      tangents ride along the forward pass as extra GEMM rows, so no backward pass;
      the same gradient up to rounding). Both give the same plans; forward does ~3n
      times the FLOPs of reverse in half the kernels, a trade for a launch-bound GPU.
  """

  flat_params: bool = False
  fold_biases: bool = True
  steps_per_call: int = 100
  eval_batch_size: int = 64
  sample_ahead: int = 0
  candidate_search: str = "loop"
  check_every: int = 1
  grad_mode: str = "reverse"

  def __post_init__(self):
    v.one_of(self, "flat_params", (True, False))
    v.one_of(self, "fold_biases", (True, False))
    for f in ("steps_per_call", "eval_batch_size", "check_every"):
      v.integer_at_least(self, f, 1)
    v.integer_at_least(self, "sample_ahead", 0)
    v.one_of(self, "candidate_search", CANDIDATE_SEARCHES)
    v.one_of(self, "grad_mode", GRAD_MODES)


# The measured choice per JAX platform (BUILD_NOTES.md, "Speed switches"): the CPU
# keeps the parameter tree and the candidate loop; every other platform is a GPU-like
# launch-bound one. Fields not named take PerfConfig's defaults.
_PLATFORMS = {"cpu": dict(flat_params=False, candidate_search="loop")}
_ELSEWHERE = dict(flat_params=True, candidate_search="all")
FIELDS = tuple(f.name for f in dataclasses.fields(PerfConfig))


def resolve(platform: str | None = None, **overrides) -> PerfConfig:
  """The ``PerfConfig`` for JAX ``platform`` (None: ``jax.default_backend()``) with
  ``overrides`` (field values) applied.

  Raises:
    ValueError: an override names no ``PerfConfig`` field, or a value is invalid.
  """
  unknown = sorted(set(overrides) - set(FIELDS))
  if unknown:
    raise ValueError(f"perf.resolve: unknown PerfConfig fields {unknown}; known: {FIELDS}")
  platform = jax.default_backend() if platform is None else platform
  return PerfConfig(**{**_PLATFORMS.get(platform, _ELSEWHERE), **overrides})


def or_resolve(perf: PerfConfig | None) -> PerfConfig:
  """``perf``, or ``resolve()`` where it is None."""
  if perf is None:
    return resolve()
  if not isinstance(perf, PerfConfig):
    raise ValueError(f"perf must be a PerfConfig or None, got {type(perf).__name__}")
  return perf
