"""Times the full C4 model (its convolutions as GEMMs) on the default device
(BUILD_NOTES.md, "Convolutions as GEMMs"): E and D forward+backward at batch 16, and
one 100-iteration plan (n = 1) in latent and voxel mode.

  python scripts/probes/conv_impl_timing.py
"""
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from emdjax import configs  # pylint: disable=wrong-import-position
from emdjax.model import emd  # pylint: disable=wrong-import-position
from emdjax.plan import planner  # pylint: disable=wrong-import-position


def best_of(f, *args, repeats=3):
  jax.block_until_ready(f(*args))
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(f(*args))
    times.append(time.perf_counter() - t)
  return min(times)


def main():
  e = configs.experiment("C4")
  params = emd.init(jax.random.key(0), e.model)
  s = (jax.random.uniform(jax.random.key(1), (16,) + e.model.voxel_shape) > 0.9).astype(
      jnp.float32)
  g = np.random.default_rng(0)
  start, goal = ((g.uniform(size=e.model.voxel_shape) > 0.93).astype(np.float32)
                 for _ in range(2))
  mc = e.model
  c = jax.vmap(emd.encode, (None, 0, None))(params, s, mc)
  enc = jax.jit(jax.grad(lambda p, s: jnp.sum(jax.vmap(emd.encode, (None, 0, None))(p, s, mc))))
  dec = jax.jit(jax.grad(
      lambda p, c: jnp.sum(jax.vmap(emd.decode, (None, 0, None))(p, c, mc) ** 2)))
  print("E fwd+bwd %.1f ms" % (1e3 * best_of(enc, params, s)),
        "D fwd+bwd %.1f ms" % (1e3 * best_of(dec, params, c)), flush=True)
  model = emd.make_model(mc)
  for mode in ("latent", "voxel"):
    pc = dataclasses.replace(e.plan, mode=mode, patience=e.plan.max_iterations)
    run = lambda: planner.plan(model, params, start, goal, 1, jax.random.key(1), pc).plan
    print(mode, "plan n=1: %.2f s" % best_of(run, repeats=1), flush=True)


if __name__ == "__main__":
  main()
