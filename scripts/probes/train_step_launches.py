"""What the C4 training step asks of the device, per lever of the C4 step time: for TrainConfig.merge_pullbacks on and off, the dot ops and top-level
fusions of one compiled step (batch 16, gemm convolutions) and how far its losses and
gradients are from the two-pass ones (C4 at initialisation, random voxels); for
AugmentConfig.candidate_search "loop" and "all", the while ops of the lowered sampler
and its median time (21 x 21 cloth, C4 voxels, synthetic split).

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
from emdjax.bench import common  # pylint: disable=wrong-import-position
from emdjax.data import augment, voxel  # pylint: disable=wrong-import-position
from emdjax.data import config as data_config  # pylint: disable=wrong-import-position
from emdjax.sim.config import SimConfig  # pylint: disable=wrong-import-position
from emdjax.model import emd  # pylint: disable=wrong-import-position
from emdjax.train import losses, trainer  # pylint: disable=wrong-import-position


def step_ops(merge: bool) -> dict:
  e = configs.experiment("C4")
  mc = dataclasses.replace(e.model, conv_impl="gemm")
  tc = dataclasses.replace(e.train, merge_pullbacks=merge)
  s = jnp.zeros((16,) + mc.voxel_shape)
  batch = augment.Batch(s, jnp.zeros((16, 6)), s)
  text = trainer.make_train_step(mc, tc).lower(trainer.init_state(mc, tc), batch).compile(
      ).as_text()
  entry = collections.Counter(re.findall(r"= \S+ (\w[\w-]*)\(", text[text.index("ENTRY"):]))
  return {"merge_pullbacks": merge, "dots": len(re.findall(r" dot\(", text)),
          "top_level_fusions": entry["fusion"]}


def merged_vs_two_passes() -> dict:
  mc = dataclasses.replace(configs.experiment("C4").model, conv_impl="gemm")
  params = emd.init(jax.random.key(0), mc)
  k1, k2 = jax.random.split(jax.random.key(7))
  s = (jax.random.uniform(k1, (16,) + mc.voxel_shape) < 0.3).astype(jnp.float32)
  batch = augment.Batch(s, jax.random.normal(k2, (16, 6)), jnp.roll(s, 1, axis=1))
  f = jax.jit(losses.loss_grads, static_argnums=(2, 3, 4))
  a, b = (f(params, batch, mc, ("s", "c"), m) for m in (True, False))
  pairs = list(zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  grads = list(zip(jax.tree.leaves(a[1]), jax.tree.leaves(b[1])))
  return {"leaves": len(pairs),
          "bitwise_equal": sum(bool(np.array_equal(x, y)) for x, y in pairs),
          "max_abs_diff": max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
                              for x, y in pairs),
          "gradient_signs_differing": sum(int(np.sum(np.sign(x) != np.sign(y)))
                                          for x, y in grads)}


def sampler(search: str, calls: int = 30) -> dict:
  e = configs.experiment("C4")
  vc = dataclasses.replace(e.voxel, subdivide=voxel.subdivision_for(
      SimConfig(grid=21).spacing, e.voxel))
  ac = data_config.AugmentConfig(candidate_search=search)
  split = common.synthetic_split(21, 2000, 0)
  f = jax.jit(augment.sample_batch, static_argnums=(2, 3))
  whiles = f.lower(jax.random.key(0), split, vc, ac).as_text().count("stablehlo.while")
  jax.block_until_ready(f(jax.random.key(0), split, vc, ac))
  times = []
  for r in range(calls):
    t = time.perf_counter()
    jax.block_until_ready(f(jax.random.key(r), split, vc, ac))
    times.append(time.perf_counter() - t)
  return {"candidate_search": search, "while_ops": whiles,
          "median_ms": round(1e3 * float(np.median(times)), 2)}


if __name__ == "__main__":
  print("device:", jax.devices()[0].device_kind)
  for m in (True, False):
    print(step_ops(m))
  print(merged_vs_two_passes())
  for s in ("loop", "all"):
    print(sampler(s))
