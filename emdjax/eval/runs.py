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
  each section's speed-only fields (``emdjax.train.config.SPEED_ONLY_STORED_FIELDS``)
  are dropped."""
  def section(name: str, cls):
    return cls(**_tuples(train_config.drop_speed_only(name, d[name])))

  try:
    return configs.Experiment(
        name=d["name"], description=d["description"],
        model=section("model", configs.ModelConfig),
        train=section("train", configs.TrainConfig),
        voxel=section("voxel", configs.VoxelConfig),
        plan=section("plan", configs.PlanConfig))
  except (KeyError, TypeError) as e:
    raise ValueError(f"checkpoint metadata does not describe an experiment: {e}") from e


def load_run(workdir: str, which: str = "best") -> tuple[configs.Experiment, Any, dict]:
  """``(experiment, params, metadata)`` of the training run in ``workdir``."""
  params, metadata = checkpoint.load_params(workdir, which)
  return experiment_from_dict(metadata["config"]), params, metadata
