"""Fold-height probe of the flexcomp cloth (BUILD_NOTES Appendix A, "Fold height").

Random first manipulations from the flat state (grasp points snapped to vertices,
half two-handed, d ~ U[-1, 1]^2), C MuJoCo; prints, per SimConfig variant, the
fraction of vertices above 5 cm, the 95th-percentile height, the median end speed
and the diverged count. Variants are NAME=DICT overrides of SimConfig(grid=21):

  python scripts/probes/fold_height.py 'default=dict()' 'grid41=dict(grid=41)'
"""
import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from emdjax.sim import backends, cloth  # pylint: disable=wrong-import-position
from emdjax.sim.config import SimConfig  # pylint: disable=wrong-import-position


def probe(cfg: SimConfig, worlds: int = 8, seed: int = 5) -> dict:
  sim = backends.make_simulator(cfg, "cpu")
  flat = cloth.flat_vertices(cfg)
  g = np.random.default_rng(seed)
  p1, p2 = g.uniform(-0.7, 0.7, (worlds, 2)), g.uniform(-0.7, 0.7, (worlds, 2))
  two = g.uniform(size=worlds) < 0.5
  p2[~two] = p1[~two]
  d = g.uniform(-1.0, 1.0, (worlds, 2))
  snap = lambda p: flat[np.argmin(((flat[None, :, :2] - p[:, None]) ** 2).sum(-1), 1), :2]
  t = time.time()
  res = sim.simulate(np.repeat(flat[None], worlds, 0),
                     np.concatenate([snap(p1), snap(p2), d], 1))
  z = res.vertices[..., 2]
  return {"above_5cm": float((z > 0.05).mean()), "p95_m": float(np.percentile(z, 95)),
          "zmax_m": float(z.max()), "median_end_speed": float(np.median(res.max_speed)),
          "diverged": int(res.diverged.sum()), "wall_s": time.time() - t}


if __name__ == "__main__":
  for arg in sys.argv[1:] or ["default=dict()"]:
    name, overrides = arg.split("=", 1)
    cfg = dataclasses.replace(SimConfig(grid=21), **eval(overrides))  # pylint: disable=eval-used
    for seed in (5, 6):
      print(name, seed, {k: round(v, 3) for k, v in probe(cfg, seed=seed).items()}, flush=True)
