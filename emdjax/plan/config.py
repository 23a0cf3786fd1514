"""Configuration of the planner (paper, Planning Algorithm)."""

from __future__ import annotations

import dataclasses
import re
from typing import NamedTuple

from emdjax import _validate as v


@dataclasses.dataclass(frozen=True)
class PlanConfig:
  """iRprop- search through EM^nD. Defaults: the paper's values, except the fields
  marked "beyond the paper" (``clip_actions`` is on by default: ``False`` gives the
  paper's unconstrained search)."""

  mode: str = "latent"  # "latent" (Figure 4B) or "voxel" (Figure 4A, the paper's *)
  num_instances: int = 10
  max_iterations: int = 100
  patience: int = 25  # stop once every instance has been stagnant this long
  # Beyond the paper (0: its rule, where any lower loss resets the stagnation count):
  # an iteration resets an instance's count only when it lowers the loss by more than
  # this fraction below the loss of the instance's last reset (as Keras'
  # EarlyStopping(min_delta) does, relatively). The best plan is still kept at every
  # lower loss; this only moves the stop, the lever on single-plan latency.
  stall_rtol: float = 0.0
  eta_plus: float = 1.5
  eta_minus: float = 0.33
  step_init: float = 0.1
  step_min: float = 1e-10
  step_max: float = 0.1
  # Random initial plans follow the data's action distribution.
  grasp_range: float = 0.7  # grasp points uniform in [-r, r]^2
  max_displacement: float = 1.4  # displacement uniform in [-d, d]^2
  # Each initial manipulation is one-handed (g2 = g1, the dataset's encoding) with this
  # probability, as in the data (paper, Data Generation: equal probability).
  one_hand_prob: float = 0.5
  length_penalty: float = 0.0  # per-step penalty of plan_auto
  # Beyond the paper (which lets the search move every coordinate freely): after each
  # iRprop- update, grasp coordinates are clipped to [-grasp_bound, grasp_bound] (the
  # voxel viewport's half extent: the network never sees a grasp outside it) and
  # displacements to [-max_displacement, max_displacement] (the data's range), so the
  # search cannot wander into actions the model never saw (a barely trained model's
  # plans otherwise reach grasps metres off the cloth). False: the paper's search.
  clip_actions: bool = True
  grasp_bound: float = 1.0
  # Closed loop only (Algorithm 2; beyond the paper, which replans from random plans
  # every round): each replanning round starts one search instance from the
  # unexecuted rest of the previous round's plan (``plan_batch(warm_plans=)``); the
  # other instances draw as usual, so the search can still leave it.
  warm_start: bool = False

  def __post_init__(self):
    v.one_of(self, "mode", ("latent", "voxel"))
    v.one_of(self, "clip_actions", (True, False))
    v.one_of(self, "warm_start", (True, False))
    for f in ("num_instances", "max_iterations", "patience"):
      v.integer_at_least(self, f, 1)
    v.positive(self, "eta_plus", "eta_minus", "step_init", "step_min", "step_max",
               "grasp_range", "max_displacement", "grasp_bound")
    v.non_negative(self, "length_penalty")
    v.non_negative(self, "stall_rtol")
    if self.stall_rtol >= 1:
      raise ValueError(f"PlanConfig.stall_rtol must be < 1, got {self.stall_rtol}")
    v.not_above(self, "grasp_range", "grasp_bound",
                "initial plans would start outside the clipped domain")
    v.in_range(self, "one_hand_prob", 0.0, 1.0)
    if self.eta_plus < 1:
      raise ValueError(f"PlanConfig.eta_plus must be >= 1, got {self.eta_plus}")
    if self.eta_minus >= 1:
      raise ValueError(f"PlanConfig.eta_minus must be < 1, got {self.eta_minus}")
    v.not_above(self, "step_min", "step_max")
    if not self.step_min <= self.step_init <= self.step_max:
      raise ValueError(f"PlanConfig.step_init ({self.step_init}) must lie in "
                       f"[step_min, step_max] = [{self.step_min}, {self.step_max}]")


class Budget(NamedTuple):
  """A parsed search budget (``parse_budget``); ``None``: keep the config's value."""

  instances: int
  iterations: int
  patience: int | None = None
  stall_rtol: float | None = None


_BUDGET_RE = re.compile(r"^(\d+)x(\d+)(?:p(\d+))?(?:r([0-9.]+(?:e-?\d+)?))?$")
_BUDGET_HELP = ("a search budget is INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL], e.g. "
                "10x100 (the paper's) or 10x100p10r0.01")


def parse_budget(spec: str) -> Budget:
  """``"IxT[pP][rR]"`` -> ``Budget``: ``I`` search instances x at most ``T`` iterations,
  optionally stopping after ``P`` stagnant iterations (``PlanConfig.patience``) with
  relative tolerance ``R`` (``PlanConfig.stall_rtol``). ``"10x100"`` is the paper's.

  Raises:
    ValueError: naming the spec, when it does not parse or a number is out of range.
  """
  m = _BUDGET_RE.match(str(spec).strip().lower())
  if m is None:
    raise ValueError(f"{_BUDGET_HELP}, got {spec!r}")
  try:
    rtol = None if m.group(4) is None else float(m.group(4))
  except ValueError:
    raise ValueError(f"{_BUDGET_HELP}, got {spec!r}") from None
  b = Budget(int(m.group(1)), int(m.group(2)),
             None if m.group(3) is None else int(m.group(3)), rtol)
  if b.instances < 1 or b.iterations < 1 or (b.patience is not None and b.patience < 1):
    raise ValueError(f"a search budget needs >= 1 instance, iteration and patience, got "
                     f"{spec!r}")
  if rtol is not None and not 0.0 <= rtol < 1.0:
    raise ValueError(f"a search budget's stall tolerance must lie in [0, 1), got {spec!r}")
  return b


def with_budget(config: "PlanConfig", spec: str) -> "PlanConfig":
  """``config`` with the instances, iterations and (where given) patience and stall
  tolerance of budget ``spec`` (``parse_budget``)."""
  b = parse_budget(spec)
  changes = dict(num_instances=b.instances, max_iterations=b.iterations)
  if b.patience is not None:
    changes["patience"] = b.patience
  if b.stall_rtol is not None:
    changes["stall_rtol"] = b.stall_rtol
  return dataclasses.replace(config, **changes)


def format_budget(budget: Budget) -> str:
  """The canonical spec of a parsed ``budget`` (``parse_budget`` inverts it)."""
  name = f"{budget.instances}x{budget.iterations}"
  if budget.patience is not None:
    name += f"p{budget.patience}"
  if budget.stall_rtol is not None:
    name += f"r{budget.stall_rtol:g}"
  return name


def budget_name(config: "PlanConfig") -> str:
  """The budget spec of ``config``: ``"IxT"``, plus ``pP`` / ``rR`` where its patience
  or stall tolerance differ from the paper's (25, 0); ``with_budget`` inverts it."""
  return format_budget(Budget(
      config.num_instances, config.max_iterations,
      None if config.patience == PlanConfig.patience else config.patience,
      config.stall_rtol or None))


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
  """Sampling planners through E M^n [D]: random shooting and the cross-entropy method.

  Both evaluate ``population`` plans per round for ``iterations`` rounds, so a plan
  costs ``population * iterations`` forward evaluations (no backward pass). The
  default 2000 matches the gradient planner's worst case in FLOPs: iRprop- runs 10
  instances x up to 100 iterations of forward + backward, and a backward pass of the
  input gradient costs about one forward (``emdjax.bench.flops.plan_flops``), i.e.
  2000 forward-equivalents. Round 0 draws from the same distribution as iRprop-'s initial
  plans (``grasp_range``, ``max_displacement``, ``one_hand_prob``); random shooting
  keeps drawing from it, CEM refits a diagonal Gaussian to the ``num_elites`` best
  plans of each round.
  """

  method: str = "cem"  # "cem" or "random"
  mode: str = "latent"  # the default state-matching term, as PlanConfig.mode
  population: int = 200
  iterations: int = 10
  num_elites: int = 20  # CEM: plans the Gaussian is refitted to
  smoothing: float = 0.0  # CEM: new = smoothing * old + (1 - smoothing) * elite fit
  min_std: float = 0.01  # CEM: floor of the per-coordinate standard deviation
  grasp_range: float = 0.7
  max_displacement: float = 1.4
  one_hand_prob: float = 0.5
  # CEM's Gaussian samples are clipped to the same domain as PlanConfig.clip_actions
  # (grasps in [-grasp_bound, grasp_bound], displacements in [-max_displacement,
  # max_displacement]), so both planners search the same actions.
  clip_actions: bool = True
  grasp_bound: float = 1.0
  # Plans evaluated per vectorized chunk (0: a whole round at once); bounds memory in
  # voxel mode, where every plan is decoded.
  eval_chunk: int = 0

  def __post_init__(self):
    v.one_of(self, "method", ("cem", "random"))
    v.one_of(self, "mode", ("latent", "voxel"))
    for f in ("population", "iterations", "num_elites"):
      v.integer_at_least(self, f, 1)
    v.integer_at_least(self, "eval_chunk", 0)
    v.in_range(self, "smoothing", 0.0, 1.0)
    v.in_range(self, "one_hand_prob", 0.0, 1.0)
    v.positive(self, "min_std", "grasp_range", "max_displacement", "grasp_bound")
    v.one_of(self, "clip_actions", (True, False))
    v.not_above(self, "grasp_range", "grasp_bound")
    v.not_above(self, "num_elites", "population")

  @property
  def evaluations(self) -> int:
    """Plan evaluations (forward passes of E M^n [D]) per plan search."""
    return self.population * self.iterations
