"""What the C4 training step asks of the device: the dot ops and top-level fusions of
one compiled step (batch 16); for PerfConfig.candidate_search
"loop" and "all", the while ops of the lowered sampler and its median time (21 x 21
cloth, C4 voxels, synthetic split).

  python scripts/probes/train_step_launches.py
"""
import collections
import dataclasses
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from emdjax import configs  # pylint: disable=wrong-import-position
from emdjax import perf as perf_lib  # pylint: disable=wrong-import-position
from emdjax.bench import common  # pylint: disable=wrong-import-position
from emdjax.data import augment, voxel  # pylint: disable=wrong-import-position
from emdjax.data import config as data_config  # pylint: disable=wrong-import-position
from emdjax.sim.config import SimConfig  # pylint: disable=wrong-import-position
from emdjax.train import trainer  # pylint: disable=wrong-import-position


def step_ops() -> dict:
  e = configs.experiment("C4")
  mc = e.model
  tc = e.train
  s = jnp.zeros((16,) + mc.voxel_shape)
  batch = augment.Batch(s, jnp.zeros((16, 6)), s)
  text = trainer.make_train_step(mc, tc).lower(trainer.init_state(mc, tc), batch).compile(
      ).as_text()
  entry = collections.Counter(re.findall(r"= \S+ (\w[\w-]*)\(", text[text.index("ENTRY"):]))
  return {"dots": len(re.findall(r" dot\(", text)), "top_level_fusions": entry["fusion"]}


def sampler(search: str, calls: int = 30) -> dict:
  e = configs.experiment("C4")
  vc = dataclasses.replace(e.voxel, subdivide=voxel.subdivision_for(
      SimConfig(grid=21).spacing, e.voxel))
  ac = data_config.AugmentConfig()
  perf = perf_lib.resolve(candidate_search=search)
  split = common.synthetic_split(21, 2000, 0)
  f = jax.jit(augment.sample_batch, static_argnums=(2, 3), static_argnames="perf")
  whiles = f.lower(jax.random.key(0), split, vc, ac, perf=perf).as_text().count(
      "stablehlo.while")
  jax.block_until_ready(f(jax.random.key(0), split, vc, ac, perf=perf))
  times = []
  for r in range(calls):
    t = time.perf_counter()
    jax.block_until_ready(f(jax.random.key(r), split, vc, ac, perf=perf))
    times.append(time.perf_counter() - t)
  return {"candidate_search": search, "while_ops": whiles,
          "median_ms": round(1e3 * float(np.median(times)), 2)}


if __name__ == "__main__":
  print("device:", jax.devices()[0].device_kind)
  print(step_ops())
  for s in ("loop", "all"):
    print(sampler(s))
