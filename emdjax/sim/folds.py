"""Common folds (paper, Figures 6D and 9): named goal states made in the simulator.

Each fold starts from the flat spread cloth and is a short list of scripted
manipulations. A step is written in material points of the cloth, as a person would
say it: "take these points of the cloth and put them onto those points". A material
point is given in flat-cloth coordinates, fractions of the half size (``(1, 1)`` is
the corner at ``(+size/2, +size/2)`` of the flat cloth, ``(0, 1)`` the middle of its
+y edge) and stands for the vertex nearest to it.

Executing a step resolves it into one action of the project's format
``(g1x, g1y, g2x, g2y, dx, dy)`` in the frame of the current state
(``emdjax.sim.manipulation``): the grasp points are where the grasped material points
are now, and the shared displacement is the mean of the vectors from each grasped
point to its target point. The next state is expressed in the next frame (the paper's
coordinate shift along the displacement, ``backends.shift_to_next_frame``), and the
next step again reads where its material points are in that state. So a later step
grasps the cloth where the simulated cloth actually lies, with any ``SimConfig``
(physics defaults change the exact landing points, not the fold). ``FoldResult.actions``
holds the resolved actions: re-executed from the flat cloth they reproduce the goal
(the floor of a planning evaluation).

Folds (``FOLDS``):

* ``half_x``: in half along x (the +x edge onto the -x edge, two hands).
* ``half_y``: in half along y (the +y edge onto the -y edge, two hands).
* ``diagonal``: corner (+, +) onto corner (-, -), one hand.
* ``antidiagonal``: corner (+, -) onto corner (-, +), one hand.
* ``quarter``: ``half_x``, then the folded strip in half along y.
* ``thirds_half``: the letter fold in thirds along x (the +x third over the middle,
  then the -x third over both), then in half along y: 3 steps, six layers.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np

from emdjax.sim import backends
from emdjax.sim import cloth
from emdjax.sim import manipulation as manip
from emdjax.sim.config import SimConfig

Point = tuple[float, float]  # flat-cloth coordinates, fractions of the half size


@dataclasses.dataclass(frozen=True)
class FoldStep:
  """One manipulation: ``grasps[h]`` moves onto ``targets[h]`` (one or two hands).

  With two hands the displacement is the mean of the two grasp-to-target vectors
  (the format has one displacement for both hands).
  """

  grasps: tuple[Point, ...]
  targets: tuple[Point, ...]

  def __post_init__(self):
    if len(self.grasps) not in (1, 2) or len(self.targets) != len(self.grasps):
      raise ValueError(f"a fold step needs 1 or 2 grasps and as many targets, got "
                       f"{self.grasps} -> {self.targets}")
    for p in (*self.grasps, *self.targets):
      if len(p) != 2 or not all(np.isfinite(c) and -1.0 <= c <= 1.0 for c in p):
        raise ValueError(f"fold points are flat-cloth fractions in [-1, 1]^2, got {p}")


@dataclasses.dataclass(frozen=True)
class Fold:
  """A named common fold: its steps from the flat cloth, and what it looks like."""

  name: str
  description: str
  steps: tuple[FoldStep, ...]

  @property
  def num_steps(self) -> int:
    return len(self.steps)


_THIRD = 1.0 / 3.0

FOLDS: dict[str, Fold] = {f.name: f for f in (
    Fold("half_x", "in half along x: the +x edge onto the -x edge",
         (FoldStep(((1, 1), (1, -1)), ((-1, 1), (-1, -1))),)),
    Fold("half_y", "in half along y: the +y edge onto the -y edge",
         (FoldStep(((1, 1), (-1, 1)), ((1, -1), (-1, -1))),)),
    Fold("diagonal", "along the diagonal: corner (+, +) onto corner (-, -)",
         (FoldStep(((1, 1),), ((-1, -1),)),)),
    Fold("antidiagonal", "along the antidiagonal: corner (+, -) onto corner (-, +)",
         (FoldStep(((1, -1),), ((-1, 1),)),)),
    Fold("quarter", "in half along x, then the strip in half along y",
         (FoldStep(((1, 1), (1, -1)), ((-1, 1), (-1, -1))),
          FoldStep(((1, 1), (0, 1)), ((1, -1), (0, -1))))),
    Fold("thirds_half", "in thirds along x (letter fold), then in half along y",
         (FoldStep(((1, 1), (1, -1)), ((-_THIRD, 1), (-_THIRD, -1))),
          FoldStep(((-1, 1), (-1, -1)), ((_THIRD, 1), (_THIRD, -1))),
          FoldStep(((_THIRD, 1), (-_THIRD, 1)), ((_THIRD, -1), (-_THIRD, -1))))),
)}


def names() -> tuple[str, ...]:
  """The known fold names, in definition order."""
  return tuple(FOLDS)


def get(name: str) -> Fold:
  """The fold called ``name``.

  Raises:
    ValueError: naming the known folds, for an unknown name.
  """
  if name not in FOLDS:
    raise ValueError(f"unknown fold {name!r}; known folds: {', '.join(FOLDS)}")
  return FOLDS[name]


def check_names(fold_names: Sequence[str]) -> tuple[str, ...]:
  """Validates a list of fold names (non-empty, known, distinct) before any work.

  Raises:
    ValueError: naming the unknown ones and the known folds, or the repeated ones.
  """
  fold_names = tuple(fold_names)
  unknown = [n for n in fold_names if n not in FOLDS]
  if unknown:
    raise ValueError(f"unknown folds {unknown}; known folds: {', '.join(FOLDS)}")
  if not fold_names or len(set(fold_names)) != len(fold_names):
    raise ValueError(f"fold names must be a non-empty list of distinct names, got "
                     f"{list(fold_names)}")
  return fold_names


def vertex_of(point: Point, config: SimConfig) -> int:
  """The vertex index nearest to a flat-cloth point (``ix * grid + iy``)."""
  ix, iy = (int(np.clip(np.rint((c + 1.0) / 2.0 * (config.grid - 1)), 0, config.grid - 1))
            for c in point)
  return ix * config.grid + iy


def resolve_step(step: FoldStep, vertices: np.ndarray, config: SimConfig) -> np.ndarray:
  """The action ``[6]`` of ``step`` from the state ``vertices`` [V, 3] (its frame).

  Grasp points are the current xy of the grasped material points (``g2 == g1`` for
  one hand); the displacement is the mean grasp-to-target vector.
  """
  xy = np.asarray(vertices, np.float64)[:, :2]
  grasp = np.stack([xy[vertex_of(p, config)] for p in step.grasps])
  target = np.stack([xy[vertex_of(p, config)] for p in step.targets])
  g2 = grasp[1] if len(grasp) == 2 else grasp[0]
  return np.concatenate([grasp[0], g2, np.mean(target - grasp, axis=0)])


class FoldResult(NamedTuple):
  """One executed fold.

  states: [n + 1, V, 3] float32 metres; ``states[0]`` the flat cloth, ``states[t]``
    after step ``t`` in its own frame (shifted by each displacement), ``states[n]``
    the goal.
  actions: [n, 6] float32, step ``t``'s action in the frame of ``states[t]``.
  """

  states: np.ndarray
  actions: np.ndarray

  @property
  def goal(self) -> np.ndarray:
    """[V, 3] the folded goal state."""
    return self.states[-1]


def make_goals(fold_names: Sequence[str], config: SimConfig,
               simulator: backends.Simulator | None = None) -> dict[str, FoldResult]:
  """Executes the named folds from the flat cloth; step ``t`` of every fold that has
  one runs in one batched simulator call.

  Args:
    fold_names: names from ``FOLDS`` (``names()``).
    config: the cloth and motion parameters (those of the dataset a model learned).
    simulator: a batched simulator of ``config`` (default:
      ``backends.make_simulator(config, "cpu")``, C MuJoCo).

  Returns:
    ``{name: FoldResult}`` in the order of ``fold_names``.

  Raises:
    ValueError: an unknown name (listing the known ones), or a simulator of another
      ``SimConfig``.
    RuntimeError: a step's simulation diverged, or a grasp found no cloth.
  """
  fold_names = check_names(fold_names)
  if simulator is None:
    simulator = backends.make_simulator(config, "cpu")
  elif getattr(simulator, "config", config) != config:
    raise ValueError("the simulator was made for another SimConfig than config")
  step = backends.make_batch_step_fn(simulator, strict=True)
  folds = [FOLDS[n] for n in fold_names]
  flat = cloth.flat_vertices(config).astype(np.float32)
  states = {f.name: [flat] for f in folds}
  actions = {f.name: [] for f in folds}
  for t in range(max(f.num_steps for f in folds)):
    todo = [f for f in folds if f.num_steps > t]
    x = np.stack([states[f.name][-1] for f in todo])
    a = np.stack([resolve_step(f.steps[t], xs, config) for f, xs in zip(todo, x)])
    try:
      nxt = step(x, a)
    except RuntimeError as e:
      raise RuntimeError(f"fold step {t + 1} of {[f.name for f in todo]}: {e} (a cloth "
                         f"too coarse for folding onto itself, or unstable physics)") from e
    still = np.nonzero(np.all(nxt == x, axis=(1, 2)))[0]
    if still.size:
      raise RuntimeError(f"fold step {t + 1} grasped no cloth in "
                         f"{[todo[i].name for i in still]}")
    for f, xs, ac in zip(todo, nxt, a):
      states[f.name].append(np.asarray(xs, np.float32))
      actions[f.name].append(ac.astype(np.float32))
  return {f.name: FoldResult(np.stack(states[f.name]), np.stack(actions[f.name]))
          for f in folds}


def make_goal(name: str, config: SimConfig,
              simulator: backends.Simulator | None = None) -> FoldResult:
  """``make_goals`` of one fold."""
  return make_goals([name], config, simulator)[name]


__all__ = ["FOLDS", "Fold", "FoldResult", "FoldStep", "check_names", "get", "make_goal",
           "make_goals", "names", "resolve_step", "vertex_of"]
