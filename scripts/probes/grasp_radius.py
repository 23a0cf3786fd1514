"""How well the grasp-on-cloth cost's radius matches what the simulator grasps.

For the flat cloth and K one-handed folds of it (C MuJoCo, default SimConfig, seed 0),
every point of a 5 mm grid over the voxel view is classed twice: admitted by the cost
(within ``radius`` of an occupied column's centre, periodic) and grasping in the
simulator (within ``SimConfig.grasp_reach`` of a vertex in xy, periodic). Prints, per
radius, the share of admitted points that grasp nothing and the share of grasping
points that the cost rejects.

  python scripts/probes/grasp_radius.py [K=8]
"""
import sys, time
import numpy as np
from emdjax import configs
from emdjax.data import voxel
from emdjax.sim import backends, cloth
from emdjax.sim.config import SimConfig
from emdjax.plan import costs

sc = SimConfig()
vc = configs.VoxelConfig()
reach = sc.grasp_reach
rng = np.random.default_rng(0)
flat = np.asarray(cloth.flat_vertices(sc), np.float64)
K = int(sys.argv[1]) if len(sys.argv) > 1 else 8
sim = backends.make_simulator(sc, "cpu", batch_size=K)
idx = rng.integers(0, len(flat), K)
acts = np.zeros((K, 6))
acts[:, 0:2] = flat[idx, :2]
acts[:, 2:4] = 5.0  # second hand off the cloth: one-handed
acts[:, 4:6] = rng.uniform(-1.0, 1.0, (K, 2))
t0 = time.time()
res = sim.simulate(np.repeat(flat[None], K, 0), acts)
print(f"simulated {K} folds in {time.time()-t0:.0f}s; grasped {res.grasped.sum()}")
states = [flat] + list(backends.shift_to_next_frame(res.vertices, acts, res.grasped)[res.grasped & ~res.diverged])
half = vc.half_extent
cx, cy, _ = costs.voxel_centres(vc.shape, half, vc.height)
g = np.arange(-half, half, 0.005) + 0.0025
P = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
wrap = lambda d: np.mod(d + half, 2 * half) - half
radii = [0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03125]
tot = {r: [0, 0] for r in radii}
lost = {r: [0, 0] for r in radii}
for s in states:
  occ = np.asarray(voxel.observe(s.astype(np.float32), vc)).max(-1) >= 0.5
  C = np.stack(np.meshgrid(cx, cy, indexing="ij"), -1)[occ]
  dv = np.full(len(P), np.inf); do = np.full(len(P), np.inf)
  for i in range(0, len(P), 20000):
    p = P[i:i+20000]
    dv[i:i+20000] = np.sqrt((wrap(p[:, None, 0]-s[None, :, 0])**2 + wrap(p[:, None, 1]-s[None, :, 1])**2).min(1))
    do[i:i+20000] = np.sqrt((wrap(p[:, None, 0]-C[None, :, 0])**2 + wrap(p[:, None, 1]-C[None, :, 1])**2).min(1))
  grasps = dv <= reach
  for r in radii:
    adm = do <= r
    tot[r][0] += int((adm & ~grasps).sum()); tot[r][1] += int(adm.sum())
    lost[r][0] += int((grasps & ~adm).sum()); lost[r][1] += int(grasps.sum())
print(f"{len(states)} states (flat + folds); grasp reach {reach*100:.2f} cm; 5 mm grid of points")
print("radius cm | admitted points that grasp nothing | grasping points the cost rejects")
for r in radii:
  print(f"{r*100:6.2f} | {tot[r][0]/max(tot[r][1],1):.4f} of {tot[r][1]} | {lost[r][0]/max(lost[r][1],1):.4f} of {lost[r][1]}")
