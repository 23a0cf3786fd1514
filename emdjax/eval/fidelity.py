"""How much a change of the simulator's settings changes a dataset's outcomes.

Issue 3's cheapest speed lever is the solver budget (CG and line-search iterations);
whether a smaller budget still folds like the dataset's cloth is measured here: each
stored transition ``(s_i, m_i) -> s_i+1`` of a dataset is simulated again from the
stored ``s_i`` under another ``SimConfig`` and compared with the stored ``s_i+1``.
Every transition starts from the stored state, so errors do not compound along a
sequence.

Rerun with the dataset's own settings, a transition does not give its stored outcome
back: the dataset stores states and actions in float32, and the cloth is chaotic
(self-contact, friction), so the ~1e-8 m rounding grows into centimetres (measured on
the 21 x 21 cloth with C MuJoCo: start states perturbed by 1e-8 m moved outcomes by
1-5 cm RMS, as much as the rerun differs from the stored outcome). The error of the
dataset's own settings is therefore the floor that other settings are judged
against, not zero.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import numpy as np

from emdjax.data import config as data_config
from emdjax.data import dataset
from emdjax.data import voxel
from emdjax.eval import metrics
from emdjax.eval import planning
from emdjax.sim import backends
from emdjax.sim.config import SimConfig


class Transitions(NamedTuple):
  """Stored transitions of a dataset split, in the network's frames."""

  before: np.ndarray  # [N, V, 3]
  actions: np.ndarray  # [N, 6]
  after: np.ndarray  # [N, V, 3], the stored outcome
  sequences: int  # sequences they came from


def transitions(data_dir: str, split: str, num: int) -> Transitions:
  """The first ``num`` transitions (all steps of the first sequences) of ``split``.

  Raises:
    ValueError: if ``num < 1`` or the split holds fewer transitions.
  """
  s = dataset.load(data_dir, split)
  num_seq, length = s.actions.shape[:2]
  if num < 1 or num > num_seq * length:
    raise ValueError(f"num must be in [1, {num_seq * length}] (the {split!r} split has "
                     f"{num_seq} sequences of {length} steps), got {num}")
  seqs = -(-num // length)
  v = np.asarray(s.vertices[:seqs], np.float64)
  a = np.asarray(s.actions[:seqs], np.float64)
  return Transitions(v[:, :-1].reshape(-1, *v.shape[2:])[:num], a.reshape(-1, 6)[:num],
                     v[:, 1:].reshape(-1, *v.shape[2:])[:num], seqs)


def voxel_config_for(sim_config: SimConfig) -> data_config.VoxelConfig:
  """The training voxel viewport with the subdivision the dataset's grid needs."""
  vc = data_config.VoxelConfig()
  return dataclasses.replace(vc, subdivide=voxel.subdivision_for(sim_config.spacing, vc))


def compare(simulator: backends.Simulator, data: Transitions,
            voxel_config: data_config.VoxelConfig, batch_size: int | None = None) -> dict:
  """Simulates ``data``'s transitions again and scores them against the stored outcomes.

  Args:
    simulator: the simulator under test (``backends.make_simulator``).
    data: ``transitions(...)``.
    voxel_config: the viewport the network sees (``voxel_config_for``).
    batch_size: worlds per simulator call (default: all at once).

  Returns:
    A dict: ``binary_error`` (mean, median, max over transitions of the voxel
    difference, the paper's binary error), ``vertex_rms_m`` (mean over transitions of
    the RMS vertex distance), ``diverged`` (count of worlds the simulator flagged),
    ``world_steps``, ``wall_s`` and ``world_steps_per_s`` (simulation only).
  """
  n = len(data.actions)
  b = batch_size or n
  outs, diverged, steps, wall = [], 0, 0, 0.0
  for i in range(0, n, b):
    x, a = data.before[i:i + b], data.actions[i:i + b]
    t = time.perf_counter()
    r = simulator.simulate(x, a)
    wall += time.perf_counter() - t
    outs.append(backends.shift_to_next_frame(r.vertices, a, r.grasped))
    diverged += int(np.sum(r.diverged))
    steps += int(np.sum(r.world_steps))
  out = np.concatenate(outs)
  got = planning.observe_batch(out.astype(np.float32), voxel_config)
  want = planning.observe_batch(data.after.astype(np.float32), voxel_config)
  err = np.asarray(jax.vmap(metrics.binary_error)(got, want), np.float64)
  rms = np.sqrt(np.mean(np.sum((out - data.after) ** 2, axis=-1), axis=-1))
  return {"transitions": n,
          "binary_error": {"mean": float(err.mean()), "median": float(np.median(err)),
                           "max": float(err.max())},
          "vertex_rms_m": float(np.nanmean(rms)), "diverged": diverged,
          "world_steps": steps, "wall_s": wall,
          "world_steps_per_s": steps / max(wall, 1e-9)}
