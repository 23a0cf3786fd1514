"""Tests of the iRprop- transform against hand-computed values and a NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emdjax.optim import irprop


def _numpy_irprop(grads, eta_plus, eta_minus, step_init, step_min, step_max):
  """Textbook iRprop- (Igel & Huesken 2000, Fig. 2) on a [T, ...] gradient sequence."""
  step = np.full(grads.shape[1:], step_init, np.float64)
  prev = np.zeros(grads.shape[1:], np.float64)
  out = []
  for g in grads.astype(np.float64):
    g = g.copy()
    for j in np.ndindex(g.shape):
      if g[j] * prev[j] > 0:
        step[j] = min(step[j] * eta_plus, step_max)
      elif g[j] * prev[j] < 0:
        step[j] = max(step[j] * eta_minus, step_min)
        g[j] = 0.0
    out.append(-np.sign(g) * step)
    prev = g
  return np.stack(out)


def _run(tx, grads):
  state = tx.init(jnp.zeros(grads.shape[1:], jnp.float32))
  update = jax.jit(tx.update)
  out = []
  for g in grads:
    u, state = update(jnp.asarray(g, jnp.float32), state)
    out.append(np.asarray(u))
  return np.stack(out), update


def test_hand_computed_sequence_facts_md():
  # FACTS.md: gradients [1, 1, 1, -1, 1], step 0.1, eta+ 1.2, eta- 0.5 (bounds wide).
  # t0: prev 0 -> keep 0.1; t1, t2: grow to 0.12, 0.144; t3: flip -> 0.072, no move,
  # stored grad 0; t4: product 0 -> keep 0.072 and move.
  grads = np.array([1, 1, 1, -1, 1], np.float32)[:, None]
  tx = irprop.scale_by_irprop_minus(eta_plus=1.2, eta_minus=0.5, step_init=0.1,
                                    step_min=1e-6, step_max=50.0)
  u, _ = _run(tx, grads)
  np.testing.assert_allclose(u[:, 0], [-0.1, -0.12, -0.144, 0.0, -0.072], rtol=1e-6)


def test_hand_computed_sequence_paper_defaults():
  # eta+ 1.5, eta- 0.33, step 0.1 = step_max: growth is clipped at 0.1, a flip gives
  # 0.033 and the step after the flip keeps 0.033.
  grads = np.array([1, 1, 1, -1, 1, 1], np.float32)[:, None]
  u, _ = _run(irprop.irprop_minus(), grads)
  np.testing.assert_allclose(u[:, 0], [-0.1, -0.1, -0.1, 0.0, -0.033, -0.0495], rtol=1e-6)
  u, _ = _run(irprop.irprop_minus(step_max=1.0), grads)
  np.testing.assert_allclose(u[:, 0], [-0.1, -0.15, -0.225, 0.0, -0.07425, -0.111375],
                             rtol=1e-6)


@pytest.mark.parametrize("eta_plus,eta_minus,step_max", [(1.2, 0.5, 50.0), (1.5, 0.33, 0.1)])
def test_matches_numpy_reference(eta_plus, eta_minus, step_max):
  rng = np.random.default_rng(0)
  # Mostly consistent signs with random flips and exact zeros.
  grads = rng.normal(size=(40, 3, 4)).astype(np.float32) + 0.3
  grads[rng.random(grads.shape) < 0.1] = 0.0
  tx = irprop.scale_by_irprop_minus(eta_plus, eta_minus, 0.1, 1e-3, step_max)
  got, _ = _run(tx, grads)
  want = _numpy_irprop(grads, eta_plus, eta_minus, 0.1, 1e-3, step_max)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)


def test_step_min_bound_and_oscillation():
  grads = np.array([(-1) ** t for t in range(30)], np.float32)[:, None]
  tx = irprop.scale_by_irprop_minus(step_min=1e-3)
  state = tx.init(jnp.zeros(1))
  for g in grads:
    _, state = tx.update(jnp.asarray(g), state)
  assert float(state.step_size[0]) == pytest.approx(1e-3)


def test_pytree_and_jit_compiles_once():
  params = {"a": jnp.zeros((2, 3)), "b": (jnp.zeros(4),)}
  tx = irprop.irprop_minus()
  state = tx.init(params)
  update = jax.jit(tx.update)
  for t in range(5):
    grads = jax.tree.map(lambda p: jnp.full_like(p, (-1.0) ** (t // 2)), params)
    u, state = update(grads, state)
    params = optax.apply_updates(params, u)
  assert update._cache_size() == 1
  assert jax.tree.structure(u) == jax.tree.structure(params)
  assert isinstance(state, irprop.ScaleByIrpropMinusState)


def test_jit_equals_eager_and_traced_hyperparameters():
  grads = np.random.default_rng(1).normal(size=(10, 5)).astype(np.float32)

  def run(eta_plus):
    tx = irprop.scale_by_irprop_minus(eta_plus=eta_plus, step_max=1.0)
    def body(state, g):
      u, state = tx.update(g, state)
      return state, u
    return jax.lax.scan(body, tx.init(jnp.zeros(5)), jnp.asarray(grads))[1]

  sweep = jax.jit(run)
  for eta in (1.2, 1.5):
    np.testing.assert_allclose(sweep(eta), run(eta), rtol=1e-6)
    np.testing.assert_allclose(sweep(eta), _numpy_irprop(grads, eta, 0.33, 0.1, 1e-10, 1.0),
                               rtol=1e-5)
  assert sweep._cache_size() == 1  # a traced eta_plus does not recompile


def test_first_update_is_not_stale():
  # optax.rprop returns a zero first update (PR #1725); ours moves at once.
  tx = irprop.irprop_minus()
  u, _ = tx.update(jnp.array([2.0, -3.0, 0.0]), tx.init(jnp.zeros(3)))
  np.testing.assert_allclose(u, [-0.1, 0.1, 0.0])


def test_bad_hyperparameters():
  with pytest.raises(ValueError, match="eta_minus"):
    irprop.scale_by_irprop_minus(eta_minus=-0.5)
  with pytest.raises(ValueError, match="step_init"):
    irprop.irprop_minus(step_init=0.0)
