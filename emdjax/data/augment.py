"""Augmentation and the training batch sampler (paper, Data Augmentation, Training).

Geometry. A state's vertices are stored in the network's frame of that state, and
the state after a manipulation is stored in the frame shifted by its displacement
``d``: ``p_after_stored = p_after - d`` (paper, Data Generation). Rotation and
mirroring ``T`` (a linear map of xy about the frame's origin, z kept) are applied to
BOTH states, each about the origin of its own frame, and to the grasp points and the
displacement. This is consistent: the augmented scene is ``T p_before``,
``T p_after``, with displacement ``T d``, so its after state in its own shifted frame
is ``T p_after - T d = T (p_after - d) = T p_after_stored``, because ``T`` is linear
(the shift vector rotates with the displacement). The same holds step by step along
a whole sequence, which ``emdjax.data.tasks`` uses. The physics is invariant under
``T`` (isotropic cloth, vertical gravity, flat floor), so the augmented example is a
valid example.

``T = R(angle) @ M`` with ``M = diag(1, -1)`` (mirror in the x axis) when ``mirror``,
else the identity: a uniform angle and a fair mirror coin cover all of O(2)
uniformly.

Failure-to-grasp examples: the grasp points are replaced by uniform points of the
viewport ``[-1, 1]^2`` with no point of the (subdivided) mesh of the state before
within ``AugmentConfig.off_cloth_radius`` in xy, periodically in the viewport (so
they are off the cloth both physically and in the wrapped voxel view); a one-handed
example keeps ``g2 == g1``. The displacement is kept, the outcome is a copy of the
state before, and there is no frame shift.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from emdjax import perf as perf_lib
from emdjax.data import config as config_lib
from emdjax.data import voxel

if TYPE_CHECKING:
  from emdjax.data import dataset


class Batch(NamedTuple):
  """A batch of manipulation examples ``(s_i, m_i, s_i+1)`` as the network takes them.

  s_before: [B, 32, 32, 16] float32 0/1 voxels of the state before.
  action: [B, 6] float32 ``(g1x, g1y, g2x, g2y, dx, dy)`` metres, frame of s_before.
  s_after: [B, 32, 32, 16] float32 0/1 voxels of the outcome, in the frame shifted by
    ``(dx, dy)`` (unshifted, a copy of s_before, for failure-to-grasp examples).
  """

  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


# --------------------------------------------------------------------------- geometry


def transform_xy(points: jax.typing.ArrayLike, angle: jax.typing.ArrayLike,
                 mirror: jax.typing.ArrayLike) -> jax.Array:
  """Mirrors (y -> -y, if ``mirror``) then rotates by ``angle`` the xy of points.

  Args:
    points: [..., D] with D >= 2 (e.g. [V, 3] vertices, NumPy or JAX); coordinates
      after the first two (z) are kept.
    angle: radians, counter-clockwise (may be traced): a scalar, or an array that
      broadcasts against ``points[..., 0]`` (one angle per state of a stack).
    mirror: bool, a scalar or broadcasting like ``angle``.

  Returns:
    [..., D] float array of the same dtype.
  """
  points = jnp.asarray(points)
  if points.ndim < 1 or points.shape[-1] < 2:
    raise ValueError(f"points must have shape [..., D >= 2], got {points.shape}")
  angle = jnp.asarray(angle, points.dtype)
  x = points[..., 0]
  y = jnp.where(mirror, -points[..., 1], points[..., 1])
  c, s = jnp.cos(angle), jnp.sin(angle)
  xy = jnp.stack([c * x - s * y, s * x + c * y], axis=-1)
  return jnp.concatenate([xy, points[..., 2:]], axis=-1)


def transform_action(action: jax.typing.ArrayLike, angle: jax.typing.ArrayLike,
                     mirror: jax.typing.ArrayLike) -> jax.Array:
  """Applies ``transform_xy`` to both grasp points and the displacement.

  Args:
    action: [..., 6] ``(g1x, g1y, g2x, g2y, dx, dy)``.
    angle: radians, a scalar or an array broadcasting against ``action[..., 0]``
      (e.g. [K, 1] for actions [K, n, 6]).
    mirror: bool, likewise.

  Returns:
    [..., 6]; ``g2 == g1`` stays so.
  """
  action = jnp.asarray(action)
  if action.ndim < 1 or action.shape[-1] != 6:
    raise ValueError(f"action must have shape [..., 6], got {action.shape}")
  pairs = action.reshape(action.shape[:-1] + (3, 2))
  angle, mirror = jnp.asarray(angle), jnp.asarray(mirror)
  # A per-action angle [...] applies to all three pairs of its action.
  return transform_xy(pairs, angle[..., None], mirror[..., None]).reshape(action.shape)


def rotate_mirror(vertices: jax.typing.ArrayLike, action: jax.typing.ArrayLike,
                  angle: jax.typing.ArrayLike,
                  mirror: jax.typing.ArrayLike) -> tuple[jax.Array, jax.Array]:
  """The same rotation and mirroring of states and actions (module docstring).

  Each state is transformed about the origin of its own frame; by linearity this
  commutes with the frame shift, so ``vertices`` may hold a state before and after,
  or a whole sequence ``[L + 1, V, 3]`` with its actions ``[L, 6]``.

  Args:
    vertices: [..., 3] metres.
    action: [..., 6].
    angle: scalar radians.
    mirror: scalar bool.

  Returns:
    ``(vertices, action)`` transformed, same shapes.
  """
  return transform_xy(vertices, angle, mirror), transform_action(action, angle, mirror)


def swap_grasps(action: jax.typing.ArrayLike) -> jax.Array:
  """Exchanges the two grasp points: ``(g2, g1, d)``; the outcome is unchanged.

  Args:
    action: [..., 6].

  Returns:
    [..., 6].
  """
  action = jnp.asarray(action)
  if action.ndim < 1 or action.shape[-1] != 6:
    raise ValueError(f"action must have shape [..., 6], got {action.shape}")
  return jnp.concatenate([action[..., 2:4], action[..., 0:2], action[..., 4:]], axis=-1)


def augment_example(key: jax.Array, before: jax.typing.ArrayLike,
                    action: jax.typing.ArrayLike, after: jax.typing.ArrayLike,
                    config: config_lib.AugmentConfig
                    ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Random rotation, mirroring and grasp swap of one example, as ``config`` enables.

  Args:
    key: PRNG key.
    before: [V, 3] state before, its own frame.
    action: [6].
    after: [V, 3] state after, its own (shifted) frame.
    config: which augmentations are on (static).

  Returns:
    ``(before, action, after)`` augmented.
  """
  before, action, after = jnp.asarray(before), jnp.asarray(action), jnp.asarray(after)
  k_angle, k_mirror, k_swap = jax.random.split(key, 3)
  if config.rotate or config.mirror:
    angle = (jax.random.uniform(k_angle, (), maxval=2 * math.pi) if config.rotate
             else jnp.zeros(()))
    mirror = jax.random.bernoulli(k_mirror) if config.mirror else jnp.array(False)
    states, action = rotate_mirror(jnp.stack([before, after]), action, angle, mirror)
    before, after = states[0], states[1]
  if config.swap:
    action = jnp.where(jax.random.bernoulli(k_swap), swap_grasps(action), action)
  return before, action, after


def off_cloth_point(key: jax.Array, vertices: jax.typing.ArrayLike,
                    voxel_config: config_lib.VoxelConfig,
                    augment_config: config_lib.AugmentConfig, *,
                    perf: perf_lib.PerfConfig | None = None) -> jax.Array:
  """A uniform point of the viewport off the cloth (module docstring).

  Args:
    key: PRNG key.
    vertices: [V, 3] metres, the state's frame.
    voxel_config: viewport and mesh subdivision (static).
    augment_config: ``off_cloth_radius``, ``num_candidates`` (static).
    perf: its ``candidate_search`` (static; None: ``perf.resolve()``).

  Returns:
    [2] metres. The first of ``num_candidates`` uniform candidates that is off the
    cloth; if none is (probability < 1e-7), the one farthest from the cloth (the
    first of equals). ``candidate_search`` changes how, not which.
  """
  h = voxel_config.half_extent
  points = voxel.mesh_points(vertices, voxel_config.subdivide)[:, :2]
  points = (points + h) % (2 * h) - h  # wrapped once, so |candidate - point| < 2h
  candidates = jax.random.uniform(key, (augment_config.num_candidates, 2),
                                  minval=-h, maxval=h)

  def dist2(candidate):
    d = jnp.abs(points - candidate)
    d = jnp.minimum(d, 2 * h - d)  # periodic in the viewport
    return jnp.min(jnp.sum(d * d, axis=-1))

  search = perf_lib.or_resolve(perf).candidate_search
  r2 = augment_config.off_cloth_radius**2
  if search == "all":
    d = jax.vmap(dist2)(candidates)
    off = d > r2
    return candidates[jnp.where(jnp.any(off), jnp.argmax(off), jnp.argmax(d))]

  # Candidates one at a time until one is off the cloth (about 2 on average, so ~15x
  # cheaper on a CPU than testing all); the result is the same as testing all and
  # taking the first off the cloth, else the farthest.
  def cond(state):
    i, _, best = state
    return (i < augment_config.num_candidates) & (best <= r2)

  def body(state):
    i, index, best = state
    d = dist2(candidates[i])
    return i + 1, jnp.where(d > best, i, index), jnp.maximum(d, best)

  init = (jnp.int32(0), jnp.int32(0), jnp.array(-1.0, points.dtype))
  _, index, _ = jax.lax.while_loop(cond, body, init)
  return candidates[index]


def failure_action(key: jax.Array, vertices: jax.typing.ArrayLike,
                   action: jax.typing.ArrayLike, hands: jax.typing.ArrayLike,
                   voxel_config: config_lib.VoxelConfig,
                   augment_config: config_lib.AugmentConfig, *,
                   perf: perf_lib.PerfConfig | None = None) -> jax.Array:
  """The action of a failure-to-grasp example made from a real one.

  Args:
    key: PRNG key.
    vertices: [V, 3] the state before (the outcome is a copy of it).
    action: [6] the real action; its displacement is kept.
    hands: scalar int, 1 or 2; a one-handed failure has ``g2 == g1``.
    voxel_config, augment_config: static.
    perf: as in ``off_cloth_point``.

  Returns:
    [6] with both grasp points off the cloth.
  """
  k1, k2 = jax.random.split(key)
  g1 = off_cloth_point(k1, vertices, voxel_config, augment_config, perf=perf)
  g2 = jnp.where(hands == 1, g1,
                 off_cloth_point(k2, vertices, voxel_config, augment_config, perf=perf))
  action = jnp.asarray(action)
  return jnp.concatenate([g1, g2, action[4:]]).astype(action.dtype)


# --------------------------------------------------------------------------- sampling


def check_failure_radius(augment_config: config_lib.AugmentConfig, grasp_reach: float) -> None:
  """Raises ValueError if a failure-to-grasp example could grasp in the simulator.

  Args:
    augment_config: its ``off_cloth_radius`` (a failure grasp point lies farther than
      this from every mesh point) and ``failures``.
    grasp_reach: the simulator's ``SimConfig.grasp_reach``: a grasp point within this
      of a vertex grasps it (pick radius, or the snap radius where that is larger).
  """
  if augment_config.failures and augment_config.off_cloth_radius < grasp_reach:
    raise ValueError(
        f"AugmentConfig.off_cloth_radius ({augment_config.off_cloth_radius} m) is below the "
        f"dataset simulator's grasp reach ({grasp_reach:.4g} m, SimConfig.grasp_reach): "
        f"failure-to-grasp examples would grasp the cloth when executed; raise "
        f"off_cloth_radius to at least {grasp_reach:.4g}")


def _check_split(split: dataset.Split) -> tuple[int, int]:
  vertices, actions, hands = split.vertices, split.actions, split.hands
  if len(vertices.shape) != 4 or vertices.shape[-1] != 3:
    raise ValueError(f"split.vertices must have shape [N, L + 1, V, 3], got "
                     f"{vertices.shape}")
  n, l = vertices.shape[0], vertices.shape[1] - 1
  if n < 1 or l < 1:
    raise ValueError(f"split.vertices needs N >= 1 sequences of L >= 1 manipulations, "
                     f"got shape {vertices.shape}")
  if tuple(actions.shape) != (n, l, 6):
    raise ValueError(f"split.actions must have shape {(n, l, 6)}, got {actions.shape}")
  if tuple(hands.shape) != (n, l):
    raise ValueError(f"split.hands must have shape {(n, l)}, got {hands.shape}")
  return n, l


def num_examples(split: dataset.Split) -> int:
  """The number ``N * L`` of manipulation examples in a split."""
  n, l = _check_split(split)
  return n * l


def _gather(split: dataset.Split, seq: jax.Array, step: jax.Array):
  vertices = jnp.asarray(split.vertices)
  return (vertices[seq, step], jnp.asarray(split.actions)[seq, step],
          vertices[seq, step + 1], jnp.asarray(split.hands)[seq, step])


def _observe(vertices: jax.Array, voxel_config: config_lib.VoxelConfig) -> jax.Array:
  return jax.vmap(lambda x: voxel.observe(x, voxel_config))(vertices)


def sample_batch(key: jax.Array, split: dataset.Split,
                 voxel_config: config_lib.VoxelConfig = config_lib.VoxelConfig(),
                 augment_config: config_lib.AugmentConfig = config_lib.AugmentConfig(),
                 *, perf: perf_lib.PerfConfig | None = None) -> Batch:
  """One training batch, a pure function of ``key`` (paper, Data Augmentation).

  Each row draws a sequence uniformly and a step with ``augment_config.step_probs``
  (1/7, 2/7, 4/7), then rotation, mirroring and grasp swap as enabled. The last
  ``failures_per_batch`` rows (if ``augment_config.failures``) are failure-to-grasp
  examples (module docstring); row order carries no meaning. States are voxelized
  with ``voxel.observe`` (occlusion if ``voxel_config.occlusion``).

  Jit it with the configs static and the split a traced pytree already on the
  device, e.g. ``jax.jit(sample_batch, static_argnums=(2, 3))(key,
  jax.device_put(split), vc, ac)``: nothing goes back to the host, and new keys do
  not retrace.

  Args:
    key: PRNG key, e.g. ``rng.step_key(rng.stream(seed, "augment"), step)``.
    split: ``Split`` with vertices [N, L + 1, V, 3], actions [N, L, 6], hands [N, L].
    voxel_config: static.
    augment_config: static; ``len(step_probs)`` must equal L.
    perf: how the failure points are searched (``off_cloth_point``; static, None:
      ``perf.resolve()``); the same batch either way.

  Returns:
    ``Batch`` of ``augment_config.batch_size`` examples.
  """
  n, l = _check_split(split)
  ac = augment_config
  if len(ac.step_probs) != l:
    raise ValueError(f"augment_config.step_probs has {len(ac.step_probs)} entries but "
                     f"the split's sequences have L = {l} manipulations")
  b = ac.batch_size
  f = ac.failures_per_batch if ac.failures else 0
  k_seq, k_step, k_aug, k_fail = jax.random.split(key, 4)
  seq = jax.random.randint(k_seq, (b,), 0, n)
  step = jax.random.choice(k_step, l, (b,), p=jnp.asarray(ac.step_probs, jnp.float32))
  before, action, after, hands = _gather(split, seq, step)
  before, action, after = jax.vmap(
      lambda k, x, a, y: augment_example(k, x, a, y, ac))(
          jax.random.split(k_aug, b), before, action, after)
  s_before = _observe(before, voxel_config)
  if f == 0:
    return Batch(s_before, action, _observe(after, voxel_config))
  fail = jax.vmap(lambda k, x, a, h: failure_action(k, x, a, h, voxel_config, ac, perf=perf))(
      jax.random.split(k_fail, f), before[b - f:], action[b - f:], hands[b - f:])
  action = jnp.concatenate([action[:b - f], fail])
  s_after = jnp.concatenate([_observe(after[:b - f], voxel_config), s_before[b - f:]])
  return Batch(s_before, action, s_after)


def _walk(split: dataset.Split, start: jax.typing.ArrayLike, count: int):
  n, l = _check_split(split)
  if not isinstance(count, int) or count < 1:
    raise ValueError(f"count must be a positive int (static), got {count!r}")
  index = jnp.asarray(start, jnp.int32) + jnp.arange(count, dtype=jnp.int32)
  valid = (index >= 0) & (index < n * l)
  index = jnp.clip(index, 0, n * l - 1)
  return index, valid, index // l, index % l


def examples(split: dataset.Split, voxel_config: config_lib.VoxelConfig,
             start: jax.typing.ArrayLike, count: int) -> tuple[Batch, jax.Array]:
  """Examples ``start .. start + count - 1`` of a split in order, no augmentation.

  Example ``e`` is step ``e % L`` of sequence ``e // L``. ``start`` may be traced and
  ``count`` is static, so a split evaluates in jitted chunks of one shape; rows past
  the end repeat the last example and are marked invalid.

  Args:
    split: ``Split``.
    voxel_config: static.
    start: scalar int, first example index.
    count: chunk size (static).

  Returns:
    ``(Batch of count rows, valid [count] bool)``.
  """
  _, valid, seq, step = _walk(split, start, count)
  before, action, after, _ = _gather(split, seq, step)
  return (Batch(_observe(before, voxel_config), action, _observe(after, voxel_config)),
          valid)


def augmented_examples(key: jax.Array, split: dataset.Split,
                       voxel_config: config_lib.VoxelConfig,
                       augment_config: config_lib.AugmentConfig,
                       start: jax.typing.ArrayLike, count: int
                       ) -> tuple[Batch, jax.Array]:
  """Like ``examples``, with rotation, mirroring and swap as ``augment_config`` says.

  Failure-to-grasp examples are never made (the paper's Table 3 scores). Example
  ``e`` is augmented with ``fold_in(key, e)``, so the result does not depend on the
  chunking.

  Args:
    key: PRNG key.
    split: ``Split``.
    voxel_config, augment_config: static (``failures`` and ``step_probs`` unused).
    start: scalar int, first example index.
    count: chunk size (static).

  Returns:
    ``(Batch of count rows, valid [count] bool)``.
  """
  index, valid, seq, step = _walk(split, start, count)
  before, action, after, _ = _gather(split, seq, step)
  keys = jax.vmap(lambda e: jax.random.fold_in(key, e))(index)
  before, action, after = jax.vmap(
      lambda k, x, a, y: augment_example(k, x, a, y, augment_config))(
          keys, before, action, after)
  return (Batch(_observe(before, voxel_config), action, _observe(after, voxel_config)),
          valid)
