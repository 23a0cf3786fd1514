"""Tests of emdjax.optim.manhattan against NumPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emdjax.optim import manhattan

PARAMS = {"encoder": {"w": jnp.ones((2, 2))}, "manipulator": {"w": jnp.ones(3), "b": jnp.ones(1)},
          "decoder": {"w": jnp.ones(2)}}
G_S = {"encoder": {"w": jnp.array([[1.0, -2.0], [0.0, 3.0]])},
       "manipulator": {"w": jnp.array([1.0, -1.0, 2.0]), "b": jnp.array([0.0])},
       "decoder": {"w": jnp.array([-0.5, 4.0])}}
# On M: agrees, conflicts (cancels), agrees; b: only loss_c has a sign. E/D values must be
# ignored (loss_c does not apply there).
G_C = {"encoder": {"w": jnp.array([[9.0, 9.0], [9.0, 9.0]])},
       "manipulator": {"w": jnp.array([3.0, 5.0, 0.1]), "b": jnp.array([-7.0])},
       "decoder": {"w": jnp.array([9.0, -9.0])}}
MASKS = ({"encoder": True, "manipulator": True, "decoder": True},
         {"encoder": False, "manipulator": True, "decoder": False})


def _reference(lr, g_s, g_c):
  """Paper eqs. (7)-(8) in NumPy: w <- w - dw."""
  s = {k: jax.tree.map(np.sign, v) for k, v in g_s.items()}
  c = {k: jax.tree.map(np.sign, v) for k, v in g_c.items()}
  return {"encoder": jax.tree.map(lambda a: -lr * a, s["encoder"]),
          "manipulator": jax.tree.map(lambda a, b: -0.5 * lr * (a + b), s["manipulator"],
                                      c["manipulator"]),
          "decoder": jax.tree.map(lambda a: -lr * a, s["decoder"])}


def test_manhattan_matches_numpy_reference_with_cancelling_conflict():
  tx = manhattan.manhattan(0.1, MASKS)
  updates, _ = tx.update((G_S, G_C), tx.init(PARAMS), PARAMS)
  want = _reference(0.1, G_S, G_C)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), updates, want)
  np.testing.assert_allclose(updates["manipulator"]["w"], [-0.1, 0.0, -0.1], rtol=1e-6)
  np.testing.assert_allclose(updates["manipulator"]["b"], [0.05], rtol=1e-6)
  np.testing.assert_allclose(updates["encoder"]["w"], [[-0.1, 0.1], [0.0, -0.1]], rtol=1e-6)


def test_single_loss_is_sign_sgd():
  tx = manhattan.manhattan(0.01, (True,))
  updates, _ = tx.update((G_S,), tx.init(PARAMS))
  want = optax.sign_sgd(0.01).update(G_S, optax.sign_sgd(0.01).init(PARAMS))[0]
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), updates, want)


def test_leaves_no_loss_reaches_stay_put():
  masks = ({"encoder": False, "manipulator": True, "decoder": False},)
  tx = manhattan.scale_by_manhattan(masks)
  updates, _ = tx.update((G_S,), tx.init(PARAMS))
  np.testing.assert_array_equal(updates["encoder"]["w"], 0)
  np.testing.assert_array_equal(updates["manipulator"]["w"], [1.0, -1.0, 1.0])


def test_summed_sgd_matches_masked_sum():
  tx = manhattan.summed_sgd(0.5, MASKS)
  updates, _ = tx.update((G_S, G_C), tx.init(PARAMS))
  np.testing.assert_allclose(updates["manipulator"]["w"],
                             -0.5 * (np.asarray(G_S["manipulator"]["w"]) +
                                     np.asarray(G_C["manipulator"]["w"])), rtol=1e-6)
  np.testing.assert_allclose(updates["decoder"]["w"], -0.5 * np.asarray(G_S["decoder"]["w"]))


def test_jitted_update_compiles_once_and_lr_is_traced():
  traces = []
  tx = optax.inject_hyperparams(manhattan.manhattan, static_args="masks")(
      learning_rate=0.1, masks=MASKS)

  @jax.jit
  def update(grads, state):
    traces.append(1)
    return tx.update(grads, state)

  state = tx.init(PARAMS)
  u1, state = update((G_S, G_C), state)
  state.hyperparams["learning_rate"] = jnp.asarray(0.05, jnp.float32)
  u2, state = update((G_S, G_C), state)
  assert len(traces) == 1
  np.testing.assert_allclose(u2["encoder"]["w"], 0.5 * np.asarray(u1["encoder"]["w"]), rtol=1e-6)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), u2,
               _reference(0.05, G_S, G_C))


def test_bad_arguments():
  tx = manhattan.manhattan(0.1, MASKS)
  with pytest.raises(ValueError, match="tuple of 2 gradient trees"):
    tx.update(G_S, tx.init(PARAMS))
  with pytest.raises(ValueError, match="tuple of 2 gradient trees"):
    tx.update((G_S,), tx.init(PARAMS))
  bad = manhattan.manhattan(0.1, ({"encoder": True, "other": True},))
  with pytest.raises(ValueError, match="masks\\[0\\] is not a prefix"):
    bad.update((G_S,), bad.init(PARAMS))
  with pytest.raises(ValueError, match="at least one loss"):
    manhattan.scale_by_manhattan(())
