"""Configuration of voxelization, augmentation and batch sampling."""

from __future__ import annotations

import dataclasses

from emdjax import _validate as v


@dataclasses.dataclass(frozen=True)
class VoxelConfig:
  """The paper's 32 x 32 x 16 voxel viewport (2 x 2 m in x, y; 0.25 m in z)."""

  shape: tuple[int, int, int] = (32, 32, 16)
  half_extent: float = 1.0  # x, y in [-1, 1) after periodic wrap
  height: float = 0.25  # z in [0, 0.25); the paper's "z times 4"
  occlusion: bool = False  # single top-down view (paper, Self-Occlusion)
  # Extra points per grid-cell edge sampled on the mesh (bilinear in each grid quad)
  # so that a coarse simulation grid still gives a closed surface; 0 disables. The
  # default suits the default 21 x 21 grid of a 1.4 m cloth (0.07 m -> 0.0117 m,
  # below the 0.0156 m voxel height); ``voxel.subdivision_for`` gives it for other
  # grids, and ``trainer.train_on_dataset`` sets it from the dataset's grid.
  subdivide: int = 5

  def __post_init__(self):
    if (not isinstance(self.shape, tuple) or len(self.shape) != 3 or
        not all(isinstance(s, int) and s >= 1 for s in self.shape)):
      raise ValueError(f"VoxelConfig.shape must be a tuple of 3 positive ints, got {self.shape!r}")
    v.positive(self, "half_extent", "height")
    v.integer_at_least(self, "subdivide", 0)


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
  """Training-batch composition and augmentation (paper, Data Augmentation, Training)."""

  batch_size: int = 16
  failures_per_batch: int = 2
  step_probs: tuple[float, ...] = (1 / 7, 2 / 7, 4 / 7)
  rotate: bool = True
  mirror: bool = True
  swap: bool = True
  failures: bool = True
  # A failure-to-grasp point has no mesh point within this xy distance (periodic in
  # the viewport), metres; twice the simulator's pick radius (SimConfig.pick_radius).
  off_cloth_radius: float = 0.05
  # Uniform candidates drawn per failure grasp point; the first one off the cloth is
  # taken (the cloth covers at most ~60% of the viewport, so 32 all on the cloth has
  # probability < 1e-7; then the candidate farthest from the cloth is taken).
  num_candidates: int = 32

  def __post_init__(self):
    v.integer_at_least(self, "batch_size", 1)
    v.integer_at_least(self, "failures_per_batch", 0)
    v.positive(self, "off_cloth_radius")
    v.integer_at_least(self, "num_candidates", 1)
    v.not_above(self, "failures_per_batch", "batch_size")
    if (not isinstance(self.step_probs, tuple) or not self.step_probs or
        any(p < 0 for p in self.step_probs) or abs(sum(self.step_probs) - 1) > 1e-6):
      raise ValueError(f"AugmentConfig.step_probs must be a non-empty tuple of "
                       f"non-negative numbers summing to 1, got {self.step_probs!r}")
