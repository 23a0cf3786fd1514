r"""Region goals (the paper's drawer): fold the cloth into a region half its size.

  python experiments/region_goal.py --data=data/default --runs=runs/C4 --backend=mjx \
      --batch_size=1 --steps=1 --out=experiments/results/region_goal

The goal is not a state but a space: a box covering one half of the flat cloth
(left, right, bottom or top; plus ``--margin`` voxels for rasterization). The
planner (iRprop- through the trained EM*D net) minimises
``outside_weight * occupancy outside the box + keep_weight * (occupancy change)^2``
(``emdjax.plan.costs.region_goal``), closed loop for ``--steps`` manipulations with
the box moved into the frame of each observed state (the frame shifts by every
grasped displacement), and the plan is executed in the dataset's simulator.
Scored by the occupied voxels outside the box (as a fraction of the start's) and
the occupancy ratio to the start (a vanished cloth would score 0 outside, so both
matter). Grasp points are kept within ``--reach`` of the start frame's centre by
the ``reach_box`` constraint cost (a finite desk and arm; off with ``--reach=0``).
Each region also gets a reference row: the scripted fold (both hands on the far
edge's corners, moved across) in the same simulator. Writes
``region_goal.md``/``.csv``/``.json`` and ``region_goal.png``.
"""

from __future__ import annotations

import dataclasses
import os
import time

from absl import flags, logging
import jax
import numpy as np

from emdjax import _cli
from emdjax import rng
from emdjax.data import voxel
from emdjax.eval import figures, reports, runs, tables
from emdjax.model import emd
from emdjax.plan import costs as costs_lib
from emdjax.plan import execute, recovery
from emdjax.sim import backends, cloth

_DATA = flags.DEFINE_string("data", None, "Dataset directory (its simulator is used).",
                            required=True)
_RUNS = flags.DEFINE_list("runs", [], "Trained run directory (the first is used).")
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "Simulator backend.")
_BATCH = flags.DEFINE_integer("batch_size", 1, "Simulator worlds per call (mjx).")
REGIONS = ("left", "right", "bottom", "top")  # the halves region_box knows

_REGIONS = flags.DEFINE_list("regions", list(REGIONS),
                             "Halves of the flat cloth to fold into.")
_STEPS = flags.DEFINE_integer("steps", 1, "Manipulations (closed loop).")
_MARGIN = flags.DEFINE_float("margin", 1.0, "Region margin around the half, in xy voxels.")
_OUTSIDE = flags.DEFINE_float("outside_weight", 1.0, "Weight of the outside-region term.")
_KEEP = flags.DEFINE_float("keep_weight", 1.0, "Weight of the keep-occupancy term.")
_REACH = flags.DEFINE_float("reach", 0.9, "Grasp points within [-reach, reach]^2 of the "
                             "start frame (a squared-hinge constraint cost; 0: off).")
_REACH_WEIGHT = flags.DEFINE_float("reach_weight", 10.0, "Weight of the reach constraint.")
_GRASP = flags.DEFINE_float(
    "grasp_on_cloth", 0.0, "Weight of the grasp-on-cloth cost (the first step's grasp "
    "points on an occupied column of the observed state; as evaluate_planning.py's flag; "
    "0: off).")
_GRASP_R = flags.DEFINE_float(
    "grasp_radius", None, "Radius of the grasp-on-cloth cost, metres from an occupied "
    "column's centre (default: half a voxel).")
_INSTANCES = flags.DEFINE_integer("num_instances", 0, "Planner instances (0: the run's).")
_ITERS = flags.DEFINE_integer("max_iterations", 0, "Planner iterations (0: the run's).")
_RECOVERY = flags.DEFINE_float("recovery_threshold", 0.0, "Replan a step more when a "
                               "step's binary prediction error exceeds this (0: off).")
_OUT = flags.DEFINE_string("out", "experiments/results/region_goal", "Output directory.")
_SEED = flags.DEFINE_integer("seed", 0, "Planning seed.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing files.")

HEADER = ["region", "box lo (m)", "box hi (m)", "steps", "outside before", "outside after",
          "outside fraction after", "occupancy ratio after", "grasped", "plan loss",
          "seconds"]


def region_box(vertices: np.ndarray, half: str, margin: float, height: float):
  """``(lo [3], hi [3])`` of one half of the cloth's xy bounding box, plus ``margin``."""
  x0, y0 = vertices[:, :2].min(0)
  x1, y1 = vertices[:, :2].max(0)
  xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
  boxes = {"left": (x0, y0, xm, y1), "right": (xm, y0, x1, y1),
           "bottom": (x0, y0, x1, ym), "top": (x0, ym, x1, y1)}
  if half not in boxes:
    raise ValueError(f"--regions: unknown region {half!r}; known: {', '.join(boxes)}")
  a, b, c, d = boxes[half]
  return (np.asarray([a - margin, b - margin, 0.0], np.float32),
          np.asarray([c + margin, d + margin, height], np.float32))


def scripted_fold(vertices: np.ndarray, half: str) -> np.ndarray:
  """The hand-made fold into ``half``: both hands on the far edge's corners, moved across."""
  x0, y0 = vertices[:, :2].min(0)
  x1, y1 = vertices[:, :2].max(0)
  w, h = x1 - x0, y1 - y0
  return np.asarray({"left": [x1, y0, x1, y1, -w, 0.0], "right": [x0, y0, x0, y1, w, 0.0],
                     "bottom": [x0, y1, x1, y1, 0.0, -h], "top": [x0, y0, x1, y0, 0.0, h]}[half],
                    np.float32)


def _tracked_step(sim):
  """A one-world step in network frames that records each state's frame origin."""
  origins = [np.zeros(2)]
  grasped = []

  def step(vertices, action):
    a = np.asarray(action, np.float64)[None]
    result = sim.simulate(np.asarray(vertices, np.float64)[None], a)
    out = backends.shift_to_next_frame(result.vertices, a, result.grasped)[0]
    if result.diverged[0]:
      logging.warning("simulation diverged; keeping the input state where non-finite")
      if not np.isfinite(out).all():
        out = np.asarray(vertices, np.float64)
    grasped.append(bool(result.grasped[0]))
    origins.append(origins[-1] + (a[0, 4:6] if result.grasped[0] else 0.0))
    return out.astype(np.float32)
  return step, origins, grasped


def _figure(path, rows):
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  from matplotlib import patches  # pylint: disable=g-import-not-at-top
  fig, axes = plt.subplots(len(rows), 3, figsize=(6.0, 2.0 * len(rows)), squeeze=False)
  for i, r in enumerate(rows):
    for j, (img, origin, title) in enumerate([
        (r["start"], np.zeros(2), "start + region"),
        (r["predicted"], np.asarray(r["planned_origin"]), "predicted (plan 1)"),
        (r["achieved"], np.asarray(r["origin"]), f"executed: {r['outside']:.3f} out")]):
      ax = axes[i, j]
      ax.imshow(figures.topdown(img), origin="lower", extent=(-1, 1, -1, 1), vmin=0,
                vmax=0.5, cmap="viridis", interpolation="nearest")
      lo = np.asarray(r["lo"][:2]) - origin
      hi = np.asarray(r["hi"][:2]) - origin
      for sx in (-2, 0, 2):  # the viewport is periodic: draw the box's wrapped copies
        for sy in (-2, 0, 2):
          ax.add_patch(patches.Rectangle(lo + [sx, sy], *(hi - lo), fill=False, color="red",
                                         lw=1.5))
      ax.set_xlim(-1, 1)
      ax.set_ylim(-1, 1)
      ax.set_xticks([])
      ax.set_yticks([])
      ax.set_title(f"{r['region']}: {title}" if j == 0 else title, fontsize=8)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)


def _outputs() -> list[str]:
  """The .md, .csv, .json and .png files this run writes."""
  return [os.path.join(_OUT.value, f"region_goal.{e}") for e in ("md", "csv", "json", "png")]


def _checks():
  if not _RUNS.value:
    _cli.refuse("--runs must name a trained run directory")
  _cli.new_outputs(_outputs(), _OVERWRITE.value)
  _cli.check(reports.check_grasp_weight, _GRASP.value, _GRASP_R.value)
  _cli.each_of("regions", _REGIONS.value, REGIONS)
  _cli.at_least(1, steps=_STEPS.value, batch_size=_BATCH.value)
  _cli.at_least(0, num_instances=_INSTANCES.value, max_iterations=_ITERS.value)
  _cli.dataset(_DATA.value, complete=False)
  _cli.trained_run(_RUNS.value[0])


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  exp, params, _ = runs.load_run(_RUNS.value[0])
  plan_config = dataclasses.replace(
      exp.plan, num_instances=_INSTANCES.value or exp.plan.num_instances,
      max_iterations=_ITERS.value or exp.plan.max_iterations)
  model = emd.make_model(exp.model)
  vc = exp.voxel
  sim_config = reports.sim_config(_DATA.value)
  sim = backends.make_simulator(sim_config, _BACKEND.value, batch_size=_BATCH.value)
  start = np.asarray(cloth.flat_vertices(sim_config), np.float32)
  start_voxels = np.asarray(voxel.observe(start, vc))
  margin = _MARGIN.value * 2 * vc.half_extent / vc.shape[0]
  key = rng.stream(_SEED.value, "plan")
  rows, records = [], []
  for k, half in enumerate(_REGIONS.value):
    lo, hi = region_box(start, half, margin, vc.height)
    step, origins, grasped = _tracked_step(sim)

    def costs_now(t, lo=lo, hi=hi, origins=origins):
      del t  # the frame of the state observed now: the origin after the last step
      o = np.concatenate([origins[-1], [0.0]]).astype(np.float32)
      terms = costs_lib.region_goal(lo - o, hi - o, vc.shape, vc.half_extent, vc.height,
                                    _OUTSIDE.value, _KEEP.value)
      if _REACH.value > 0:
        r = np.full(2, _REACH.value, np.float32)
        terms += (costs_lib.reach_box(-r - o[:2], r - o[:2], _REACH_WEIGHT.value),)
      if _GRASP.value:
        terms += (costs_lib.grasp_on_cloth(vc.shape, vc.half_extent, weight=_GRASP.value,
                                           radius=_GRASP_R.value),)
      return terms

    observe = lambda v: voxel.observe(v, vc)  # noqa: E731
    t0 = time.perf_counter()
    if _RECOVERY.value > 0:
      ex = recovery.closed_loop_with_recovery(
          model, params, start, start_voxels, _STEPS.value, jax.random.fold_in(key, k),
          plan_config, step, observe, threshold=_RECOVERY.value, max_extra=1,
          costs=costs_now).execution
    else:
      ex = execute.closed_loop(model, params, start, start_voxels, _STEPS.value,
                               jax.random.fold_in(key, k), plan_config, step, observe,
                               costs=costs_now)
    seconds = time.perf_counter() - t0
    data = costs_lib.region_data(lo, hi, vc.shape, vc.half_extent, vc.height)
    before = costs_lib.region_score(start_voxels, start_voxels, data)
    after = costs_lib.region_score(ex.achieved[-1], start_voxels, data, origin=origins[-1])
    planned_origin = np.asarray(ex.actions[:, 4:6]).sum(0)  # if every step grasps
    box = lambda x: "(" + ", ".join(f"{c:.3f}" for c in x) + ")"  # noqa: E731
    rows.append([half, box(lo), box(hi), len(ex.actions),
                 f"{before['outside']:.4f}", f"{after['outside']:.4f}",
                 f"{after['outside_fraction']:.4f}", f"{after['occupancy_ratio']:.4f}",
                 all(grasped), f"{ex.plan_losses[0]:.5f}", f"{seconds:.2f}"])
    records.append({"region": half, "lo": lo.tolist(), "hi": hi.tolist(),
                    "start": start_voxels, "predicted": ex.planned[0],
                    "planned_origin": planned_origin.tolist(),
                    "achieved": ex.achieved[-1], "origin": np.asarray(origins[-1]).tolist(),
                    "outside": after["outside"], "before": before, "after": after,
                    "actions": ex.actions.tolist(), "grasped": grasped,
                    "plan_losses": ex.plan_losses.tolist()})
    print(f"[{half}] outside {before['outside']:.3f} -> {after['outside']:.3f}, occupancy "
          f"ratio {after['occupancy_ratio']:.3f}, {seconds:.1f}s", flush=True)
    # Reference: the scripted fold, executed in the same simulator.
    ref_step, ref_origins, ref_grasped = _tracked_step(sim)
    ref_action = scripted_fold(start, half)
    ref = voxel.observe(ref_step(start, ref_action), vc)
    ref_score = costs_lib.region_score(ref, start_voxels, data, origin=ref_origins[-1])
    rows.append([f"{half} (scripted fold)", box(lo), box(hi), 1, f"{before['outside']:.4f}",
                 f"{ref_score['outside']:.4f}", f"{ref_score['outside_fraction']:.4f}",
                 f"{ref_score['occupancy_ratio']:.4f}", all(ref_grasped), "-", "-"])
    records[-1]["scripted"] = {"action": ref_action.tolist(), "after": ref_score}
  prov = tables.provenance([_SEED.value], extra={
      "dataset": os.path.abspath(_DATA.value), "simulator": _BACKEND.value,
      "run": os.path.abspath(_RUNS.value[0]),
      "weights": f"outside {_OUTSIDE.value}, keep {_KEEP.value}" +
                 (f", grasp on cloth {_GRASP.value}" if _GRASP.value else "") +
                 (f" (radius {_GRASP_R.value} m)" if _GRASP.value and
                  _GRASP_R.value is not None else "")})
  notes = ["Rows '(scripted fold)': the hand-made fold (both hands on the far edge's "
           "corners, moved across the cloth) executed in the same simulator, a reference "
           "for what the region allows.",
           "'outside': occupied voxels outside the region / the start's occupied voxels "
           "(hard box in the final state's frame); 'occupancy ratio': occupied voxels / "
           "the start's. A cloth folded into the region has outside ~0 and ratio ~1.",
           "Boxes in the start frame, metres (x, y, z)."]
  written = tables.write(_OUT.value, "region_goal", "Region goals: the cloth folded into "
                         "half its area", HEADER, rows, prov, notes=notes,
                         overwrite=_OVERWRITE.value)
  written.append(tables.write_json(
      os.path.join(_OUT.value, "region_goal.json"),
      {"provenance": prov.__dict__, "results": [
          {k: v for k, v in r.items() if k not in ("start", "predicted", "achieved")}
          for r in records]}, overwrite=_OVERWRITE.value))
  figure = _outputs()[3]
  _figure(figure, records)
  print("wrote", *map(str, written), figure)


if __name__ == "__main__":
  _cli.run(main, _checks)
