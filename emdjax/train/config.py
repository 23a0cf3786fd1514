"""Configuration of training (paper, Training)."""

from __future__ import annotations

import dataclasses

from emdjax import _validate as v


# Fields a stored configuration (checkpoint metadata, a shipped model's meta.json)
# may name that its config class lacks, per section of the stored experiment: speed
# switches (float rounding at most), set by ``emdjax.perf.PerfConfig`` or decided by
# measurement (BUILD_NOTES.md, "Speed switches"). Dropped on read, whatever their value
# (``drop_speed_only``).
SPEED_ONLY_STORED_FIELDS = {
    "model": ("conv_impl",),
    "train": ("merge_pullbacks", "scan_unroll", "steps_per_call", "eval_batch_size",
              "sample_ahead", "flat_params", "fold_biases"),
    "augment": ("candidate_search",),
    "plan": ("check_every", "grad_mode"),
}


def drop_speed_only(section: str, stored: dict) -> dict:
  """A stored ``section`` ("model", "train", "augment", "plan", or any other: kept
  whole) without its ``SPEED_ONLY_STORED_FIELDS``: the keyword arguments of its
  config class."""
  dropped = SPEED_ONLY_STORED_FIELDS.get(section, ())
  return {k: x for k, x in stored.items() if k not in dropped}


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

  def __post_init__(self):
    v.one_of(self, "losses", ("s+c", "s", "s+r"))
    v.one_of(self, "optimizer", ("manhattan", "sgd"))
    v.positive(self, "learning_rate")
    v.in_range(self, "lr_decay", 1e-6, 1.0)
    for f in ("num_steps", "eval_every", "patience", "log_every", "checkpoint_every"):
      v.integer_at_least(self, f, 1)
    v.integer_at_least(self, "seed", 0)
