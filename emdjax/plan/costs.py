"""Pluggable planning costs: the loss a planner minimises is a weighted sum of terms.

A term is a pure function ``fn(ctx, data) -> []`` of a ``Context`` (the plan, the
predicted latent and voxels, the start and the goal) and its own traced ``data``
pytree. ``Cost(fn, weight, data)`` binds a weight and data to it; a planner gets a
tuple of them (``plan(..., costs=...)``) and minimises

  sum_k  weight_k * fn_k(ctx, data_k).

The set of terms (the functions) is static; weights and data are traced, so
changing a weight, a region or a reach box does not recompile. The paper's
state-matching loss is one term (``latent_match`` or ``voxel_match``,
``default_costs(mode)``).

Frames. Actions are in the frame of the state they are applied to, and the frame
moves by the displacement after each step (the paper's coordinate shift), so after
steps ``0..t-1`` the frame origin sits at ``o_t = d_0 + ... + d_{t-1}`` of the start
frame, and the predicted voxels after n steps are in the frame with origin ``o_n``.
Boxes given to the constraint terms and the region box are in the start frame
(the "world" of one plan); the terms move points by ``o_t`` themselves.

Terms here:
  latent_match, voxel_match: the paper's losses (mean squared error to the goal).
  outside_region: predicted occupancy outside a region box (a soft voxel mask).
  keep_occupancy: squared relative change of predicted total occupancy vs the start,
    so a region goal cannot be met by the cloth vanishing.
  reach_box: grasp points inside the robot's reach (squared hinge, metres^2).
  desk: place points (grasp + displacement) on the desk (squared hinge).
  hand_distance: the two hands at most ``max_distance`` apart (squared hinge).
  grasp_on_cloth: the first step's grasp points on an occupied column of the observed
    start state (squared hinge of the distance to the nearest one; beyond the paper).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np


class Context:
  """What a cost term sees of one candidate plan (built inside the planner's trace).

  Attributes:
    actions: [n, 6] the plan.
    steps: [n] float, 1 for the steps the plan uses, 0 for unused steps (plan_auto's
      shorter lengths).
    latent: [L] predicted latent after the used steps.
    voxels: [X, Y, Z] ``D(latent)``, decoded on first access (terms that do not
      read it cost no decoder work).
    start: [X, Y, Z] start voxels; start_latent: ``E(start)``.
    goal: [X, Y, Z] goal voxels; goal_latent: ``E(goal)``.
  """

  def __init__(self, actions, latent, start, goal, *, start_latent=None, goal_latent=None,
               decode: Callable | None = None, voxels=None, steps=None):
    self.actions = actions
    self.latent = latent
    self.start = start
    self.goal = goal
    self.start_latent = start_latent
    self.goal_latent = goal_latent
    self._decode = decode
    if voxels is not None:
      self.__dict__["voxels"] = voxels
    self.steps = (jnp.ones(actions.shape[0], actions.dtype) if steps is None
                  else jnp.asarray(steps, actions.dtype))

  @functools.cached_property
  def voxels(self) -> jax.Array:
    if self._decode is None:
      raise ValueError("this Context has neither voxels nor a decoder")
    return self._decode(self.latent)


@dataclasses.dataclass(frozen=True)
class Cost:
  """One weighted term: ``weight * fn(ctx, data)``.

  Attributes:
    fn: ``(Context, data) -> []``; static (a module-level function, so it hashes
      the same in every call and the planner compiles once per set of terms).
    weight: traced scalar.
    data: traced pytree of arrays (or None).
    name: label for reports.
  """

  fn: Callable[[Context, Any], jax.Array]
  weight: Any = 1.0
  data: Any = None
  name: str = ""

  def __post_init__(self):
    if not callable(self.fn):
      raise ValueError(f"Cost.fn must be callable (ctx, data) -> [], got "
                       f"{type(self.fn).__name__}")
    w = self.weight
    if isinstance(w, (int, float)) and not isinstance(w, bool) and not np.isfinite(w):
      raise ValueError(f"Cost.weight must be finite, got {w!r}")


def check_costs(costs, name: str = "costs") -> tuple[Cost, ...]:
  """``costs`` as a tuple of ``Cost``; raises ValueError naming ``name`` otherwise."""
  if isinstance(costs, Cost):
    costs = (costs,)
  try:
    costs = tuple(costs)
  except TypeError as e:
    raise ValueError(f"{name} must be a sequence of Cost, got {type(costs).__name__}") from e
  if not costs:
    raise ValueError(f"{name} must hold at least one Cost")
  for c in costs:
    if not isinstance(c, Cost):
      raise ValueError(f"{name} must hold Cost objects, got {type(c).__name__}")
  return costs


def split(costs: Sequence[Cost]) -> tuple[tuple[Callable, ...], tuple[Any, ...]]:
  """``(static functions, traced (weight, data) pairs)`` of the terms."""
  fns = tuple(c.fn for c in costs)
  args = tuple((jnp.asarray(c.weight, jnp.float32), c.data) for c in costs)
  return fns, args


def total(fns: Sequence[Callable], args: Sequence[Any], ctx: Context) -> jax.Array:
  """``sum_k w_k fn_k(ctx, data_k)`` as float32."""
  out = jnp.zeros((), jnp.float32)
  for fn, (weight, data) in zip(fns, args):
    out = out + weight * jnp.asarray(fn(ctx, data), jnp.float32)
  return out


def values(costs: Sequence[Cost], ctx: Context) -> dict[str, jax.Array]:
  """Each term's unweighted value, keyed by name (``fn.__name__`` when unnamed)."""
  out = {}
  for i, c in enumerate(check_costs(costs)):
    key = c.name or getattr(c.fn, "__name__", f"term{i}")
    out[key if key not in out else f"{key}_{i}"] = jnp.asarray(c.fn(ctx, c.data), jnp.float32)
  return out


# ------------------------------------------------------------ state matching


def latent_match_cost(ctx: Context, data=None) -> jax.Array:
  """``mean((latent - E(goal))^2)`` (paper, Figure 4B)."""
  del data
  return jnp.mean(jnp.square(ctx.latent - ctx.goal_latent))


def voxel_match_cost(ctx: Context, data=None) -> jax.Array:
  """``mean((D(latent) - goal)^2)`` (paper, Figure 4A)."""
  del data
  return jnp.mean(jnp.square(ctx.voxels - ctx.goal))


def latent_match(weight=1.0) -> Cost:
  """The latent state-matching term."""
  return Cost(latent_match_cost, weight, None, "latent_match")


def voxel_match(weight=1.0) -> Cost:
  """The voxel state-matching term."""
  return Cost(voxel_match_cost, weight, None, "voxel_match")


def default_costs(mode: str) -> tuple[Cost, ...]:
  """The paper's planning loss for ``mode`` ("latent" or "voxel"), weight 1."""
  if mode == "latent":
    return (latent_match(),)
  if mode == "voxel":
    return (voxel_match(),)
  raise ValueError(f"mode must be 'latent' or 'voxel', got {mode!r}")


# ------------------------------------------------------------------ frames


def frame_origins(actions: jax.Array, steps: jax.Array | None = None) -> jax.Array:
  """[n + 1, 2] origin of the frame before each step (and after the last), start frame.

  ``o_0 = 0``, ``o_{t+1} = o_t + steps_t * d_t``.
  """
  d = actions[:, 4:6]
  if steps is not None:
    d = d * steps[:, None]
  return jnp.concatenate([jnp.zeros((1, 2), d.dtype), jnp.cumsum(d, axis=0)], axis=0)


def _hinge2(x, lo, hi):
  return jnp.square(jax.nn.relu(lo - x)) + jnp.square(jax.nn.relu(x - hi))


def _box(lo, hi, size: int, name: str) -> tuple[jax.Array, jax.Array]:
  lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
  if lo.shape != (size,) or hi.shape != (size,):
    raise ValueError(f"{name} bounds must have shape [{size}], got {lo.shape} and {hi.shape}")
  if isinstance(lo, jax.core.Tracer) or isinstance(hi, jax.core.Tracer):
    return lo, hi
  if not (np.isfinite(np.asarray(lo)).all() and np.isfinite(np.asarray(hi)).all()):
    raise ValueError(f"{name} bounds must be finite, got lo={lo}, hi={hi}")
  if np.any(np.asarray(lo) > np.asarray(hi)):
    raise ValueError(f"{name} needs lo <= hi, got lo={np.asarray(lo)}, hi={np.asarray(hi)}")
  return lo, hi


# -------------------------------------------------------------- constraints


def _grasps_world(ctx: Context) -> jax.Array:
  """[n, 2 hands, 2] grasp points in the start frame."""
  n = ctx.actions.shape[0]
  origins = frame_origins(ctx.actions, ctx.steps)[:n]
  return ctx.actions[:, :4].reshape(n, 2, 2) + origins[:, None, :]


def reach_box_cost(ctx: Context, data) -> jax.Array:
  """``sum_{t, hand} steps_t * hinge^2(g_world, lo, hi)`` over both coordinates, m^2."""
  lo, hi = data
  g = _grasps_world(ctx)
  return jnp.sum(ctx.steps[:, None, None] * _hinge2(g, lo, hi))


def desk_cost(ctx: Context, data) -> jax.Array:
  """Squared hinge of the place points ``g_world + d`` (both hands) outside the desk."""
  lo, hi = data
  place = _grasps_world(ctx) + ctx.actions[:, None, 4:6]
  return jnp.sum(ctx.steps[:, None, None] * _hinge2(place, lo, hi))


def hand_distance_cost(ctx: Context, data) -> jax.Array:
  """``sum_t steps_t * relu(|g1 - g2| - max_distance)^2`` (frame-independent)."""
  max_distance, eps = data
  diff = ctx.actions[:, 0:2] - ctx.actions[:, 2:4]
  dist = jnp.sqrt(jnp.sum(jnp.square(diff), axis=-1) + eps)  # eps: smooth at g1 == g2
  return jnp.sum(ctx.steps * jnp.square(jax.nn.relu(dist - max_distance)))


def reach_box(lo, hi, weight=1.0) -> Cost:
  """Grasp points within the xy box ``[lo, hi]`` (metres, start frame).

  Args:
    lo, hi: [2] box corners.
    weight: the term's weight (per m^2 of squared violation).
  """
  return Cost(reach_box_cost, weight, _box(lo, hi, 2, "reach_box"), "reach_box")


def desk(lo, hi, weight=1.0) -> Cost:
  """Place points (grasp + displacement, both hands) within the desk ``[lo, hi]``."""
  return Cost(desk_cost, weight, _box(lo, hi, 2, "desk"), "desk")


def hand_distance(max_distance, weight=1.0, eps: float = 1e-8) -> Cost:
  """Both hands' grasp points at most ``max_distance`` metres apart."""
  if isinstance(max_distance, (int, float)) and not (np.isfinite(max_distance) and
                                                     max_distance >= 0):
    raise ValueError(f"max_distance must be a finite number >= 0, got {max_distance!r}")
  return Cost(hand_distance_cost, weight,
              (jnp.asarray(max_distance, jnp.float32), jnp.asarray(eps, jnp.float32)),
              "hand_distance")


def grasp_on_cloth_cost(ctx: Context, data) -> jax.Array:
  """``sum_hand relu(dist(g_hand, occupied) - radius)^2`` for the first step, m^2.

  ``dist`` is the xy distance from a grasp point of ``actions[0]`` (the step applied to
  the observed start, in its frame) to the nearest centre of an occupied column of
  ``ctx.start`` (some voxel of it >= 0.5), measured periodically with the viewport's
  period ``2 half_extent`` in x and y: the voxel view wraps (the paper's periodic voxel
  space), and execution moves each grasp to its periodic image nearest the cloth
  (``manipulation.unwrap_grasps``), so a grasp at one edge of the view lies on a cloth
  seen at the opposite edge. Only the first step is constrained: later steps act on
  predicted states, and closed-loop planning (Algorithm 2) replans on each observed
  state before its step is executed. A start with no occupied voxel costs 0. ``data``
  is ``(cx [X], cy [Y], radius, half_extent)`` (``grasp_on_cloth``).
  """
  cx, cy, radius, half = data
  occupied = jnp.max(ctx.start, axis=-1) >= 0.5  # [X, Y]
  g = ctx.actions[0, :4].reshape(2, 2)
  d2 = (jnp.square(_wrap(g[:, 0, None, None] - cx[None, :, None], half)) +
        jnp.square(_wrap(g[:, 1, None, None] - cy[None, None, :], half)))  # [2 hands, X, Y]
  # A finite fill, not inf: the min's gradient must stay finite when nothing is occupied.
  nearest = jnp.min(jnp.where(occupied[None], d2, 1e6), axis=(1, 2))
  dist = jnp.sqrt(nearest + 1e-12)
  cost = ctx.steps[0] * jnp.sum(jnp.square(jax.nn.relu(dist - radius)))
  return jnp.where(jnp.any(occupied), cost, 0.0)


def check_radius(radius: float, name: str = "radius") -> None:
  """Raises ValueError, naming ``name``, unless ``radius`` is a finite number >= 0."""
  if not (np.isfinite(radius) and radius >= 0):
    raise ValueError(f"{name} must be a finite number of metres >= 0, got {radius!r}")


def grasp_on_cloth(shape: tuple[int, int, int], half_extent: float = 1.0,
                   weight=1.0, radius: float | None = None) -> Cost:
  """The term ``grasp_on_cloth_cost`` for the voxel viewport ``shape``/``half_extent``.

  Args:
    shape, half_extent: the voxel viewport (``VoxelConfig`` fields).
    weight: the term's weight (per m^2 of squared violation).
    radius: metres from an occupied column's centre that count as on the cloth
      (default: half a voxel's width, the column's inscribed circle).
  """
  if len(tuple(shape)) != 3:
    raise ValueError(f"shape must be (X, Y, Z), got {shape!r}")
  if radius is None:
    radius = half_extent / shape[0]
  check_radius(radius)
  cx, cy, _ = voxel_centres(tuple(shape), half_extent, 1.0)
  return Cost(grasp_on_cloth_cost, weight,
              (jnp.asarray(cx), jnp.asarray(cy), jnp.asarray(radius, jnp.float32),
               jnp.asarray(half_extent, jnp.float32)),
              "grasp_on_cloth")


# ----------------------------------------------------------------- regions


def voxel_centres(shape: tuple[int, int, int], half_extent: float,
                  height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Voxel centre coordinates per axis (metres), as ``emdjax.data.voxel`` lays them out."""
  x = -half_extent + (np.arange(shape[0]) + 0.5) * 2 * half_extent / shape[0]
  y = -half_extent + (np.arange(shape[1]) + 0.5) * 2 * half_extent / shape[1]
  z = (np.arange(shape[2]) + 0.5) * height / shape[2]
  return x.astype(np.float32), y.astype(np.float32), z.astype(np.float32)


def _wrap(x, half_extent):
  return jnp.mod(x + half_extent, 2 * half_extent) - half_extent


def box_mask(data, origin=None, hard: bool = False) -> jax.Array:
  """[X, Y, Z] mask of a start-frame box seen from the frame with ``origin [2]``.

  The voxel at frame coordinate ``c`` lies at ``c + origin`` in the start frame
  (wrapped periodically in x, y). Soft by default: a product of per-axis logistic
  steps of width ``softness`` (smooth in ``origin``, so the planner gets a gradient
  through the moving frame); ``hard`` gives the 0/1 mask used to score.

  Args:
    data: a region's data, ``(cx, cy, cz, lo [3], hi [3], softness, half_extent)``.
    origin: [2] the frame's origin in the start frame (default 0).
    hard: 0/1 mask.
  """
  cx, cy, cz, lo, hi, softness, half = data
  o = jnp.zeros(2, jnp.float32) if origin is None else origin
  coords = (_wrap(cx + o[0], half), _wrap(cy + o[1], half), cz)
  factors = []
  for axis, c in enumerate(coords):
    if hard:
      factors.append(((c >= lo[axis]) & (c <= hi[axis])).astype(jnp.float32))
    else:
      factors.append(jax.nn.sigmoid((c - lo[axis]) / softness) *
                     jax.nn.sigmoid((hi[axis] - c) / softness))
  return factors[0][:, None, None] * factors[1][None, :, None] * factors[2][None, None, :]


def _occupancy(voxels):
  return jnp.clip(voxels, 0.0, 1.0)


def _start_total(ctx: Context):
  return jnp.maximum(jnp.sum(jnp.round(_occupancy(ctx.start))), 1.0)


def outside_region_cost(ctx: Context, data) -> jax.Array:
  """Predicted occupancy outside the region, as a fraction of the start's occupied voxels.

  The mask follows the predicted state's frame (origin ``o_n``, see ``frame_origins``).
  """
  origin = frame_origins(ctx.actions, ctx.steps)[-1]
  mask = box_mask(data, origin)
  return jnp.sum(_occupancy(ctx.voxels) * (1.0 - mask)) / _start_total(ctx)


def keep_occupancy_cost(ctx: Context, data=None) -> jax.Array:
  """``(sum clip(D(latent), 0, 1) / sum round(start) - 1)^2``: the cloth must not vanish."""
  del data
  return jnp.square(jnp.sum(_occupancy(ctx.voxels)) / _start_total(ctx) - 1.0)


def region_data(lo, hi, shape: tuple[int, int, int], half_extent: float = 1.0,
                height: float = 0.25, softness: float | None = None):
  """The traced data of a region box ``[lo, hi]`` (3-vectors, metres, start frame).

  Args:
    lo, hi: [3] box corners; z in [0, height].
    shape, half_extent, height: the voxel viewport (``VoxelConfig`` fields).
    softness: width of the mask's soft edges (default: half an xy voxel).
  """
  if softness is None:
    softness = half_extent / shape[0]
  if not (np.isfinite(softness) and softness > 0):
    raise ValueError(f"softness must be a finite number > 0, got {softness!r}")
  lo, hi = _box(lo, hi, 3, "region")
  cx, cy, cz = voxel_centres(tuple(shape), half_extent, height)
  return (jnp.asarray(cx), jnp.asarray(cy), jnp.asarray(cz), lo, hi,
          jnp.asarray(softness, jnp.float32), jnp.asarray(half_extent, jnp.float32))


def outside_region(lo, hi, shape, half_extent: float = 1.0, height: float = 0.25,
                   weight=1.0, softness: float | None = None) -> Cost:
  """The term ``outside_region_cost`` for a start-frame box ``[lo, hi]``."""
  return Cost(outside_region_cost, weight,
              region_data(lo, hi, shape, half_extent, height, softness), "outside_region")


def keep_occupancy(weight=1.0) -> Cost:
  """The term ``keep_occupancy_cost``."""
  return Cost(keep_occupancy_cost, weight, None, "keep_occupancy")


def region_goal(lo, hi, shape, half_extent: float = 1.0, height: float = 0.25,
                outside_weight=1.0, keep_weight=1.0,
                softness: float | None = None) -> tuple[Cost, ...]:
  """A region goal (the paper's drawer): occupancy outside the box, plus keep-occupancy."""
  return (outside_region(lo, hi, shape, half_extent, height, outside_weight, softness),
          keep_occupancy(keep_weight))


def region_score(voxels, start_voxels, data, origin=None) -> dict[str, float]:
  """Hard scores of an achieved state: fraction outside the region, occupancy ratio.

  Args:
    voxels: [X, Y, Z] achieved (binary) voxels, in the frame with ``origin``.
    start_voxels: [X, Y, Z] the start state.
    data: ``region_data(...)``.
    origin: [2] the achieved state's frame origin in the start frame.

  Returns:
    ``{"outside": occupied voxels outside / start's occupied voxels,
    "outside_fraction": occupied outside / occupied, "occupancy_ratio": occupied /
    start's occupied}``.
  """
  v = np.round(np.clip(np.asarray(voxels, np.float32), 0, 1))
  s = max(float(np.round(np.clip(np.asarray(start_voxels, np.float32), 0, 1)).sum()), 1.0)
  o = None if origin is None else jnp.asarray(origin, jnp.float32)
  mask = np.asarray(box_mask(data, o, hard=True))
  outside = float((v * (1 - mask)).sum())
  return {"outside": outside / s, "outside_fraction": outside / max(float(v.sum()), 1.0),
          "occupancy_ratio": float(v.sum()) / s}
