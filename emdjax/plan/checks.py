"""Input checks of the planners (``planner``, ``sampling``).

Every public planning function checks its arguments before it traces anything, and a
bad argument is a ``ValueError`` that names it: voxels of the wrong rank, shape or
dtype, non-finite concrete voxels or plans, a plan length that is not an integer
``>= 1``, a bad PRNG key, a model without ``encode``/``manipulate``/``decode`` or
unhashable, and params that do not fit the model (found by ``jax.eval_shape`` of E,
M and D on the voxel shape, cached per model, params structure and voxel shape).
Shapes are checked while tracing too; value checks (non-finite entries) run only on
concrete arrays, never under a trace.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from emdjax.plan.config import PlanConfig

# A manipulation (g1x, g1y, g2x, g2y, dx, dy).
ACTION_SIZE = 6


def is_concrete(x) -> bool:
  """Whether ``x`` has values (is no tracer)."""
  return not isinstance(x, jax.core.Tracer)


def spec(x, name: str) -> jax.ShapeDtypeStruct:
  """Shape and dtype of the array ``x``; refuses what is not one."""
  if not (hasattr(x, "shape") and hasattr(x, "dtype")):
    try:
      x = np.asarray(x)
    except Exception as e:  # noqa: BLE001 - any failure means "not an array"
      raise ValueError(f"{name} must be an array, got {type(x).__name__}") from e
  return jax.ShapeDtypeStruct(tuple(x.shape), np.dtype(x.dtype))


def check_voxels(x, name: str, batched: bool) -> jax.ShapeDtypeStruct:
  """Voxels ``[X, Y, Z]`` (``[B, X, Y, Z]`` if ``batched``) of a boolean, integer or
  real floating dtype, finite when concrete; their spec."""
  s = spec(x, name)
  rank = 4 if batched else 3
  what = "[B, X, Y, Z]" if batched else "[X, Y, Z]"
  if len(s.shape) != rank:
    raise ValueError(f"{name} must be voxels {what}, got shape {s.shape}")
  dt = s.dtype
  if not (dt == np.bool_ or np.issubdtype(dt, np.integer) or np.issubdtype(dt, np.floating)):
    raise ValueError(f"{name} must have a boolean, integer or real floating dtype "
                     f"(binary voxels), got {dt}")
  if is_concrete(x) and not bool(np.isfinite(np.asarray(x, np.float32)).all()):
    raise ValueError(f"{name} contains non-finite values (NaN or inf)")
  return s


def as_voxels(x) -> jax.Array:
  """Checked voxels as the planners take them: floating (non-floating as float32)."""
  x = jnp.asarray(x)
  return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def plan_values(x, s: jax.ShapeDtypeStruct, name: str) -> jax.Array:
  """Plans given by the caller (shape checked by the caller) as float32: refuses a
  non-floating dtype and, when concrete, non-finite values."""
  if not np.issubdtype(s.dtype, np.floating):
    raise ValueError(f"{name} must be floating, got {s.dtype}")
  if is_concrete(x) and not bool(np.isfinite(np.asarray(x)).all()):
    raise ValueError(f"{name} contains non-finite values (NaN or inf)")
  return jnp.asarray(x, jnp.float32)


def check_init_plans(init_plans, n: int) -> jax.Array:
  """``plan``'s ``init_plans``: [I, n, 6] with I >= 1, as float32."""
  s = spec(init_plans, "init_plans")
  if len(s.shape) != 3 or s.shape[1:] != (n, ACTION_SIZE) or s.shape[0] < 1:
    raise ValueError(f"init_plans must have shape [I, n={n}, 6], got {s.shape}")
  return plan_values(init_plans, s, "init_plans")


def check_warm_plans(warm_plans, batch: int, n: int) -> jax.Array:
  """``plan_batch``'s ``warm_plans``: [B, n, 6], as float32."""
  s = spec(warm_plans, "warm_plans")
  if s.shape != (batch, n, ACTION_SIZE):
    raise ValueError(f"warm_plans must have shape [B={batch}, n={n}, 6], got {s.shape}")
  return plan_values(warm_plans, s, "warm_plans")


def check_n(n, name: str = "n") -> int:
  """A plan length: a Python or NumPy integer >= 1 (it is static), as ``int``."""
  if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
    raise ValueError(f"{name} must be an integer >= 1 (it is static), got {n!r}")
  return int(n)


def check_config(config) -> PlanConfig:
  """A ``PlanConfig``."""
  if not isinstance(config, PlanConfig):
    raise ValueError(f"config must be a PlanConfig, got {type(config).__name__}")
  return config


def check_key(key, batch: int | None):
  """One PRNG key (``batch`` None) or ``batch`` of them: typed keys or raw uint32
  ``[..., 2]`` keys; as an array."""
  try:
    key = jnp.asarray(key)
  except Exception as e:  # noqa: BLE001
    raise ValueError(f"key{'s' if batch else ''} must be a JAX PRNG key, "
                     f"got {type(key).__name__}") from e
  name = "keys" if batch is not None else "key"
  lead = () if batch is None else (batch,)
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
    ok = key.shape == lead
  else:
    ok = key.dtype == jnp.uint32 and key.shape == lead + (2,)
  if not ok:
    raise ValueError(f"{name} must be a PRNG key of shape {lead} (jax.random.key) or a "
                     f"uint32 array of shape {lead + (2,)} (jax.random.PRNGKey), got "
                     f"{key.dtype} of shape {key.shape}")
  return key


def check_model(model) -> None:
  """A hashable model with callable ``encode``, ``manipulate`` and ``decode``."""
  for f in ("encode", "manipulate", "decode"):
    if not callable(getattr(model, f, None)):
      raise ValueError(f"model must have callable encode, manipulate and decode (an "
                       f"emdjax.model.emd.Model), got {type(model).__name__} without {f!r}")
  try:
    hash(model)
  except TypeError as e:
    raise ValueError("model must be hashable (a NamedTuple of functions); it is a static "
                     "argument of the jitted planner") from e


@functools.lru_cache(maxsize=256)
def _model_signature(model, treedef, leaves, voxels):
  """Shapes of E, M, D on these input shapes; raises ValueError on a mismatch."""
  params = treedef.unflatten([jax.ShapeDtypeStruct(s, d) for s, d in leaves])
  start = jax.ShapeDtypeStruct(*voxels)
  try:
    latent = jax.eval_shape(model.encode, params, start)
  except Exception as e:  # noqa: BLE001 - re-raised with the arguments named
    raise ValueError(
        f"model.encode failed on start voxels of shape {start.shape} ({start.dtype}): "
        f"either start/goal do not have the model's voxel shape or params come from "
        f"another model configuration. {type(e).__name__}: {e}") from e
  action = jax.ShapeDtypeStruct((ACTION_SIZE,), jnp.float32)
  try:
    nxt = jax.eval_shape(model.manipulate, params, latent, action)
  except Exception as e:  # noqa: BLE001
    raise ValueError(f"params do not match the model: model.manipulate failed on a latent "
                     f"of shape {latent.shape} and an action [6]. {type(e).__name__}: "
                     f"{e}") from e
  if getattr(nxt, "shape", None) != latent.shape:
    raise ValueError(f"params do not match the model: model.manipulate maps a latent of "
                     f"shape {latent.shape} to {getattr(nxt, 'shape', nxt)}")
  try:
    out = jax.eval_shape(model.decode, params, latent)
  except Exception as e:  # noqa: BLE001
    raise ValueError(f"params do not match the model: model.decode failed on a latent of "
                     f"shape {latent.shape}. {type(e).__name__}: {e}") from e
  if getattr(out, "shape", None) != start.shape:
    raise ValueError(f"start/goal have shape {start.shape} but the model's voxels (decoder "
                     f"output) have shape {getattr(out, 'shape', out)}")
  return latent.shape


def check_params(model, params, voxels: jax.ShapeDtypeStruct) -> None:
  """``params`` fit ``model`` on voxels of this spec (E, M and D trace on them)."""
  leaves, treedef = jax.tree.flatten(params)
  specs = []
  for leaf in leaves:
    s = spec(leaf, "params leaf")
    specs.append((s.shape, s.dtype))
  _model_signature(model, treedef, tuple(specs), (voxels.shape, _as_float(voxels.dtype)))


def _as_float(dtype) -> np.dtype:
  return np.dtype(dtype) if np.issubdtype(dtype, np.floating) else np.dtype(np.float32)


def check_task(model, params, start, goal, config, batched: bool = False):
  """The arguments of one planning task (or ``batched``: B of them): config, model,
  start and goal voxels of one shape, params that fit; the start's spec."""
  check_config(config)
  check_model(model)
  s = check_voxels(start, "starts" if batched else "start", batched)
  g = check_voxels(goal, "goals" if batched else "goal", batched)
  if s.shape != g.shape:
    raise ValueError(f"{'goals' if batched else 'goal'} has shape {g.shape} but "
                     f"{'starts' if batched else 'start'} has shape {s.shape}")
  one = jax.ShapeDtypeStruct(s.shape[1:] if batched else s.shape, s.dtype)
  check_params(model, params, one)
  return s


def check_prediction(model, params, start, actions) -> None:
  """``predict``'s arguments: model, start voxels [X, Y, Z], actions [n, 6] with
  n >= 1, params that fit."""
  check_model(model)
  s = check_voxels(start, "start", False)
  a = spec(actions, "actions")
  if len(a.shape) != 2 or a.shape[1] != ACTION_SIZE or a.shape[0] < 1:
    raise ValueError(f"actions must have shape [n, 6] with n >= 1, got {a.shape}")
  check_params(model, params, s)
