r"""Ships a training run's validation-best params with the package, in bfloat16.

  python experiments/export_pretrained.py --run=runs/C4-small --data=data/default \
      --name=C4-small --train_command="python experiments/train.py --config=C4-small ..." \
      --train_device="gpu: NVIDIA H100 80GB HBM3"

Writes ``emdjax/pretrained_models/<name>/`` (``--out`` for another root): one
bfloat16 ``.npz`` per top-level module (at most 4 MiB each, 8 MB in all), and
``meta.json`` with the experiment, the dataset's name, content hash and SimConfig,
the training command, steps, wall time and device, and every file's sha256
(``emdjax.pretrained``). Beside it, ``tasks.npz``: the common folds (``--folds``,
made in C MuJoCo with the dataset's SimConfig) and one test-split task of each
subsequence type in ``--tasks``, the goals ``experiments/quickstart.py`` plans, with
their floor (their own actions re-executed in C MuJoCo) in ``meta.json``.
An existing model directory is refused unless ``--overwrite``.
"""

from __future__ import annotations

import os

from absl import app, flags, logging

from emdjax import _cli, pretrained

_RUN = flags.DEFINE_string("run", None, "Training workdir (experiments/train.py).",
                           required=True)
_DATA = flags.DEFINE_string("data", None, "The dataset the run trained on.", required=True)
_NAME = flags.DEFINE_string("name", pretrained.DEFAULT_NAME, "Name of the shipped model.")
_OUT = flags.DEFINE_string("out", str(pretrained.MODELS_DIR), "Root of shipped models.")
_COMMAND = flags.DEFINE_string("train_command", None, "The exact training command.",
                               required=True)
_DEVICE = flags.DEFINE_string("train_device", None, "The device it trained on, e.g. "
                              "'gpu: NVIDIA H100 80GB HBM3'.", required=True)
_WALL = flags.DEFINE_float("train_wall_s", None, "Training wall time in seconds (default: "
                           "from the run's metrics.jsonl, steps over steps_per_s).")
_TASKS = flags.DEFINE_list("tasks", ["1-0", "2-0"], "Subsequence types n-i: one test-split "
                           "task of each is shipped (empty: none).")
_FOLDS = flags.DEFINE_list("folds", None, "Common folds to ship as goals (default: all of "
                           "emdjax.sim.folds; empty: none).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the task selection.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing model directory.")


def _checks():
  """Everything that can be refused, before any work."""
  from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
  from emdjax.data import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  from emdjax.sim import folds  # pylint: disable=g-import-not-at-top
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  target = os.path.join(_OUT.value, _NAME.value)
  if os.path.exists(target) and not _OVERWRITE.value:
    raise app.UsageError(f"{target} exists; pass --overwrite to replace it")
  if _WALL.value is not None and not _WALL.value > 0:
    raise app.UsageError(f"--train_wall_s must be > 0, got {_WALL.value}")
  try:
    kinds = tasks_lib.parse_kinds(_TASKS.value) if _TASKS.value else ()
    fold_names = folds.names() if _FOLDS.value is None else tuple(_FOLDS.value)
    if fold_names:
      folds.check_names(fold_names)
    meta = dataset.load_meta(_DATA.value)
    dataset.split_range(meta, "test")
  except (OSError, ValueError) as e:
    raise app.UsageError(str(e)) from e
  if not checkpoint.steps(_RUN.value, "best"):
    raise app.UsageError(f"no validation-best checkpoint in --run={_RUN.value!r}")
  if meta.get("complete") is not True:
    raise app.UsageError(f"the dataset at {_DATA.value!r} is not complete")
  if kinds and not os.path.isfile(os.path.join(_DATA.value, "vertices.npy")):
    raise app.UsageError(f"the dataset at {_DATA.value!r} has no vertices.npy (a packed "
                         "copy?); unpack it (emdjax.data.compact.unpack) or pass --tasks=")
  return kinds, fold_names


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
  kinds, fold_names = _checks()
  import numpy as np  # pylint: disable=g-import-not-at-top
  from emdjax import rng  # pylint: disable=g-import-not-at-top
  from emdjax.data import dataset  # pylint: disable=g-import-not-at-top
  from emdjax.data import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  from emdjax.sim import folds  # pylint: disable=g-import-not-at-top
  from emdjax.eval import fold_planning, runs  # pylint: disable=g-import-not-at-top
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  sim_config = pretrained.sim_config(dataset.load_meta(_DATA.value))
  simulator = backends.make_simulator(sim_config, "cpu")
  goals, info = {}, {}
  if fold_names:
    print(f"making the folds {', '.join(fold_names)} in C MuJoCo ({sim_config.grid}x"
          f"{sim_config.grid} cloth)", flush=True)
    for name, r in folds.make_goals(fold_names, sim_config, simulator).items():
      goals[name] = pretrained.Task(r.states[0], r.goal, r.actions)
      info[name] = {"note": f"common fold: {folds.get(name).description} (emdjax.sim.folds)"}
  if kinds:
    test = dataset.load(_DATA.value, "test")
    chosen = tasks_lib.planning_tasks(test, kinds=kinds, per_kind=1,
                                      key=rng.step_key(rng.stream(_SEED.value, "eval"), 0))
    for (n, i), t in chosen.items():
      name = f"dataset_{n}-{i}"
      goals[name] = pretrained.Task(*(np.asarray(x[0], np.float32) for x in t[:3]))
      info[name] = {"note": f"test split sequence {int(t.seq_index[0])}, states {i}..{i + n} "
                            f"(subsequence type {n}-{i}, seed {_SEED.value})"}
  if goals:
    # The floor, shipped so that the quickstart need not re-simulate it.
    print("re-executing the goals' own actions in C MuJoCo (the floor)", flush=True)
    voxel_config = runs.load_run(_RUN.value)[0].voxel
    step = backends.make_batch_step_fn(simulator, strict=False,
                                       grasp_period=2 * voxel_config.half_extent)
    floors = fold_planning.scripted_errors(
        {n: fold_planning.Goal(*t) for n, t in goals.items()}, step, voxel_config)
    for name, error in floors.items():
      info[name]["scripted_error"] = error
      info[name]["scripted_simulator"] = "cpu (C MuJoCo)"
  path = pretrained.export(_RUN.value, _NAME.value, _OUT.value, data=_DATA.value,
                           command=_COMMAND.value, device=_DEVICE.value, wall_s=_WALL.value,
                           tasks=goals, task_info=info, overwrite=_OVERWRITE.value)
  meta = pretrained.load_meta(_NAME.value, _OUT.value)
  total = sum(f["bytes"] for f in meta["files"].values())
  print(f"wrote {path}: {', '.join(meta['files'])} ({total / 1e6:.2f} MB), step "
        f"{meta['params']['step']} of {meta['training']['steps']}, goals "
        f"{', '.join(goals) or 'none'}")


if __name__ == "__main__":
  _cli.run(main, _checks)
