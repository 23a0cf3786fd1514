"""The paper's sign-merge (Manhattan) update rule for several losses, as optax transforms.

The paper (Training, eqs. 7-8) computes one gradient per loss and merges them per
weight by averaging their signs, each loss only over the modules it is meant to
train: ``dw = 0.5 lr (sign(g_s) + sign(g_c))`` on M, ``dw = lr sign(g_s)`` on E and
D. In general, for a leaf ``w`` reached by the set ``K(w)`` of losses,

  dw = -lr / |K(w)| * sum_{k in K(w)} sign(g_k(w)),

and ``dw = 0`` where no loss applies. Opposite signs cancel.

Interface: the ``updates`` given to ``update`` are a tuple of gradient trees, one per
loss, in the order of ``masks``; ``masks`` is a tuple of boolean pytrees (each the
parameter tree or a prefix of it, e.g. ``{"encoder": True, "manipulator": True,
"decoder": False}``) saying where each loss applies. Masks are static Python bools,
so gradients a mask excludes are never read and XLA drops their computation.
``update`` returns one ordinary update tree, so these transforms start an
``optax.chain``.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import optax

Masks = Sequence[Any]


def _leaf_masks(masks: Masks, tree: Any) -> list[Any]:
  """Each prefix mask broadcast to the full structure of ``tree``."""
  out = []
  for k, mask in enumerate(masks):
    try:
      out.append(jax.tree.map(lambda m, sub: jax.tree.map(lambda _: bool(m), sub), mask, tree))
    except (ValueError, TypeError) as e:
      raise ValueError(f"masks[{k}] is not a prefix of the parameter tree: {e}") from e
  return out


def _merge(updates: Sequence[Any], masks: Masks, leaf_fn) -> Any:
  """Applies ``leaf_fn(list of the applicable gradients of one leaf)`` leaf by leaf."""
  if not isinstance(updates, (tuple, list)) or len(updates) != len(masks):
    raise ValueError(f"updates must be a tuple of {len(masks)} gradient trees (one per mask), "
                     f"got {type(updates).__name__} of length "
                     f"{len(updates) if isinstance(updates, (tuple, list)) else '-'}")
  ref = updates[0]
  leaf_masks = [jax.tree.leaves(m) for m in _leaf_masks(masks, ref)]
  leaves = [jax.tree.leaves(u) for u in updates]
  treedef = jax.tree.structure(ref)
  for k, lv in enumerate(leaves):
    if len(lv) != len(leaves[0]):
      raise ValueError(f"updates[{k}] has another structure than updates[0]")
  merged = []
  for i, first in enumerate(leaves[0]):
    applicable = [leaves[k][i] for k in range(len(masks)) if leaf_masks[k][i]]
    merged.append(leaf_fn(applicable) if applicable else jnp.zeros_like(first))
  return jax.tree.unflatten(treedef, merged)


def scale_by_manhattan(masks: Masks) -> optax.GradientTransformation:
  """Mean of the signs of the applicable losses' gradients, per leaf (no learning rate).

  Args:
    masks: one boolean prefix tree per loss, where that loss updates the parameters.

  Returns:
    A stateless ``GradientTransformation`` whose ``update`` takes ``updates`` = a
    tuple of ``len(masks)`` gradient trees and returns
    ``(1/|K|) sum_{k in K} sign(g_k)`` per leaf (0 where ``K`` is empty).

  Examples:
    >>> tx = scale_by_manhattan(({"m": True, "e": True}, {"m": True, "e": False}))
    >>> g_s, g_c = {"m": jnp.array([1., -1.]), "e": jnp.array([-2.])}, ...
    >>> direction, _ = tx.update((g_s, g_c), tx.init(params))

  References:
    Arnold & Yamazaki 2019, eqs. (7) and (8).
  """
  masks = tuple(masks)
  if not masks:
    raise ValueError("scale_by_manhattan: masks must name at least one loss")

  def init_fn(params):
    del params
    return optax.EmptyState()

  def update_fn(updates, state, params=None):
    del params

    def leaf(gs):
      return sum(jnp.sign(g) for g in gs) / len(gs)

    return _merge(updates, masks, leaf), state

  return optax.GradientTransformation(init_fn, update_fn)


def manhattan(learning_rate: optax.ScalarOrSchedule, masks: Masks
              ) -> optax.GradientTransformation:
  """The paper's update rule: ``dw = -lr * mean_{k in K(w)} sign(g_k)``.

  Wrap in ``optax.inject_hyperparams(manhattan, static_args="masks")`` to keep the
  learning rate in the optimizer state (traced: changing it does not recompile).

  Args:
    learning_rate: ``lr`` (the paper: 5e-5, halved on validation plateaus).
    masks: one boolean prefix tree per loss; see the module docstring.

  Returns:
    A ``GradientTransformation`` taking a tuple of per-loss gradient trees.
  """
  return optax.chain(scale_by_manhattan(masks), optax.scale_by_learning_rate(learning_rate))


def sum_losses(masks: Masks) -> optax.GradientTransformation:
  """Sum of the applicable losses' gradients, per leaf: the gradient of the summed
  losses where each loss reaches only the leaves of its mask (C7's merge).

  Args:
    masks: one boolean prefix tree per loss.

  Returns:
    A stateless ``GradientTransformation`` taking a tuple of per-loss gradient trees.
  """
  masks = tuple(masks)
  if not masks:
    raise ValueError("sum_losses: masks must name at least one loss")

  def init_fn(params):
    del params
    return optax.EmptyState()

  def update_fn(updates, state, params=None):
    del params
    return _merge(updates, masks, lambda gs: sum(gs[1:], gs[0])), state

  return optax.GradientTransformation(init_fn, update_fn)


def summed_sgd(learning_rate: optax.ScalarOrSchedule, masks: Masks
               ) -> optax.GradientTransformation:
  """Plain SGD on the masked sum of the losses (the paper's C7)."""
  return optax.chain(sum_losses(masks), optax.sgd(learning_rate))
