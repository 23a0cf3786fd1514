"""All configuration dataclasses in one place, and the paper's named configurations.

``experiment("C4")`` gives the model, training and voxel configs of one row of the
paper's Table 3 (C0-C7), and ``"C4-occ"`` the self-occlusion variant of Table 6.
``"C4-small"`` goes beyond the paper: C4 at reduced width (about a fifth of its
parameters, 7.6 MB in bfloat16), the size of the pretrained model shipped in the repo.
"""

from __future__ import annotations

import dataclasses

from emdjax.data.config import AugmentConfig, VoxelConfig
from emdjax.model.config import ModelConfig
from emdjax.plan.config import PlanConfig
from emdjax.sim.config import GenerateConfig, SimConfig
from emdjax.train.config import TrainConfig

__all__ = [
    "AugmentConfig", "Experiment", "GenerateConfig", "ModelConfig", "PlanConfig",
    "SimConfig", "TrainConfig", "VoxelConfig", "EXPERIMENTS", "experiment",
]


@dataclasses.dataclass(frozen=True)
class Experiment:
  """One named configuration of the paper's ablation."""

  name: str
  description: str
  model: ModelConfig
  train: TrainConfig
  voxel: VoxelConfig
  plan: PlanConfig  # the planner the paper used for it (latent; voxel for the * rows)


# C4-small's encoder maps: half of C4's, latent 224 instead of 512 (3,776,609 parameters).
SMALL_FEATURES = (16, 16, 32, 64, 128, 224)

_M = ModelConfig()
_T = TrainConfig()
_V = VoxelConfig()
_P = PlanConfig()
_R = dataclasses.replace

EXPERIMENTS: dict[str, Experiment] = {
    e.name: e for e in [
        Experiment("C0", "single input", _R(_M, action_every_layer=False), _T, _V, _P),
        Experiment("C1", "no residual connectivity", _R(_M, residual=False), _T, _V, _P),
        Experiment("C2", "shallow M", _R(_M, m_layers=5), _T, _V, _P),
        Experiment("C3", "continuous", _R(_M, discretize=False), _T, _V, _P),
        Experiment("C4", "default", _M, _T, _V, _P),
        Experiment("C5", "loss_s only", _M, _R(_T, losses="s"), _V, _R(_P, mode="voxel")),
        Experiment("C6", "loss_s & loss_r", _M, _R(_T, losses="s+r"), _V, _R(_P, mode="voxel")),
        Experiment("C7", "SGD", _M, _R(_T, optimizer="sgd", learning_rate=5e-3), _V, _P),
        Experiment("C4-occ", "default, self-occlusion", _M, _T, _R(_V, occlusion=True), _P),
        Experiment("C4-small", "default at reduced width (beyond the paper)",
                   _R(_M, features=SMALL_FEATURES), _T, _V, _P),
    ]
}


def experiment(name: str) -> Experiment:
  """The named paper configuration; raises ValueError naming the known ones."""
  if name not in EXPERIMENTS:
    raise ValueError(f"unknown configuration {name!r}; known: {', '.join(EXPERIMENTS)}")
  return EXPERIMENTS[name]
