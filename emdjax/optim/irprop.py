"""iRprop- (Igel & Huesken 2000), the update rule of the paper's planner.

``optax.rprop`` is not used: in optax 0.2.9 it returns the previous iteration's update
(the first update is zero and every later one lags a step; optax PR #1725).

Per element ``j`` with gradient ``g_t[j]``, stored gradient ``g_{t-1}[j]`` and step
size ``s_{t-1}[j]``::

  g_t * g_{t-1} > 0:  s_t = min(s_{t-1} * eta_plus,  step_max)
  g_t * g_{t-1} < 0:  s_t = max(s_{t-1} * eta_minus, step_min),  g_t := 0
  otherwise:          s_t = s_{t-1}
  update_t = -sign(g_t) * s_t,  stored gradient := g_t

Setting the stored gradient to zero on a sign flip makes the flipped element stand
still this iteration and keeps its step size unchanged in the next one (the "-" in
iRprop-: unlike Rprop with weight backtracking, the previous move is not undone).
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class ScaleByIrpropMinusState(NamedTuple):
  """State of ``scale_by_irprop_minus``.

  Attributes:
    step_size: per-element step sizes ``s``, a tree like the parameters.
    prev_grad: the gradient stored at the previous iteration (zero where its sign
      flipped), a tree like the parameters.
  """

  step_size: optax.Updates
  prev_grad: optax.Updates


def _check(name: str, value, positive_only: bool = True) -> None:
  # Traced hyperparameters (swept under jit) cannot be checked; Python numbers can.
  if isinstance(value, numbers.Real) and not isinstance(value, bool):
    if not value > 0:
      raise ValueError(f"{name} must be > 0, got {value!r}")


def scale_by_irprop_minus(
    eta_plus: jax.typing.ArrayLike = 1.5,
    eta_minus: jax.typing.ArrayLike = 0.33,
    step_init: jax.typing.ArrayLike = 0.1,
    step_min: jax.typing.ArrayLike = 1e-10,
    step_max: jax.typing.ArrayLike = 0.1,
) -> optax.GradientTransformation:
  """iRprop-: sign-based descent with one adaptive step size per element.

  The returned updates are descent steps (``-sign(g) * s``): add them to the
  parameters with ``optax.apply_updates``, no learning-rate scaling follows. Every
  hyperparameter may be a traced scalar, so a sweep under ``jit`` does not recompile.

  Args:
    eta_plus: step growth factor when the gradient keeps its sign (> 1).
    eta_minus: step shrink factor when the gradient flips its sign (in (0, 1)).
    step_init: initial step size of every element.
    step_min: lower bound of the step sizes.
    step_max: upper bound of the step sizes.

  Returns:
    An ``optax.GradientTransformation`` whose state is ``ScaleByIrpropMinusState``.

  Examples:
    >>> import jax.numpy as jnp
    >>> from emdjax.optim import irprop
    >>> tx = irprop.scale_by_irprop_minus(eta_plus=1.2, eta_minus=0.5)
    >>> state = tx.init(jnp.zeros(1))
    >>> u, state = tx.update(jnp.ones(1), state)  # u == [-0.1]

  References:
    Igel & Huesken, "Improving the Rprop learning algorithm", NC 2000.
    Riedmiller & Braun, "A direct adaptive method for faster backpropagation
    learning: the RPROP algorithm", ICNN 1993.
  """
  for name, value in (("eta_plus", eta_plus), ("eta_minus", eta_minus),
                      ("step_init", step_init), ("step_min", step_min),
                      ("step_max", step_max)):
    _check(name, value)

  def init_fn(params):
    step_size = jax.tree.map(lambda p: jnp.full_like(p, step_init), params)
    prev_grad = jax.tree.map(jnp.zeros_like, params)
    return ScaleByIrpropMinusState(step_size=step_size, prev_grad=prev_grad)

  def update_fn(updates, state, params=None):
    del params

    def one(g, g_prev, s):
      prod = g * g_prev
      grown = jnp.minimum(s * eta_plus, step_max)
      shrunk = jnp.maximum(s * eta_minus, step_min)
      s_new = jnp.where(prod > 0, grown, jnp.where(prod < 0, shrunk, s)).astype(s.dtype)
      g_new = jnp.where(prod < 0, jnp.zeros_like(g), g)
      return -jnp.sign(g_new) * s_new, g_new, s_new

    out = jax.tree.map(one, updates, state.prev_grad, state.step_size)
    treedef = jax.tree.structure(updates)
    leaves = treedef.flatten_up_to(out)
    new_updates = treedef.unflatten([u for u, _, _ in leaves])
    prev_grad = treedef.unflatten([g for _, g, _ in leaves])
    step_size = treedef.unflatten([s for _, _, s in leaves])
    return new_updates, ScaleByIrpropMinusState(step_size=step_size, prev_grad=prev_grad)

  return optax.GradientTransformation(init_fn, update_fn)


def irprop_minus(
    step_init: jax.typing.ArrayLike = 0.1,
    eta_plus: jax.typing.ArrayLike = 1.5,
    eta_minus: jax.typing.ArrayLike = 0.33,
    step_min: jax.typing.ArrayLike = 1e-10,
    step_max: jax.typing.ArrayLike = 0.1,
) -> optax.GradientTransformation:
  """The iRprop- optimizer; defaults are the paper's planner settings.

  Rprop's step sizes are its learning rates, so unlike most optax aliases no
  ``scale(-learning_rate)`` follows: this is ``scale_by_irprop_minus`` with the
  initial step size first. See ``scale_by_irprop_minus`` for the rule and arguments.

  Examples:
    >>> tx = irprop_minus()
    >>> state = tx.init(params)
    >>> updates, state = tx.update(grads, state)
    >>> params = optax.apply_updates(params, updates)
  """
  return scale_by_irprop_minus(eta_plus=eta_plus, eta_minus=eta_minus,
                               step_init=step_init, step_min=step_min, step_max=step_max)
