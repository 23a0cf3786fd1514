"""How far each friction setting lets the cloth into the table.

The table is the plane z = 0 and every vertex is a collision sphere of radius
``SimConfig.radius``, so the cloth rests with its vertex centres about one radius up; a
centre below the plane is cloth inside the table. Two scripted manipulations of the
flat default cloth (C MuJoCo): a corner to the centre and a half fold. Prints and
writes (``--out``, JSON) the lowest and the median vertex z after each, per setting.

  python scripts/probes/table_penetration.py [--out=PATH] SETTING...
  (SETTING as experiments/cloth_study.py's --setting, e.g. default friction=2)
"""
import json
import sys

import numpy as np

from emdjax.eval import cloth_study
from emdjax.sim import backends, cloth

args = sys.argv[1:]
out = next((a.split("=", 1)[1] for a in args if a.startswith("--out=")), None)
settings = [a for a in args if not a.startswith("--out=")] or ["default"]
actions = {"corner_to_centre": [-0.7, -0.7, -0.7, -0.7, 0.7, 0.7],
           "half_fold": [-0.7, -0.7, -0.7, 0.7, 1.4, 0.0]}
rows = {}
for s in settings:
  c = cloth_study.parse_setting(s)
  flat = cloth.flat_vertices(c)
  r = backends.make_simulator(c, "cpu", nthread=1).simulate(
      np.stack([flat] * len(actions)), np.array(list(actions.values())))
  rows[s] = {name: {"lowest_m": float(r.vertices[i, :, 2].min()),
                    "median_m": float(np.median(r.vertices[i, :, 2]))}
             for i, name in enumerate(actions)}
  print(s, json.dumps(rows[s]), flush=True)
if out:
  with open(out, "w") as f:
    json.dump({"command": "python scripts/probes/table_penetration.py " + " ".join(args),
               "radius_m": cloth_study.parse_setting("default").radius, "results": rows},
              f, indent=1)
