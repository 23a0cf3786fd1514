"""Loading trained runs back as (experiment, params) for evaluation."""

from __future__ import annotations

from typing import Any

from emdjax import configs
from emdjax.train import checkpoint
from emdjax.train import config as train_config


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
  return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def experiment_from_dict(d: dict[str, Any]) -> configs.Experiment:
  """The ``Experiment`` recorded in a checkpoint's metadata (``dataclasses.asdict``);
  the train section's speed-only fields (``emdjax.train.config.SPEED_ONLY_STORED_FIELDS``)
  are dropped."""
  try:
    return configs.Experiment(
        name=d["name"], description=d["description"],
        model=configs.ModelConfig(**_tuples(d["model"])),
        train=configs.TrainConfig(**_tuples(train_config.train_config_dict(d["train"]))),
        voxel=configs.VoxelConfig(**_tuples(d["voxel"])),
        plan=configs.PlanConfig(**_tuples(d["plan"])))
  except (KeyError, TypeError) as e:
    raise ValueError(f"checkpoint metadata does not describe an experiment: {e}") from e


def load_run(workdir: str, which: str = "best") -> tuple[configs.Experiment, Any, dict]:
  """``(experiment, params, metadata)`` of the training run in ``workdir``."""
  params, metadata = checkpoint.load_params(workdir, which)
  return experiment_from_dict(metadata["config"]), params, metadata
