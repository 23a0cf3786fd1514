"""Training losses (paper eqs. 5, 6, 9), the binary error, and their gradients.

Per-example functions are unbatched (``jax.vmap`` batches them). ``loss_grads`` is
the batched training entry point: one forward pass, one gradient tree per loss.

Which loss trains which module (``LOSS_MODULES``; these become the masks of the
merge in ``emdjax.optim.manhattan``):

- ``s`` (prediction, eq. 5): E, M and D.
- ``c`` (encoding consistency, eq. 6): M only. The paper restricts it to M: D has no
  gradient from it, and on E it favours trivial encodings. We keep this also when it
  is summed with ``s`` under SGD (C7), so that C7 differs from C4 only in the update
  rule.
- ``r`` (reconstruction, eq. 9, C6): E and D, the only modules it depends on (its
  gradient on M is identically zero); merged "in the same manner as loss_c", so E and
  D get ``0.5 (sign g_s + sign g_r)`` and M gets ``sign g_s``.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp

from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.train.config import TrainConfig

LOSS_MODULES: dict[str, tuple[str, ...]] = {
    "s": ("encoder", "manipulator", "decoder"),
    "c": ("manipulator",),
    "r": ("encoder", "decoder"),
}


def loss_names(config: TrainConfig) -> tuple[str, ...]:
  """The losses of a training configuration, in merge order: ``("s", "c")`` etc."""
  return tuple(config.losses.split("+"))


def masks(names: Sequence[str]) -> tuple[dict[str, bool], ...]:
  """One module mask per loss (prefix trees of the parameter dict)."""
  for n in names:
    if n not in LOSS_MODULES:
      raise ValueError(f"unknown loss {n!r}; known: {sorted(LOSS_MODULES)}")
  return tuple({m: m in LOSS_MODULES[n] for m in emd.MODULES} for n in names)


def mse(a: jax.typing.ArrayLike, b: jax.typing.ArrayLike) -> jax.Array:
  """Mean squared difference over all elements."""
  return jnp.mean(jnp.square(jnp.asarray(a) - jnp.asarray(b)))


def binary_error(prediction: jax.typing.ArrayLike, target: jax.typing.ArrayLike) -> jax.Array:
  """Fraction of voxels wrong after rounding the prediction to {0, 1} (paper, Results).

  Args:
    prediction: [X, Y, Z] decoder output.
    target: [X, Y, Z] binary voxels.

  Returns:
    Scalar: ``mean |round(clip(prediction, 0, 1)) - target|`` (16,384 voxels in the
    paper).
  """
  return jnp.mean(jnp.abs(jnp.round(jnp.clip(prediction, 0.0, 1.0)) - jnp.asarray(target)))


def loss_s(params, s_before, action, s_after, config: ModelConfig) -> jax.Array:
  """Eq. (5): voxel MSE of ``D(M(E(s_i), m_i))`` against ``s_{i+1}``.

  Args:
    params: model parameters.
    s_before: [X, Y, Z] state ``s_i``.
    action: [A] manipulation ``m_i``.
    s_after: [X, Y, Z] resulting state ``s_{i+1}``.
    config: the model configuration.

  Returns:
    Scalar loss.
  """
  latent = emd.manipulate(params, emd.encode(params, s_before, config), action, config)
  return mse(emd.decode(params, latent, config), s_after)


def loss_c(params, s_before, action, s_after, config: ModelConfig) -> jax.Array:
  """Eq. (6): latent MSE of ``M(E(s_i), m_i)`` against ``E(s_{i+1})``. Shapes as loss_s."""
  latent = emd.manipulate(params, emd.encode(params, s_before, config), action, config)
  return mse(latent, emd.encode(params, s_after, config))


def loss_r(params, s_before, s_after, config: ModelConfig) -> jax.Array:
  """Eq. (9): reconstruction MSE ``D(E(s))`` of both states, averaged. Shapes as loss_s."""
  rec_before = emd.decode(params, emd.encode(params, s_before, config), config)
  rec_after = emd.decode(params, emd.encode(params, s_after, config), config)
  return 0.5 * (mse(rec_before, s_before) + mse(rec_after, s_after))


def example_metrics(params, s_before, action, s_after, config: ModelConfig
                    ) -> dict[str, jax.Array]:
  """The scores of Table 3 for one example: MSE and binary error of ``D(E(s_i))``
  (``rec_before``), ``D(E(s_{i+1}))`` (``rec_after``) and ``D(M(E(s_i), m_i))``
  (``pred``), plus ``loss_c``. Shapes as loss_s; every value a scalar."""
  c_before = emd.encode(params, s_before, config)
  c_after = emd.encode(params, s_after, config)
  c_hat = emd.manipulate(params, c_before, action, config)
  out = {"loss_c": mse(c_hat, c_after)}
  for name, latent, target in (("rec_before", c_before, s_before),
                               ("rec_after", c_after, s_after), ("pred", c_hat, s_after)):
    voxels = emd.decode(params, latent, config)
    out[f"{name}_mse"] = mse(voxels, target)
    out[f"{name}_binary"] = binary_error(voxels, target)
  return out


def loss_grads(params, batch: Any, config: ModelConfig, names: Sequence[str]
               ) -> tuple[dict[str, jax.Array], tuple[Any, ...]]:
  """Batch-mean losses and one gradient tree per loss, from a single forward pass.

  Each module's forward is linearized once (``jax.vjp``); every loss then pulls its
  own cotangent back only through the modules of ``LOSS_MODULES`` (the others get
  zero trees, which the masked merge never reads). With loss_c, loss_s's and loss_c's
  cotangents are pulled back through M in one vmapped pass (each of M's backward
  GEMMs runs once, on both; a training step on a GPU is bound by kernel launches).

  Args:
    params: model parameters.
    batch: any object with ``s_before`` [B, X, Y, Z], ``action`` [B, A] and
      ``s_after`` [B, X, Y, Z] (e.g. ``emdjax.data.augment.Batch``).
    config: the model configuration.
    names: losses, a subsequence of ("s", "c", "r") starting with "s".

  Returns:
    ``({"loss_s": .., "loss_c" or "loss_r": ..}, (g_s, g_c or g_r, ...))``, losses
    as batch means, gradients as parameter trees in the order of ``names``.
  """
  names = tuple(names)
  if not names or names[0] != "s" or any(n not in ("c", "r") for n in names[1:]):
    raise ValueError(f"names must be ('s',) followed by 'c' and/or 'r', got {names!r}")
  s_before = jnp.asarray(batch.s_before)
  action = jnp.asarray(batch.action)
  s_after = jnp.asarray(batch.s_after)
  if s_before.ndim != 4 or s_after.shape != s_before.shape or action.ndim != 2 or (
      action.shape[0] != s_before.shape[0]):
    raise ValueError(f"batch must hold s_before [B, X, Y, Z], action [B, A], s_after like "
                     f"s_before; got {s_before.shape}, {action.shape}, {s_after.shape}")

  def enc(p_enc, s):
    return jax.vmap(emd.encode, (None, 0, None))({"encoder": p_enc}, s, config)

  def man(p_man, c):
    return jax.vmap(emd.manipulate, (None, 0, 0, None))({"manipulator": p_man}, c, action,
                                                         config)

  def dec(p_dec, c):
    return jax.vmap(emd.decode, (None, 0, None))({"decoder": p_dec}, c, config)

  p_enc, p_man, p_dec = params["encoder"], params["manipulator"], params["decoder"]
  zeros = jax.tree.map(jnp.zeros_like, params)
  b = s_before.shape[0]
  if len(names) > 1:
    # One encoder pass over [s_before; s_after] (half the kernel launches of two
    # passes); each loss pulls back through it with zeros where it does not reach.
    c_both, vjp_both = jax.vjp(lambda p: enc(p, jnp.concatenate([s_before, s_after])),
                               p_enc)
    c_before, c_after = c_both[:b], c_both[b:]
    vjp_enc = lambda ct_before, ct_after: vjp_both(jnp.concatenate([ct_before, ct_after]))
  else:
    c_before, vjp_one = jax.vjp(lambda p: enc(p, s_before), p_enc)
    vjp_enc = lambda ct_before, ct_after: vjp_one(ct_before)
  c_hat, vjp_man = jax.vjp(man, p_man, c_before)
  s_hat, vjp_dec = jax.vjp(dec, p_dec, c_hat)

  losses = {"loss_s": mse(s_hat, s_after)}
  g_dec, ct_c_hat = vjp_dec(2.0 * (s_hat - s_after) / s_hat.size)
  if "c" in names:
    losses["loss_c"] = mse(c_hat, c_after)
    ct_c = 2.0 * (c_hat - c_after) / c_hat.size
    # Both of M's pullbacks in one vmapped pass (every GEMM of M's backward runs once,
    # on two cotangents, instead of twice: launch-bound on a GPU). loss_c's pullback
    # into c_before is computed and dropped (loss_c never updates E).
    g_both, ct_both = jax.vmap(vjp_man)(jnp.stack([ct_c_hat, ct_c]))
    g_man, g_man_c = (jax.tree.map(lambda g, i=i: g[i], g_both) for i in (0, 1))
    ct_c_before = ct_both[0]
  else:
    g_man, ct_c_before = vjp_man(ct_c_hat)
  (g_enc,) = vjp_enc(ct_c_before, jnp.zeros_like(c_before))
  grads = [{"encoder": g_enc, "manipulator": g_man, "decoder": g_dec}]
  for name in names[1:]:
    if name == "c":
      grads.append({**zeros, "manipulator": g_man_c})
    else:  # "r"
      rec, vjp_rec = jax.vjp(dec, p_dec, c_both)
      target = jnp.concatenate([s_before, s_after])
      # 0.5 (mse(before) + mse(after)) = mse over the concatenation (equal sizes).
      losses["loss_r"] = mse(rec, target)
      g_dec_r, ct_r = vjp_rec(2.0 * (rec - target) / rec.size)
      (g_enc_r,) = vjp_both(ct_r)
      grads.append({**zeros, "encoder": g_enc_r, "decoder": g_dec_r})
  return losses, tuple(grads)
