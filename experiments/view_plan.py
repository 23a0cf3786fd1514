r"""Plan one task with a trained run, execute it in the simulator, and show it.

  python experiments/view_plan.py --data=data/default --run=runs/C4_s0 --kind=2-0 \
      --index=0 --out=outputs/plan.png            # headless: PNG of every state
  python experiments/view_plan.py ... --video=outputs/plan.gif   # headless: the motion
  python experiments/view_plan.py ... --viewer     # MuJoCo viewer (needs a display)

Closed-loop planning (Algorithm 2) of task ``index`` of subsequence type ``kind`` of
the test split, executed in C MuJoCo; the PNG shows the start, each executed state
(with the action that was applied from it) and the goal as 3D meshes. ``--video``
writes the executed manipulations as they move (one picture per animation frame by
default, grasped vertices in red, the steps joined in one frame of reference) as a GIF
(or MP4 where ffmpeg is). ``--viewer`` opens MuJoCo's passive viewer on the cloth and
plays the same motion in real time.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
from absl import flags, logging

from emdjax import _cli
from emdjax import rng
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import planning, render, reports, runs
from emdjax.model import emd
from emdjax.sim import backends
from emdjax.sim import manipulation

_DATA = flags.DEFINE_string("data", None, "Dataset directory.", required=True)
_RUN = flags.DEFINE_string("run", None, "Training workdir.", required=True)
_KIND = flags.DEFINE_string("kind", "2-0", "Subsequence type n-i.")
_INDEX = flags.DEFINE_integer("index", 0, "Task index within the type.")
_SPLIT = flags.DEFINE_string("split", "test", "Split to take the task from.")
_MODE = flags.DEFINE_enum("mode", None, ["latent", "voxel"], "Planner (default: the run's).")
_OUT = flags.DEFINE_string("out", "outputs/plan.png", "Output PNG.")
_VIEWER = flags.DEFINE_bool("viewer", False, "Open MuJoCo's viewer (needs a display) and "
                            "play the executed motion.")
_VIDEO = flags.DEFINE_string("video", None, "Also write the executed motion to this .gif "
                             "(or .mp4, with ffmpeg).")
_VIDEO_EVERY = flags.DEFINE_integer("video_every", None, "Physics steps between recorded "
                                    "frames (default: one animation frame, 1/24 s).")
_VIDEO_FPS = flags.DEFINE_float("video_fps", 24.0, "Frames per second of the video "
                                "(24 with the default --video_every: real time).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of task selection and planning.")


def _show_in_viewer(config, frames, seconds_per_frame: float) -> None:
  import mujoco  # pylint: disable=g-import-not-at-top
  import mujoco.viewer  # pylint: disable=g-import-not-at-top
  from emdjax.sim import cloth  # pylint: disable=g-import-not-at-top
  model = cloth.build_model(config)
  data = mujoco.MjData(model)
  rest = cloth.vertex_rest_positions(model, config)
  with mujoco.viewer.launch_passive(model, data) as viewer:
    for x in frames:
      if not viewer.is_running():
        break
      data.qpos[:] = (np.asarray(x, np.float64) - rest).ravel()
      mujoco.mj_forward(model, data)
      viewer.sync()
      time.sleep(seconds_per_frame)


def _checks():
  try:
    tasks_lib.parse_kinds([_KIND.value])
  except ValueError:
    _cli.refuse(f"--kind must be one of Table 4's types "
                f"{', '.join(f'{n}-{i}' for n, i in tasks_lib.KINDS)}, got {_KIND.value!r}")
  if _INDEX.value < 0:
    _cli.refuse(f"--index must be >= 0, got {_INDEX.value}")
  if _VIDEO_EVERY.value is not None and _VIDEO_EVERY.value < 1:
    _cli.refuse(f"--video_every must be >= 1, got {_VIDEO_EVERY.value}")
  if not _VIDEO_FPS.value > 0:
    _cli.refuse(f"--video_fps must be > 0, got {_VIDEO_FPS.value}")
  if _VIDEO.value and os.path.splitext(_VIDEO.value)[1].lower() not in (".gif", ".mp4"):
    _cli.refuse(f"--video must end in .gif or .mp4, got {_VIDEO.value!r}")
  _cli.check(dataset.split_range, _cli.dataset(_DATA.value), _SPLIT.value)
  _cli.trained_run(_RUN.value)


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  (n, i), = tasks_lib.parse_kinds([_KIND.value])
  exp, params, _ = runs.load_run(_RUN.value)
  split = dataset.load(_DATA.value, _SPLIT.value)
  tasks = tasks_lib.planning_tasks(split, kinds=((n, i),), per_kind=_INDEX.value + 1,
                                   key=rng.step_key(rng.stream(_SEED.value, "eval"), 0))[(n, i)]
  k = min(_INDEX.value, len(tasks.seq_index) - 1)
  one = tasks_lib.Tasks(*(np.asarray(x)[k:k + 1] for x in tasks))
  pc = dataclasses.replace(exp.plan, mode=_MODE.value or exp.plan.mode)
  sim_config = reports.sim_config(_DATA.value)
  recorder = backends.RecordingSimulator(backends.CpuSimulator(sim_config), _VIDEO_EVERY.value)
  batch_step = backends.make_batch_step_fn(recorder, strict=False,
                                           grasp_period=reports.GRASP_PERIOD)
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
  if _VIDEO.value or _VIEWER.value:
    frames, held, step = render.executed_trajectory(recorder.recorded)
    every = _VIDEO_EVERY.value or manipulation.steps_per_frame(sim_config)
    seconds = every * sim_config.timestep
    if _VIDEO.value:
      titles = [f"task {_KIND.value}: step {t + 1} of {n}" for t in step]
      render.cloth_video(_VIDEO.value, frames, titles, held, fps=_VIDEO_FPS.value)
      print(f"wrote {_VIDEO.value} ({len(frames)} frames, {seconds * 1e3:.1f} ms of "
            f"simulation each)")
    if _VIEWER.value:
      _show_in_viewer(sim_config, frames, seconds)


if __name__ == "__main__":
  _cli.run(main, _checks)
