r"""Plan one task with a trained run, execute it in the simulator, and show it.

  python experiments/view_plan.py --data=data/default --run=runs/C4_s0 --kind=2-0 \
      --index=0 --out=outputs/plan.png            # headless: PNG of every state
  python experiments/view_plan.py ... --viewer     # MuJoCo viewer (needs a display)

Closed-loop planning (Algorithm 2) of task ``index`` of subsequence type ``kind`` of
the test split; the PNG shows the start, each executed state (with the action that
was applied from it) and the goal as 3D meshes. ``--viewer`` opens MuJoCo's passive
viewer on the cloth and steps through the same states.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from absl import app, flags, logging

from emdjax import rng
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import planning, render, reports, runs
from emdjax.model import emd

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUN = flags.DEFINE_string("run", None, "Training workdir.", required=True)
_KIND = flags.DEFINE_string("kind", "2-0", "Subsequence type n-i.")
_INDEX = flags.DEFINE_integer("index", 0, "Task index within the type.")
_SPLIT = flags.DEFINE_string("split", "test", "Split to take the task from.")
_MODE = flags.DEFINE_enum("mode", None, ["latent", "voxel"], "Planner (default: the run's).")
_OUT = flags.DEFINE_string("out", "outputs/plan.png", "Output PNG.")
_VIEWER = flags.DEFINE_bool("viewer", False, "Open MuJoCo's viewer (needs a display).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of task selection and planning.")


def _show_in_viewer(data_dir: str, states) -> None:
  import mujoco  # pylint: disable=g-import-not-at-top
  import mujoco.viewer  # pylint: disable=g-import-not-at-top
  from emdjax.sim import cloth  # pylint: disable=g-import-not-at-top
  config = reports.sim_config(data_dir)
  model = cloth.build_model(config)
  data = mujoco.MjData(model)
  rest = cloth.vertex_rest_positions(model, config)
  with mujoco.viewer.launch_passive(model, data) as viewer:
    for x in states:
      data.qpos[:] = (np.asarray(x, np.float64) - rest).ravel()
      mujoco.mj_forward(model, data)
      viewer.sync()
      time.sleep(1.5)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  n, i = (int(s) for s in _KIND.value.split("-"))
  exp, params, _ = runs.load_run(_RUN.value)
  split = dataset.load(_DATA.value, _SPLIT.value)
  tasks = tasks_lib.planning_tasks(split, kinds=((n, i),), per_kind=_INDEX.value + 1,
                                   key=rng.step_key(rng.stream(_SEED.value, "eval"), 0))[(n, i)]
  k = min(_INDEX.value, len(tasks.seq_index) - 1)
  one = tasks_lib.Tasks(*(np.asarray(x)[k:k + 1] for x in tasks))
  pc = dataclasses.replace(exp.plan, mode=_MODE.value or exp.plan.mode)
  batch_step = reports.make_batch_step(_DATA.value, "cpu")
  # Record every executed state: wrap the simulator.
  states = [np.asarray(one.start_vertices[0])]

  def recording_step(vertices, actions):
    out = batch_step(vertices, actions)
    states.append(np.asarray(out[0]))
    return out

  result = planning.closed_loop_batch(emd.make_model(exp.model), params, one, recording_step,
                                      exp.voxel, pc, rng.step_key(rng.stream(_SEED.value, "plan"),
                                                                  10 * n + i))
  acts = [a for a in result.actions[0]] + [None]
  titles = ["start"] + [f"after step {t + 1}" for t in range(n)]
  render.cloth_states(_OUT.value, states + [np.asarray(one.goal_vertices[0])],
                      titles + ["goal"], acts + [None])
  print(f"task {_KIND.value} #{k}: binary error to the goal {result.errors[0]:.4f}; "
        f"wrote {_OUT.value}")
  if _VIEWER.value:
    _show_in_viewer(_DATA.value, states)


if __name__ == "__main__":
  app.run(main)
