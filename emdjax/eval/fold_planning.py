"""Planning named goals (common folds, shipped dataset tasks) closed loop, with baselines.

Goals are ``Goal``s: a start state, a goal state and the scripted actions that made
the goal (``emdjax.sim.folds.make_goals``, or a dataset task's own actions). Goals of
equal length run side by side through ``emdjax.plan.execute.closed_loop_batch``
(Algorithm 2 with any batched planner); each is scored by the binary error of the
achieved state to the goal (non-occluded voxels), beside doing nothing and the
scripted actions re-executed (the floor of the simulator's reproducibility).

Planners (``PLANNERS``): ``latent`` and ``voxel`` (iRprop-, ``planner.plan_batch``),
``cem`` and ``random`` (random shooting; ``emdjax.plan.sampling``), and ``plan_auto``
(the plan length unknown: every round searches lengths 1..rounds left with
``planner.plan_auto`` and stops a goal after executing the last step of a plan of
length 1). A planner sees a fixed batch of goals (padded by repeating the first), so
it compiles once per plan length whatever the number of goals of that length.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from emdjax import rng
from emdjax.data import config as data_config
from emdjax.data import tasks as tasks_lib
from emdjax.eval import metrics, planning
from emdjax.plan import config as plan_config_lib
from emdjax.plan import execute, planner, sampling

PLANNERS = ("latent", "voxel", "cem", "random", "plan_auto")
LABELS = {"latent": "latent", "voxel": "voxel*", "cem": "CEM", "random": "random shooting",
          "plan_auto": "plan_auto"}


class Goal(NamedTuple):
  """One planning goal.

  start: [V, 3] metres, the start state in its own frame.
  goal: [V, 3] metres, the goal in its frame (the start frame shifted by the scripted
    displacements, as a dataset task's goal).
  actions: [n, 6] the scripted actions that made the goal; n is the plan length.
  """

  start: np.ndarray
  goal: np.ndarray
  actions: np.ndarray


def check_planners(names: Sequence[str]) -> tuple[str, ...]:
  """Validates planner names (non-empty, known, distinct).

  Raises:
    ValueError: naming the unknown ones and the known planners.
  """
  names = tuple(names)
  unknown = [n for n in names if n not in PLANNERS]
  if unknown:
    raise ValueError(f"unknown planners {unknown}; known planners: {', '.join(PLANNERS)}")
  if not names or len(set(names)) != len(names):
    raise ValueError(f"planners must be a non-empty list of distinct names, got {list(names)}")
  return names


def _padded(fn: Callable, batch: int) -> Callable:
  """``fn(starts, goals, m, keys)`` run on exactly ``batch`` rows (the first repeated),
  its result cut back to the caller's rows."""
  def padded(starts, goals, m, keys):
    b = starts.shape[0]
    if b >= batch:
      return fn(starts, goals, m, keys)
    idx = np.concatenate([np.arange(b), np.zeros(batch - b, np.int64)])
    out = fn(starts[idx], goals[idx], m, keys[idx])
    return jax.tree.map(lambda x: x[:b], out)
  return padded


def planner_mode(name: str, plan_config: plan_config_lib.PlanConfig) -> str:
  """The state-matching mode planner ``name`` plans in: its own for latent and voxel,
  ``plan_config``'s for the others (as ``plan_batch_fn`` runs them)."""
  return name if name in ("latent", "voxel") else plan_config.mode


def plan_batch_fn(name: str, model, params, plan_config: plan_config_lib.PlanConfig,
                  batch: int = 1,
                  sampling_config: plan_config_lib.SamplingConfig | None = None,
                  costs: Sequence | None = None) -> Callable:
  """``(starts, goals, m, keys) -> PlanResult`` of a fixed-length planner.

  Args:
    name: "latent", "voxel", "cem" or "random".
    plan_config: the run's iRprop- settings (its mode is replaced by ``name`` for
      latent and voxel; the sampling planners take its mode and initial-plan
      distribution, ``sampling.from_plan_config``).
    batch: rows every call is padded to (one compile per plan length).
    sampling_config: overrides for cem / random (default: ``from_plan_config``).
    costs: the planning loss's terms (``emdjax.plan.costs``; default: the paper's).
  """
  if name in ("latent", "voxel"):
    pc = dataclasses.replace(plan_config, mode=planner_mode(name, plan_config))

    def fn(starts, goals, m, keys):
      return planner.plan_batch(model, params, starts, goals, m, keys, pc, costs=costs)
  elif name in ("cem", "random"):
    sc = sampling_config or sampling.from_plan_config(plan_config, name)
    sc = dataclasses.replace(sc, method=name)

    def fn(starts, goals, m, keys):
      return sampling.sample_plan_batch(model, params, starts, goals, m, keys, sc, costs=costs)
  else:
    raise ValueError(f"plan_batch_fn takes a fixed-length planner {PLANNERS[:4]}, got {name!r}")
  return _padded(fn, batch)


class _UnknownLength:
  """``plan_auto`` inside ``execute.closed_loop_batch``: plans each goal with the
  rounds left as its longest length, and leaves a goal alone (no simulation, state
  unchanged) after the round that executed the last step of its plan."""

  def __init__(self, model, params, plan_config, num_goals: int, costs=None):
    self.model, self.params, self.config, self.costs = model, params, plan_config, costs
    self.done = np.zeros(num_goals, bool)
    self.executed = np.zeros(num_goals, np.int64)
    self.lengths = np.zeros(num_goals, np.int64)  # the last round's chosen lengths

  def plan(self, starts, goals, m, keys):
    b = starts.shape[0]
    plans = np.zeros((b, m, 6), np.float32)
    loss = np.zeros(b, np.float32)
    predicted = np.asarray(starts, np.float32).copy()
    iterations = np.zeros(b, np.int32)
    for j in np.nonzero(~self.done)[0]:
      r = planner.plan_auto(self.model, self.params, starts[j], goals[j], m, keys[j],
                            self.config, costs=self.costs)
      k = int(r.length)
      self.lengths[j] = k
      plans[j, :k] = np.asarray(r.plan[:k])
      loss[j], iterations[j] = float(r.loss), int(r.iterations)
      predicted[j] = np.asarray(r.predicted)
    return planner.PlanResult(plan=plans, loss=loss, predicted=predicted, losses=None,
                              instance_plans=None, instance_losses=None,
                              iterations=iterations)

  def wrap(self, batch_step):
    def step(states, actions):
      active = ~self.done
      out = np.array(states, np.float32)
      if np.any(active):
        out[active] = np.asarray(batch_step(states[active], actions[active]), np.float32)
      self.executed += active
      self.done |= active & (self.lengths == 1)
      return out
    return step


@dataclasses.dataclass
class GoalResult:
  """One goal planned by one planner, and its baselines."""

  name: str
  steps: int  # the scripted plan length
  error: float  # binary error of the executed plan's outcome to the goal
  nothing: float  # the start state's error (do nothing)
  scripted: float  # the scripted actions re-executed (the floor)
  executed_steps: int  # actions executed (plan_auto may stop early)
  actions: np.ndarray  # [steps or max_steps, 6] executed (zeros after a plan_auto stop)
  predicted: np.ndarray  # [X, Y, Z] the first round's prediction of its whole plan
  achieved: np.ndarray  # [X, Y, Z] voxels of the executed outcome
  achieved_vertices: np.ndarray  # [V, 3] the executed outcome
  plan_seconds: float  # this goal's share of its group's planning time
  # (call, row) of each executed step: the index of the ``batch_step`` call (counted
  # from 0 over one ``evaluate``) and this goal's row in that call's batch, e.g. to
  # pick its frames from a ``backends.RecordingSimulator``.
  calls: tuple[tuple[int, int], ...] = ()


def _stack(goals: Sequence[Goal], scripted: bool = True) -> tasks_lib.Tasks:
  """Goals as ``Tasks``; ``scripted=False``: zero actions of the longest length (goals
  of several lengths side by side, whose scripted actions are not used)."""
  n = max(len(g.actions) for g in goals)
  actions = (np.stack([g.actions for g in goals]) if scripted else np.zeros((len(goals), n, 6)))
  return tasks_lib.Tasks(start_vertices=np.stack([g.start for g in goals]).astype(np.float32),
                         goal_vertices=np.stack([g.goal for g in goals]).astype(np.float32),
                         actions=np.asarray(actions, np.float32),
                         seq_index=np.zeros(len(goals), np.int32))


def check_goals(goals: dict[str, Goal], num_vertices: int | None = None) -> None:
  """Raises ValueError naming a goal whose arrays do not fit (``[V, 3]`` start and goal
  of one vertex count, ``[n >= 1, 6]`` finite actions)."""
  if not goals:
    raise ValueError("no goals to plan")
  for name, g in goals.items():
    s, t, a = (np.asarray(x) for x in g)
    v = num_vertices or s.shape[0]
    if s.shape != (v, 3) or t.shape != (v, 3):
      raise ValueError(f"goal {name!r}: start and goal must be [{v}, 3], got {s.shape} "
                       f"and {t.shape}")
    if a.ndim != 2 or a.shape[1] != 6 or a.shape[0] < 1 or not np.all(np.isfinite(a)):
      raise ValueError(f"goal {name!r}: actions must be finite [n >= 1, 6], got {a.shape}")


def evaluate(model, params, voxel_config: data_config.VoxelConfig,
             plan_config: plan_config_lib.PlanConfig, goals: dict[str, Goal], batch_step,
             planner_name: str, key: jax.Array, *, max_steps: int | None = None,
             sampling_config: plan_config_lib.SamplingConfig | None = None,
             scripted_step=None, scripted: dict[str, float] | None = None,
             pad_to: int = 1, costs: Sequence | None = None) -> dict[str, GoalResult]:
  """Plans every goal closed loop with one planner and scores it beside the baselines.

  Args:
    model, params: the trained EM*D net.
    voxel_config: what the net sees (the run's).
    plan_config: the run's planner settings (``PlanConfig``).
    goals: ``{name: Goal}``.
    batch_step: ``(vertices [B, V, 3], actions [B, 6]) -> [B, V, 3]`` next frames, e.g.
      ``backends.make_batch_step_fn(sim, strict=False, grasp_period=2 * half_extent)``.
    planner_name: one of ``PLANNERS``.
    key: planning key; goals of length n plan with ``fold_in(key, n)`` (``plan_auto``:
      ``fold_in(key, 0)``), so a goal's plan depends on the goals of its length.
    max_steps: ``plan_auto`` only: the most steps a plan may take (default: the longest
      scripted plan).
    sampling_config: cem / random settings (default ``sampling.from_plan_config``).
    scripted_step: the batched step that re-executes the scripted actions (default
      ``batch_step``). ``GoalResult.calls`` count the planned steps' calls only: with a
      recording ``batch_step``, pass another step here to keep its recordings aligned.
    scripted: known floors ``{name: error}`` (``scripted_errors`` measured before, e.g.
      shipped with a model); the goals not in it are re-executed.
    pad_to: the planner's batch is at least this (goals of one length share one
      program per length with other ``evaluate`` calls padded alike).
    costs: the planning loss's terms for this planner (default: the paper's; e.g.
      ``reports.planning_costs(mode, voxel_config, grasp_on_cloth=10)``).

  Returns:
    ``{name: GoalResult}`` in the order of ``goals``.
  """
  check_goals(goals)
  (planner_name,) = check_planners([planner_name])
  scripted_step = scripted_step or batch_step
  calls: list[np.ndarray] = []  # per batch_step call: the rows' goal indices in the group

  def counted(rows):
    def step(states, actions):
      calls.append(np.asarray(rows))
      return batch_step(states, actions)
    return step

  score_config = dataclasses.replace(voxel_config, occlusion=False)
  observe = functools.partial(planning.observe_batch, voxel_config=voxel_config)
  lengths = {name: int(np.asarray(g.actions).shape[0]) for name, g in goals.items()}
  if planner_name == "plan_auto":
    n_max = max(lengths.values()) if max_steps is None else int(max_steps)
    if n_max < 1:
      raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    groups = [(n_max, list(goals))]
  else:
    groups = [(n, [k for k in goals if lengths[k] == n]) for n in sorted(set(lengths.values()))]
  batch = max([pad_to] + [len(names) for _, names in groups])
  out: dict[str, GoalResult] = {}
  for n, names in groups:
    tasks = _stack([goals[k] for k in names], scripted=planner_name != "plan_auto")
    goal_in = observe(jnp.asarray(tasks.goal_vertices))
    first_call = len(calls)
    if planner_name == "plan_auto":
      auto = _UnknownLength(model, params, plan_config, len(names), costs)
      fn, group_key = auto.plan, jax.random.fold_in(key, 0)
      step = auto.wrap(lambda x, a: counted(np.nonzero(~auto.done)[0])(x, a))
    else:
      fn = plan_batch_fn(planner_name, model, params, plan_config, batch, sampling_config,
                         costs)
      step, group_key = counted(np.arange(len(names))), jax.random.fold_in(key, n)
    run = execute.closed_loop_batch(fn, tasks.start_vertices, goal_in, n, group_key, step,
                                    observe)
    achieved = np.asarray(planning.observe_batch(jnp.asarray(run.vertices), score_config))
    goal_voxels = np.asarray(planning.observe_batch(jnp.asarray(tasks.goal_vertices),
                                                    score_config))
    errors = np.asarray(jax.vmap(metrics.binary_error)(achieved, goal_voxels), np.float64)
    nothing = planning.do_nothing(tasks, voxel_config).errors
    known = dict(scripted or {})
    todo = {k: goals[k] for k in names if k not in known}
    known.update(scripted_errors(todo, scripted_step, voxel_config) if todo else {})
    executed = auto.executed if planner_name == "plan_auto" else np.full(len(names), n)
    group_calls = list(enumerate(calls))[first_call:]
    for j, name in enumerate(names):
      out[name] = GoalResult(
          name=name, steps=lengths[name], error=float(errors[j]), nothing=float(nothing[j]),
          scripted=float(known[name]), executed_steps=int(executed[j]),
          actions=np.asarray(run.actions[j]), predicted=np.asarray(run.predicted[j, 0]),
          achieved=achieved[j], achieved_vertices=np.asarray(run.vertices[j]),
          plan_seconds=float(np.sum(run.plan_seconds)) / len(names),
          calls=tuple((c, int(np.nonzero(rows == j)[0][0])) for c, rows in group_calls
                      if j in rows))
  return {name: out[name] for name in goals}


def scripted_errors(goals: dict[str, Goal], batch_step,
                    voxel_config: data_config.VoxelConfig) -> dict[str, float]:
  """The floor: each goal's scripted actions re-executed from its start (open loop,
  goals of one length side by side), binary error to the goal (non-occluded voxels)."""
  check_goals(goals)
  out = {}
  for n in sorted({len(g.actions) for g in goals.values()}):
    names = [k for k, g in goals.items() if len(g.actions) == n]
    tasks = _stack([goals[k] for k in names])
    errors = planning.execute_actions(tasks, np.asarray(tasks.actions), batch_step,
                                      voxel_config).errors
    out.update({k: float(e) for k, e in zip(names, errors)})
  return {k: out[k] for k in goals}


def fold_goals(results, extra: dict[str, Goal] | None = None) -> dict[str, Goal]:
  """``{name: Goal}`` of executed folds (``folds.make_goals``'s ``{name: FoldResult}``),
  followed by ``extra`` goals."""
  goals = {name: Goal(r.states[0], r.states[-1], r.actions) for name, r in results.items()}
  for name, g in (extra or {}).items():
    if name in goals:
      raise ValueError(f"goal name {name!r} given twice")
    goals[name] = g
  return goals


def seed_key(seed: int) -> jax.Array:
  """The planning key of a seed (``rng.stream(seed, "plan")``)."""
  return rng.stream(seed, "plan")


# ------------------------------------------------------------------ tables, pictures


def table(results: dict[str, dict[str, GoalResult]]) -> tuple[list[str], list[list]]:
  """Header and rows of the planning table: one row per goal (and their mean), the
  baselines, then per planner its error and its ratio to doing nothing (plan_auto
  also the steps it executed).

  Args:
    results: ``{planner name: evaluate(...)}``, the same goals for every planner.
  """
  planners = list(results)
  first = results[planners[0]]
  header = ["goal", "steps", "do nothing", "scripted"]
  for p in planners:
    header += [LABELS[p], f"{LABELS[p]} / nothing"] + (["executed steps"] if p == "plan_auto"
                                                       else [])
  rows = []
  for name, base in first.items():
    row = [name, base.steps, f"{base.nothing:.4f}", f"{base.scripted:.4f}"]
    for p in planners:
      r = results[p][name]
      row += [f"{r.error:.4f}", f"{r.error / max(r.nothing, 1e-12):.2f}"]
      row += [r.executed_steps] if p == "plan_auto" else []
    rows.append(row)
  mean = lambda xs: float(np.mean(list(xs)))
  row = ["mean", "", f"{mean(r.nothing for r in first.values()):.4f}",
         f"{mean(r.scripted for r in first.values()):.4f}"]
  for p in planners:
    err = mean(r.error for r in results[p].values())
    row += [f"{err:.4f}", f"{err / max(mean(r.nothing for r in first.values()), 1e-12):.2f}"]
    row += [f"{mean(r.executed_steps for r in results[p].values()):.2f}"] if p == "plan_auto" \
        else []
  rows.append(row)
  return header, rows


def goal_rows(path: str, goals: dict[str, Goal], results: dict[str, GoalResult],
              voxel_config: data_config.VoxelConfig) -> str:
  """One row per goal, top-down voxel views: the start (with the first executed
  action), the goal, the net's prediction of the first plan's outcome, and the
  executed outcome (with its binary error); the last three rolled so that the goal
  is centred."""
  from emdjax.eval import figures  # pylint: disable=g-import-not-at-top
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  score_config = dataclasses.replace(voxel_config, occlusion=False)
  h = voxel_config.half_extent
  names = list(results)
  fig, axes = plt.subplots(len(names), 4, figsize=(6.4, 1.7 * len(names)), squeeze=False)
  for i, name in enumerate(names):
    g, r = goals[name], results[name]
    start, goal = (np.asarray(planning.observe_batch(jnp.asarray(x)[None], score_config))[0]
                   for x in (g.start, g.goal))
    # Goal, prediction and outcome share the goal's frame: rolled (the view is periodic)
    # so that the goal is centred, as the paper's Figure 6D centres its folds.
    centre = np.mean(np.asarray(g.goal)[:, :2], axis=0)
    shift = [-int(np.floor((c + h) / (2 * h) * s)) + s // 2
             for c, s in zip(centre, voxel_config.shape[:2])]
    roll = lambda v: np.roll(np.asarray(v), shift, axis=(0, 1))
    panels = [(start, "start"), (roll(goal), f"goal: {name} (centred)"),
              (roll(r.predicted), "predicted"), (roll(r.achieved), f"executed {r.error:.4f}")]
    for j, (v, title) in enumerate(panels):
      ax = axes[i, j]
      ax.imshow(figures.topdown(v), origin="lower", extent=(-h, h, -h, h), cmap="viridis",
                vmin=0.0, vmax=0.5, interpolation="nearest")
      ax.set_xticks([])
      ax.set_yticks([])
      ax.set_title(title, fontsize=7)
    a = r.actions[0]
    for k, (gx, gy) in enumerate(np.asarray(a[:4]).reshape(2, 2)):
      axes[i, 0].plot([gx], [gy], "o", color="magenta" if k == 0 else "red", markersize=3)
      axes[i, 0].arrow(gx, gy, a[4], a[5], color="white", width=0.005, head_width=0.05,
                       length_includes_head=True, alpha=0.8)
    axes[i, 0].set_xlim(-h, h)
    axes[i, 0].set_ylim(-h, h)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return path


def cloth_pictures(path: str, goal: Goal, result: GoalResult, name: str) -> str:
  """3D meshes of the start, the goal and the executed outcome; goal and outcome moved
  together so that the goal is centred (the paper's Figure 6D centres its folds)."""
  from emdjax.eval import render  # pylint: disable=g-import-not-at-top
  centre = np.r_[np.mean(np.asarray(goal.goal)[:, :2], axis=0), 0.0]
  states = [np.asarray(goal.start), np.asarray(goal.goal) - centre,
            np.asarray(result.achieved_vertices) - centre]
  titles = ["start", f"goal {name} (centred)", f"executed, error {result.error:.4f}"]
  return render.cloth_states(path, states, titles, [result.actions[0], None, None])


__all__ = ["Goal", "GoalResult", "LABELS", "PLANNERS", "check_goals", "check_planners",
           "cloth_pictures", "evaluate", "fold_goals", "goal_rows", "plan_batch_fn",
           "scripted_errors", "seed_key", "table"]
