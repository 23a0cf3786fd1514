"""emdjax.data: stored vertex states -> voxel batches, augmentation, planning tasks.

``voxel`` (voxelize, occlude, observe), ``augment`` (rotation, mirroring, grasp swap,
failure-to-grasp, the batch sampler), ``tasks`` (planning subsequences), ``config``.
The loader lives in ``emdjax.data.dataset`` (import it by name).
"""

from emdjax.data import augment, config, tasks, voxel

__all__ = ["augment", "config", "tasks", "voxel"]
