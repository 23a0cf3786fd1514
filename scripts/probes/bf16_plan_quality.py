"""Plans searched with bfloat16 operands vs float32, both judged by the float32 model.

Same trained run and params, same tasks and keys, the run's PlanConfig; each plan is
scored by the float32 model's latent MSE after its n passes of M.

  python scripts/probes/bf16_plan_quality.py RUN_DIR DATA_DIR OUT.json
"""
import dataclasses, json, sys
import jax, jax.numpy as jnp, numpy as np
from emdjax import rng
from emdjax.data import dataset, tasks as tasks_lib
from emdjax.eval import runs, planning
from emdjax.model import emd
from emdjax.plan import planner
run, data, out_path = sys.argv[1], sys.argv[2], sys.argv[3]
exp, params, _ = runs.load_run(run)
test = dataset.load(data, "train")
m32 = emd.make_model(exp.model)
m16 = emd.make_model(dataclasses.replace(exp.model, compute_dtype="bfloat16"))
vc = exp.voxel

def latent_loss(s, g, plan):
  c = m32.encode(params, s)
  for t in range(plan.shape[0]):
    c = m32.manipulate(params, c, plan[t])
  return jnp.mean((c - m32.encode(params, g)) ** 2)

rows = []
all_tasks = tasks_lib.planning_tasks(test, kinds=((1, 0), (2, 0), (3, 0)), per_kind=5,
                                     key=rng.step_key(rng.stream(0, "eval"), 0))
for (n, i), t in all_tasks.items():
  s = planning.observe_batch(jnp.asarray(t.start_vertices), vc)
  g = planning.observe_batch(jnp.asarray(t.goal_vertices), vc)
  keys = jax.random.split(jax.random.key(n), s.shape[0])
  res = {}
  for name, m in (("float32", m32), ("bfloat16", m16)):
    r = planner.plan_batch(m, params, s, g, n, keys, exp.plan)
    res[name] = (np.asarray(r.plan), np.asarray(jax.vmap(latent_loss)(s, g, r.plan)),
                 np.asarray(r.iterations))
  (p32, l32, it32), (p16, l16, it16) = res["float32"], res["bfloat16"]
  rows.append({"kind": f"{n}-{i}", "tasks": int(s.shape[0]),
               "f32_loss_of_f32_plans": float(l32.mean()),
               "f32_loss_of_bf16_plans": float(l16.mean()),
               "bf16_plan_no_worse_share": float(np.mean(l16 <= l32 * 1.0 + 1e-12)),
               "median_loss_ratio_bf16_over_f32": float(np.median(l16 / np.maximum(l32, 1e-12))),
               "mean_abs_action_diff_m": float(np.abs(p32 - p16).mean()),
               "iterations_f32": float(it32.mean()), "iterations_bf16": float(it16.mean())})
  print(rows[-1], flush=True)
json.dump({"what": "plans searched with ModelConfig.compute_dtype='bfloat16' vs 'float32' (train-split tasks, same params, same keys, latent mode, the paper's PlanConfig), every plan judged by the float32 model's latent MSE",
           "model": "the quickstart's C4_small run (features 8..64, 600 batches of a 15x15-cloth dataset of 24 sequences): a weak model, so this checks the search, not plan quality in the simulator",
           "command": "python scripts/probes/bf16_plan_quality.py outputs/quickstart/run_C4_small outputs/quickstart/data OUT",
           "machine": "this development machine (2-core CPU)", "rows": rows}, open(out_path, "w"), indent=1)
