r"""The main job: the shipped model folds cloth; or, small, data -> train -> plan.

  ./scripts/quickstart.sh                 # = python experiments/quickstart.py
  ./scripts/quickstart.sh --from_scratch  # the small end-to-end job

By default the pretrained model shipped with the package (``--model``, a reduced-width
C4 in bfloat16, ``emdjax.pretrained``) plans the goals shipped beside it: the common
folds of ``emdjax.sim.folds`` (in half along x and y, both diagonals, a quarter fold,
a three-step fold) and two tasks of its dataset's test split, each from its start
state, closed loop (Algorithm 2), executed in C MuJoCo with the dataset's SimConfig,
planned by CEM (``--planner``; ``latent`` is the paper's iRprop-).
It prints the binary error to each goal beside doing nothing and the goal's own
actions re-executed, and writes ``folds_table.md``, ``folds_planned.png`` (start,
goal, prediction, executed per goal), ``folds_3d.png`` and ``plan_<--gif>.gif`` (the
executed plan of one fold, moving) under ``--out``; earlier outputs are refused unless
``--overwrite``.

``--from_scratch``, on the CPU in about 10 minutes (2 cores): a small dataset from the
C MuJoCo cloth, a small-width C4 model trained for a few hundred batches with the
paper's Manhattan rule, then closed-loop planning of test tasks executed in the
simulator, printed next to the do-nothing and dataset-action baselines, and figures
(predictions, plans, a GIF of one executed plan, training curves). Everything lands
under ``--out`` (default outputs/quickstart); a rerun resumes the dataset and the
training run found there. It is a smoke-scale run: for the paper's numbers use the
launchers with their defaults on a GPU.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import time

import jax
import numpy as np
from absl import flags, logging

from emdjax import _cli
from emdjax import configs, rng
from emdjax.data import dataset
from emdjax.data import tasks as tasks_lib
from emdjax.eval import figures, planning, prediction, render, runs
from emdjax.model import emd
from emdjax.train import trainer

_OUT = flags.DEFINE_string("out", "outputs/quickstart", "Output directory.")
_SEED = flags.DEFINE_integer("seed", 0, "The run's one seed.")
_GRID = flags.DEFINE_integer("grid", 15, "Cloth vertices per side.")
_SEQUENCES = flags.DEFINE_list("sequences", ["16", "4", "4"],
                               "Train, test and validation sequences.")
_STEPS = flags.DEFINE_integer("steps", 600, "Training batches.")
_FEATURES = flags.DEFINE_list("features", ["8", "8", "16", "16", "32", "64"],
                              "Encoder feature maps of the small model.")
_LR = flags.DEFINE_float("learning_rate", 1e-3, "Manhattan step (the paper's 5e-5 is for "
                         "1.25 M batches; a few hundred need larger steps).")
_TASKS = flags.DEFINE_integer("tasks", 2, "Planning tasks per subsequence type.")
_FROM_SCRATCH = flags.DEFINE_bool(
    "from_scratch", False, "Run the small end-to-end job instead: generate data, train a "
    "small model, plan (--grid, --sequences, --steps, --features, --learning_rate, "
    "--tasks).")
_MODEL = flags.DEFINE_string("model", "C4-small", "The shipped model (emdjax/pretrained_models).")
_MODELS_DIR = flags.DEFINE_string("models_dir", None, "Root of shipped models (default: "
                                  "the package's).")
# CEM by default (beyond the paper): with the shipped model it folds closer to the goals
# than the paper's iRprop- (mean planned / do nothing 0.64 vs 0.75 over the 8 goals) in
# half the time on the 2-core CPU (BUILD_NOTES.md, "Pretrained model"); --planner=latent
# is the paper's planner.
_PLANNER = flags.DEFINE_string("planner", "cem", "Planner: latent (the paper's iRprop-), "
                               "voxel, cem, random or plan_auto.")
_BUDGET = flags.DEFINE_string("plan_budget", None, "iRprop- budget INSTANCESxITERATIONS "
                              "for latent / voxel / plan_auto (default: the model's, the "
                              "paper's 10x100).")
_GOALS = flags.DEFINE_list("goals", None, "Shipped goals to plan (default: all).")
_GIF = flags.DEFINE_string("gif", "quarter", "The goal whose executed plan becomes a GIF.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace the outputs of an earlier run "
                               "with the shipped model.")
_RESCRIPT = flags.DEFINE_bool("execute_scripted", False, "Re-execute each goal's own actions "
                              "here (the floor) instead of reading the floor measured when "
                              "the model was exported.")


def _experiment(steps: int, features, lr: float, seed: int):
  e = configs.experiment("C4")
  model = dataclasses.replace(e.model, features=_cli.int_list(features, "features"))
  train = dataclasses.replace(e.train, num_steps=steps, eval_every=max(1, steps // 4),
                              log_every=max(1, steps // 20), checkpoint_every=steps,
                              learning_rate=lr, seed=seed, patience=2)
  return dataclasses.replace(e, model=model, train=train)


def _data_configs():
  sequences = _cli.int_list(_SEQUENCES.value, "sequences")
  if len(sequences) != 3:
    _cli.refuse(f"--sequences must be three counts (train, test, validation), got "
                f"{','.join(_SEQUENCES.value)!r}")
  num_train, num_test, num_val = sequences
  return (configs.SimConfig(grid=_GRID.value),
          configs.GenerateConfig(num_train=num_train, num_test=num_test, num_val=num_val,
                                 seed=_SEED.value, chunk_size=8))


def _checks():
  _cli.check(_data_configs)
  _cli.check(_experiment, _STEPS.value, _FEATURES.value, _LR.value, _SEED.value)
  _cli.at_least(1, tasks=_TASKS.value)
  if os.path.exists(_OUT.value) and not os.path.isdir(_OUT.value):
    _cli.refuse(f"--out {_OUT.value!r} exists and is not a directory")


_PRETRAINED_OUTPUTS = ("folds_table.md", "folds_table.csv", "folds_report.json",
                       "folds_planned.png", "folds_3d.png")


def _print_table(header, rows) -> None:
  widths = [max(len(str(c)) for c in col) for col in zip(header, *rows)]
  for r in [header, *rows]:
    print("      " + "  ".join(str(c).rjust(w) if k else str(c).ljust(w)
                               for k, (c, w) in enumerate(zip(r, widths))), flush=True)


def _one_world(recording, world: int):
  """One world of a ``backends.Recording`` (a batch of one)."""
  return recording._replace(frames=recording.frames[:, world:world + 1],
                            **{f: getattr(recording, f)[world:world + 1]
                               for f in ("pinned", "move_steps", "actions", "grasped")})


def _pretrained():
  """The default job: the shipped model plans the common folds and its dataset tasks,
  closed loop in C MuJoCo; a table, pictures and a GIF."""
  from absl import app  # pylint: disable=g-import-not-at-top
  from emdjax import pretrained  # pylint: disable=g-import-not-at-top
  from emdjax.eval import fold_planning, tables  # pylint: disable=g-import-not-at-top
  from emdjax.plan import config as plan_config  # pylint: disable=g-import-not-at-top
  from emdjax.sim import backends, manipulation  # pylint: disable=g-import-not-at-top
  t_start = time.perf_counter()
  out = os.path.abspath(_OUT.value)
  try:  # Refusals, before any work.
    meta = pretrained.load_meta(_MODEL.value, _MODELS_DIR.value)
    fold_planning.check_planners([_PLANNER.value])
    if _BUDGET.value is not None:
      plan_config.parse_budget(_BUDGET.value)
    goals = {n: fold_planning.Goal(*t)
             for n, t in pretrained.load_tasks(_MODEL.value, _MODELS_DIR.value).items()}
    if not goals:
      raise ValueError(f"the shipped model {_MODEL.value!r} has no goals (tasks.npz)")
    if _GOALS.value is not None:
      unknown = [g for g in _GOALS.value if g not in goals]
      if unknown or not _GOALS.value:
        raise ValueError(f"--goals: unknown {unknown}; shipped goals: {', '.join(goals)}")
      goals = {g: goals[g] for g in _GOALS.value}
    if _GIF.value not in goals:
      raise ValueError(f"--gif={_GIF.value!r} is not a shipped goal; goals: {', '.join(goals)}")
    outputs = [os.path.join(out, f) for f in _PRETRAINED_OUTPUTS + (f"plan_{_GIF.value}.gif",)]
    if not _OVERWRITE.value:
      tables.refuse_existing(outputs)
  except (ValueError, OSError, pretrained.PretrainedFileError) as e:
    raise app.UsageError(str(e)) from e
  os.makedirs(out, exist_ok=True)
  exp, params = pretrained.load(_MODEL.value, _MODELS_DIR.value)
  sim_config = pretrained.sim_config(meta)
  pc = exp.plan if _BUDGET.value is None else plan_config.with_budget(exp.plan, _BUDGET.value)
  print(f"[1/3] loaded the shipped {_MODEL.value} ({meta['params']['count']:,} parameters, "
        f"trained {meta['training']['steps']:,} steps on {meta['dataset']['name']}, "
        f"{meta['training']['device']})", flush=True)
  print(f"[2/3] planning {len(goals)} goals closed loop ({fold_planning.LABELS[_PLANNER.value]}"
        f" planner), executed in C MuJoCo ({sim_config.grid}x{sim_config.grid} cloth); binary "
        f"error to the goal, lower is better:", flush=True)
  floors = {n: t["scripted_error"] for n, t in meta["tasks"].items() if "scripted_error" in t}
  model = emd.make_model(exp.model)
  period = 2 * exp.voxel.half_extent
  # Goals of each plan length run in their own thread with their own simulator (one
  # evaluate call each, the same numbers as one call for all): a simulator with a single
  # world leaves a core idle, which another length's planning or simulation then uses.
  lengths = {len(g.actions) for g in goals.values()}
  groups = ([goals] if _PLANNER.value == "plan_auto" else
            [{k: g for k, g in goals.items() if len(g.actions) == n} for n in sorted(lengths)])
  pad = max(len(group) for group in groups)

  def run(group):
    simulator = backends.make_simulator(sim_config, "cpu")
    # The planned steps are recorded (every third animation frame: 8 per second) for the GIF.
    recorder = backends.RecordingSimulator(simulator,
                                           every=3 * manipulation.steps_per_frame(sim_config))
    return recorder, fold_planning.evaluate(
        model, params, exp.voxel, pc, group,
        backends.make_batch_step_fn(recorder, strict=False, grasp_period=period),
        _PLANNER.value, fold_planning.seed_key(_SEED.value),
        scripted_step=backends.make_batch_step_fn(simulator, strict=False, grasp_period=period),
        scripted=None if _RESCRIPT.value else floors,
        pad_to=pad)

  with concurrent.futures.ThreadPoolExecutor(len(groups)) as pool:
    done = list(pool.map(run, groups))
  merged = {k: r for _, res in done for k, r in res.items()}
  results = {k: merged[k] for k in goals}
  recorder = next(rec for rec, res in done if _GIF.value in res)
  header, rows = fold_planning.table({_PLANNER.value: results})
  header = ["goal", "steps", "do nothing", "scripted", "planned", "planned / nothing"] + \
      header[6:]
  _print_table(header, rows)
  scripted_note = ("'scripted': the goal's own actions re-executed in C MuJoCo (the floor), " +
                   ("here." if _RESCRIPT.value or not floors else
                    "when the model was exported (--execute_scripted: here)."))
  print(f"      {scripted_note}", flush=True)
  prov = tables.provenance([_SEED.value], extra={
      "model": f"shipped {_MODEL.value} (step {meta['params']['step']})",
      "dataset": meta["dataset"]["name"], "simulator": "cpu (C MuJoCo)"})
  tables.write(out, "folds_table", f"Closed-loop planning of the shipped {_MODEL.value}: "
               "binary error of the executed plan vs the goal", header, rows, prov,
               notes=[scripted_note], overwrite=True)
  print(f"      ({time.perf_counter() - t_start:.0f} s)", flush=True)
  print(f"[3/3] pictures (start, goal, prediction, executed) and the GIF of {_GIF.value}",
        flush=True)
  fold_planning.goal_rows(os.path.join(out, "folds_planned.png"), goals, results, exp.voxel)
  fold_planning.cloth_pictures(os.path.join(out, "folds_3d.png"), goals[_GIF.value],
                               results[_GIF.value], _GIF.value)
  shown = results[_GIF.value]
  recorded = [_one_world(recorder.recorded[c], row) for c, row in shown.calls]
  frames, held, step_index = render.executed_trajectory(recorded)
  render.cloth_video(os.path.join(out, f"plan_{_GIF.value}.gif"), frames,
                     [f"{_GIF.value}: planned step {t + 1} of {len(recorded)}"
                      for t in step_index], held, fps=8)
  report = {"model": _MODEL.value, "planner": _PLANNER.value, "seed": _SEED.value,
            "goals": {g: {"steps": r.steps, "error": r.error, "do_nothing": r.nothing,
                          "scripted": r.scripted, "executed_steps": r.executed_steps,
                          "actions": r.actions.tolist()} for g, r in results.items()},
            "seconds": time.perf_counter() - t_start}
  with open(os.path.join(out, "folds_report.json"), "w") as f:
    json.dump(report, f, indent=1)
  print(f"done in {time.perf_counter() - t_start:.0f} s. Outputs in {out}: folds_table.md, "
        f"folds_planned.png, folds_3d.png, plan_{_GIF.value}.gif, folds_report.json", flush=True)


def main(argv):
  del argv
  logging.set_verbosity(logging.ERROR)  # orbax logs every checkpoint step at INFO
  if not _FROM_SCRATCH.value:
    return _pretrained()
  t_start = time.perf_counter()
  out = os.path.abspath(_OUT.value)
  os.makedirs(out, exist_ok=True)
  from emdjax.sim import backends, generate, manipulation  # pylint: disable=g-import-not-at-top

  # 1. Data.
  sim_config, gen_config = _data_configs()
  data_dir = os.path.join(out, "data")
  print(f"[1/4] generating {gen_config.num_sequences} sequences of {gen_config.length} "
        f"manipulations ({sim_config.grid}x{sim_config.grid} cloth, C MuJoCo) in {data_dir}",
        flush=True)
  summary = generate.generate(data_dir, sim_config, gen_config, backend="cpu")
  print(f"      {summary['sequences']} sequences, {summary['rejected']} rejected, "
        f"{summary['wall_s']:.0f} s", flush=True)

  # 2. Train.
  exp = _experiment(_STEPS.value, _FEATURES.value, _LR.value, _SEED.value)
  run_dir = os.path.join(out, "run_C4_small")
  print(f"[2/4] training {exp.name} (features {exp.model.features}) for "
        f"{exp.train.num_steps} batches in {run_dir}", flush=True)
  result = trainer.train_on_dataset(exp, data_dir, run_dir)
  print(f"      best validation loss_s {result['best_val_loss_s']:.5f} at step "
        f"{result['best_step']}", flush=True)
  exp, params, _ = runs.load_run(run_dir)  # with the voxel config training used
  model = emd.make_model(exp.model)

  # 3. Prediction scores and figure on the test split.
  test = dataset.load(data_dir, "test")
  scores = prediction.summarize_scores(prediction.prediction_scores(
      params, test, exp.model, exp.voxel, key=rng.stream(_SEED.value, "eval")))
  print("[3/4] test prediction: " + ", ".join(
      f"{p} MSE {scores['mse'][p]['mean']:.4f} binary {scores['binary'][p]['mean']:.4f}"
      for p in prediction.PATHWAYS), flush=True)
  from emdjax.data import augment  # pylint: disable=g-import-not-at-top
  batch, _ = augment.examples(jax.device_put(test), exp.voxel, 0, 4)
  rec = jax.vmap(lambda s: model.decode(params, model.encode(params, s)))(batch.s_after)
  pred = jax.vmap(lambda s, a: model.decode(params, model.manipulate(
      params, model.encode(params, s), a)))(batch.s_before, batch.action)
  figures.prediction_rows(os.path.join(out, "predictions.png"), batch.s_before,
                          batch.s_after, np.asarray(rec), np.asarray(pred), batch.action)

  # 4. Closed-loop planning in the simulator.
  # Plans are made on the wrapped voxel view: grasps reach the cloth at their nearest
  # periodic image (reports.make_batch_step's default).
  # The simulator records the motion (every second animation frame) for one video.
  recorder = backends.RecordingSimulator(backends.make_simulator(sim_config, "cpu"),
                                         every=3 * manipulation.steps_per_frame(sim_config))
  batch_step = backends.make_batch_step_fn(recorder, strict=False,
                                          grasp_period=2 * exp.voxel.half_extent)
  all_tasks = tasks_lib.planning_tasks(test, kinds=((1, 0), (1, 1), (2, 0)),
                                       per_kind=_TASKS.value,
                                       key=rng.step_key(rng.stream(_SEED.value, "eval"), 0))
  report = {"scores": scores, "planning": {}}
  executed = {}
  print("[4/4] closed-loop planning (binary error to the goal; lower is better):", flush=True)
  for (n, i), tasks in all_tasks.items():
    kind = f"{n}-{i}"
    recorder.recorded.clear()
    res = planning.closed_loop_batch(model, params, tasks, batch_step, exp.voxel, exp.plan,
                                     rng.step_key(rng.stream(_SEED.value, "plan"), n * 10 + i))
    # The planned steps as executed (before the baselines run), task 0's, for the video.
    executed[kind] = (list(recorder.recorded), n, bool(np.any(res.moved[0])))
    nothing = planning.do_nothing(tasks, exp.voxel)
    truth = planning.execute_actions(tasks, np.asarray(tasks.actions), batch_step, exp.voxel)
    report["planning"][kind] = {"planned": planning.summarize(res),
                                "do_nothing": planning.summarize(nothing),
                                "dataset_actions": planning.summarize(truth)}
    print(f"      {kind}: planned {res.errors.mean():.4f}  do-nothing "
          f"{nothing.errors.mean():.4f}  dataset actions {truth.errors.mean():.4f}  "
          f"({len(res.errors)} tasks, {res.plan_seconds / len(res.errors):.2f} s planning "
          f"per task, {res.moved.mean():.0%} of planned actions grasped)", flush=True)
    figures.plan_rows(os.path.join(out, f"plans_{kind}.png"),
                      np.asarray(planning.observe_batch(tasks.start_vertices, exp.voxel)),
                      np.asarray(planning.observe_batch(tasks.goal_vertices, exp.voxel)), list(res.actions),
                      list(res.predicted), list(res.achieved), errors=list(res.errors))
    figures.search_progress(os.path.join(out, f"search_{kind}.png"), res.search_losses[0])
  # A first task as it was executed, moving (12 pictures per second of simulation,
  # grasped vertices in red): of the longest kind whose plan moved the cloth.
  kind = next((k for k in reversed(executed) if executed[k][2]), kind)
  recorded, n, _ = executed[kind]
  frames, held, step = render.executed_trajectory(recorded)
  render.cloth_video(os.path.join(out, f"plan_{kind}.gif"), frames,
                     [f"task {kind}: executed step {t + 1} of {n}" for t in step], held, fps=12)
  with open(os.path.join(out, "report.json"), "w") as f:
    json.dump(report, f, indent=1)
  print(f"done in {time.perf_counter() - t_start:.0f} s. Outputs in {out}: report.json, "
        f"predictions.png, plans_*.png, search_*.png, plan_{kind}.gif, run_C4_small/curves.png, "
        "data/",
        flush=True)


if __name__ == "__main__":
  _cli.run(main, _checks)
