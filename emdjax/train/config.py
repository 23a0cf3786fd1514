"""Configuration of training (paper, Training)."""

from __future__ import annotations

import dataclasses

from emdjax import _validate as v


AUTO_FLAT_PARAMS = {"cpu": False}  # TrainConfig.flat_params "auto" per jax backend; else True

# Train fields a stored configuration (checkpoint metadata, a shipped model's
# meta.json) may name that TrainConfig lacks: speed-only (float rounding at most);
# the step merges M's two pullbacks and scans with unroll 1 (BUILD_NOTES.md,
# "Speed switches"). Dropped on read, whatever their value (train_config_dict).
SPEED_ONLY_STORED_FIELDS = ("merge_pullbacks", "scan_unroll")


def train_config_dict(stored: dict) -> dict:
  """A stored train configuration's dict without ``SPEED_ONLY_STORED_FIELDS``: the
  keyword arguments of ``TrainConfig``."""
  return {k: x for k, x in stored.items() if k not in SPEED_ONLY_STORED_FIELDS}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Losses, update rule and schedule. Defaults: the paper's C4 at paper scale."""

  losses: str = "s+c"  # "s+c" (C4), "s" (C5), "s+r" (C6)
  optimizer: str = "manhattan"  # or "sgd" (C7)
  learning_rate: float = 5e-5  # 5e-3 for C7
  num_steps: int = 1_250_000
  eval_every: int = 10_000
  patience: int = 5  # evaluations without improvement before the lr is halved
  lr_decay: float = 0.5
  log_every: int = 1_000
  checkpoint_every: int = 10_000
  seed: int = 0
  # Execution only (no effect on the numbers): training steps per jitted call (a
  # lax.scan with the batch sampling inside) and validation examples per chunk.
  steps_per_call: int = 100
  eval_batch_size: int = 64
  # Batches of this many steps are sampled by one vmapped sampler call before those
  # steps run (0: each step samples its own inside the scan). Same keys, so the same
  # batches; costs this many batches of device memory.
  sample_ahead: int = 0
  # The steps of one call carry the parameters as one flat vector (unflattened into
  # the parameter tree for each step's forward pass, updated as one vector): the
  # same numbers (bit for bit for the Manhattan rules on the CPU; C7's SGD may round
  # its last bit otherwise); compiled for an H100, ~69 fewer kernel launches per C4
  # step than updating 51 parameter arrays one by one (M's transitions stacked and
  # padded as its GEMMs read them, [out, in]: trainer.flatten_params), but 7 % slower
  # on the 2-core CPU (extra copies; BUILD_NOTES.md, "Speed switches"). True, False, or
  # "auto" (False on the CPU, True elsewhere; AUTO_FLAT_PARAMS).
  flat_params: bool | str = "auto"
  # With flat_params: M's biases carried as one more row of its stacked kernels, met
  # by a 1 in the stacked input (emd.stack_transitions(fold_bias=True)), so each
  # bias is added inside its GEMM and its gradient comes out of the weight-gradient
  # GEMM instead of a reduction of its own (192.6 -> 183.7 launches per C4 step in
  # the deviceless H100 compile, BUILD_NOTES.md "Kernel launches"). The same function,
  # summed in another order: float rounding differs from the tree's (False: bit for
  # bit the tree's numbers; a resume with the other value is not bit-identical). With
  # compute_dtype "bfloat16" the folded biases are GEMM operands, so they are also
  # rounded to bfloat16 in the forward pass (unfolded, the bias is added in float32);
  # the stored parameters stay float32. No effect without flat_params (so none on
  # the CPU by default).
  fold_biases: bool = True

  def __post_init__(self):
    v.one_of(self, "losses", ("s+c", "s", "s+r"))
    v.one_of(self, "optimizer", ("manhattan", "sgd"))
    v.positive(self, "learning_rate")
    v.in_range(self, "lr_decay", 1e-6, 1.0)
    for f in ("num_steps", "eval_every", "patience", "log_every", "checkpoint_every",
              "steps_per_call", "eval_batch_size"):
      v.integer_at_least(self, f, 1)
    v.integer_at_least(self, "seed", 0)
    v.integer_at_least(self, "sample_ahead", 0)
    v.one_of(self, "flat_params", (True, False, "auto"))
    v.one_of(self, "fold_biases", (True, False))
