"""Planning tasks: the subsequences of the paper's Results-Planning section.

From a sequence ``<s_0, m_0, s_1, ..., m_{L-1}, s_L>`` the subsequence ``(n, i)`` is
``<s_i, m_i, ..., s_{i+n}>``: plan ``n`` manipulations from ``s_i`` to the goal
``s_{i+n}``. The goal is in its own stored frame, which is the start frame shifted by
the displacements ``d_i + ... + d_{i+n-1}``: exactly the frame of ``E M^n D`` run on
the start state and the plan, and of a simulator that shifts its frame after each
executed manipulation. One random rotation and mirroring is applied to every state
and action of a sequence, which keeps it coherent (see ``emdjax.data.augment``).
The sequence sets of different subsequence types do not overlap (paper, Table 4).
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from emdjax.data import augment

if TYPE_CHECKING:
  from emdjax.data import dataset

KINDS: tuple[tuple[int, int], ...] = ((1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (3, 0))


class Tasks(NamedTuple):
  """K planning tasks of one subsequence type ``(n, i)``.

  start_vertices: [K, V, 3] state ``s_i``, its own frame.
  goal_vertices: [K, V, 3] state ``s_{i+n}``, its own (shifted) frame.
  actions: [K, n, 6] the manipulations that produced the goal (a reference plan),
    each in the frame of the state before it.
  seq_index: [K] int32, the sequence of the split each task comes from.
  """

  start_vertices: jax.Array
  goal_vertices: jax.Array
  actions: jax.Array
  seq_index: jax.Array


def parse_kinds(specs) -> tuple[tuple[int, int], ...]:
  """``["1-0", "2-1"]`` (a launcher's ``--kinds``) -> ``((1, 0), (2, 1))``.

  Raises:
    ValueError: naming the specs, for anything but ``n-i`` pairs of Table 4's types.
  """
  try:
    kinds = tuple(tuple(int(x) for x in k.split("-")) for k in specs)
  except ValueError:
    kinds = ()
  if not kinds or any(len(k) != 2 for k in kinds):
    raise ValueError(f"--kinds must be n-i pairs like 1-0,2-1, got {list(specs)}")
  unknown = [k for k in kinds if k not in KINDS]
  if unknown:
    raise ValueError(f"--kinds: {unknown} are not Table 4 types {list(KINDS)}")
  return kinds


def _check_kinds(kinds, length: int) -> tuple[tuple[int, int], ...]:
  out = []
  for kind in kinds:
    if (not isinstance(kind, tuple) or len(kind) != 2 or
        not all(isinstance(x, (int, np.integer)) for x in kind)):
      raise ValueError(f"kinds must hold (n, i) int pairs, got {kind!r}")
    n, i = int(kind[0]), int(kind[1])
    if n < 1 or i < 0 or i + n > length:
      raise ValueError(f"kinds entry {kind!r} needs n >= 1, i >= 0 and i + n <= L = "
                       f"{length}")
    out.append((n, i))
  if not out or len(set(out)) != len(out):
    raise ValueError(f"kinds must be a non-empty tuple of distinct (n, i), got {kinds!r}")
  return tuple(out)


def planning_tasks(split: dataset.Split,
                   kinds: tuple[tuple[int, int], ...] = KINDS,
                   per_kind: int = 100, *, key: jax.Array, rotate: bool = True,
                   mirror: bool = True) -> dict[tuple[int, int], Tasks]:
  """Non-overlapping planning tasks of each subsequence type, randomly transformed.

  The split's sequences are shuffled with ``key``, and consecutive blocks of
  ``per_kind`` go to the kinds in order. If the split has fewer than
  ``per_kind * len(kinds)`` sequences, every kind gets ``N // len(kinds)`` (a
  warning says so; ``len(tasks.seq_index)`` is the count). Sequence ``s`` gets the
  ``s``-th of N angle and mirror draws, whatever kind it serves.

  Args:
    split: ``Split`` with vertices [N, L + 1, V, 3], actions [N, L, 6].
    kinds: distinct ``(n, i)`` with ``i + n <= L``.
    per_kind: tasks wanted per kind.
    key: PRNG key (e.g. ``rng.stream(seed, "eval")``).
    rotate: random rotation about the origin.
    mirror: random mirroring.

  Returns:
    ``{(n, i): Tasks}`` in the order of ``kinds``.

  Raises:
    ValueError: bad ``kinds`` or ``per_kind``, or fewer sequences than kinds.
  """
  vertices, actions = jnp.asarray(split.vertices), jnp.asarray(split.actions)
  if vertices.ndim != 4 or tuple(actions.shape) != (vertices.shape[0],
                                                     vertices.shape[1] - 1, 6):
    raise ValueError(f"split.vertices [N, L + 1, V, 3] and split.actions [N, L, 6] do "
                     f"not match: {vertices.shape}, {actions.shape}")
  num_seq, length = actions.shape[0], actions.shape[1]
  kinds = _check_kinds(kinds, length)
  if not isinstance(per_kind, int) or per_kind < 1:
    raise ValueError(f"per_kind must be a positive int, got {per_kind!r}")
  count = min(per_kind, num_seq // len(kinds))
  if count == 0:
    raise ValueError(f"split has {num_seq} sequences, fewer than the {len(kinds)} kinds; "
                     f"planning_tasks needs at least one sequence per kind")
  if count < per_kind:
    warnings.warn(f"planning_tasks: split has {num_seq} sequences for {len(kinds)} "
                  f"kinds; {count} tasks per kind instead of {per_kind}")
  k_order, k_angle, k_mirror = jax.random.split(key, 3)
  order = np.asarray(jax.random.permutation(k_order, num_seq))
  # One draw per sequence of the split, so a sequence's transform does not depend on
  # the kind it serves.
  angles = (jax.random.uniform(k_angle, (num_seq,), maxval=2 * math.pi) if rotate
            else jnp.zeros((num_seq,)))
  flips = (jax.random.bernoulli(k_mirror, shape=(num_seq,)) if mirror
           else jnp.zeros((num_seq,), bool))
  tasks = {}
  for b, (n, i) in enumerate(kinds):
    seq = jnp.asarray(order[b * count:(b + 1) * count], jnp.int32)
    tasks[(n, i)] = _kind_tasks(vertices, actions, seq, angles, flips, n, i)
  return tasks


@functools.partial(jax.jit, static_argnums=(5, 6))
def _kind_tasks(vertices, actions, seq, angles, flips, n, i):
  # One compiled gather-and-transform per kind: eager op-by-op dispatch costs seconds.
  states = jnp.stack([vertices[seq, i], vertices[seq, i + n]], axis=1)  # [K, 2, V, 3]
  states = augment.transform_xy(states, angles[seq][:, None, None],
                                flips[seq][:, None, None])
  plan = augment.transform_action(actions[seq, i:i + n], angles[seq][:, None],
                                  flips[seq][:, None])
  return Tasks(states[:, 0], states[:, 1], plan, seq)
