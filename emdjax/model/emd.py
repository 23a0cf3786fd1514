"""The EM*D net: encoder E, manipulation module M, decoder D, and the EM^nD chain.

All public functions take unbatched inputs and a ``ModelConfig``; ``jax.vmap``
batches them, e.g. ``jax.vmap(encode, in_axes=(None, 0, None))(params, voxels, cfg)``.
Parameters are a plain dict ``{"encoder": ..., "manipulator": ..., "decoder": ...}``
of arrays (Flax Linen ``params`` collections), usable inside any JAX code.

Manipulation module M (paper Figure 2, Table 1). ``m_layers`` counts layers as
Table 1 does, input and output included, so M has ``m_layers - 1`` weight
transitions. The input layer is ``[latent (blue) | action (yellow)]``; each hidden
layer is ``[blue | green | yellow]`` (512 + 512 + 6; no yellow in C0); the output
layer is blue only. Transition ``k`` computes ``a = tanh(W_k [blue | green] + U_k
action + b_k)``; the blue section becomes ``blue + a_blue`` (fixed identity
connections; ``residual=False``, C1: ``a_blue``), green becomes ``a_green``, yellow
is the action again (C0: ``U_k`` exists only for ``k = 0``). With every mutable
weight and bias zero, M passes its input through. ``W`` and ``b`` start at
U[-m_init, m_init] and zero, ``U`` at U[-action_init, action_init].
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from emdjax.model import layers
from emdjax.model.config import ModelConfig

Params = dict[str, Any]
MODULES = ("encoder", "manipulator", "decoder")


class Encoder(nn.Module):
  """E: ``[N, X, Y, Z, 1]`` voxels -> ``[N, latent]`` (before discretization)."""

  config: ModelConfig

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    cfg = self.config
    for layer, features in enumerate(cfg.features):
      x = jnp.tanh(layers.PeriodicConv(features, layers.encoder_strides(layer), cfg.conv_init,
                                       cfg.compute_dtype,
                                       name=f"conv_{layer}")(x))
    return x.reshape(x.shape[0], -1)


class Decoder(nn.Module):
  """D: ``[N, latent]`` -> ``[N, X, Y, Z]`` voxels, mirroring the encoder."""

  config: ModelConfig

  @nn.compact
  def __call__(self, latent: jax.Array) -> jax.Array:
    cfg = self.config
    n = len(cfg.features)
    x = latent.reshape((latent.shape[0],) + layers.encoder_shapes(cfg.voxel_shape, n)[-1]
                       + (-1,))
    for layer, (name, kwargs, _) in enumerate(_up_conv_specs(cfg)):
      x = layers.PeriodicUpConv(**kwargs, name=name)(x)
      if layer < n - 1 or cfg.decoder_output == "tanh":
        x = jnp.tanh(x)
      else:
        x = jnp.clip(x, 0.0, 1.0)
    return x[..., 0]


def _up_conv_specs(cfg: ModelConfig) -> list[tuple[str, dict[str, Any], tuple[int, ...]]]:
  """The decoder's layers: ``(name, PeriodicUpConv fields, input spatial shape)``."""
  n = len(cfg.features)
  shapes = layers.encoder_shapes(cfg.voxel_shape, n)
  out_features = tuple(reversed(cfg.features[:-1])) + (1,)
  return [(f"upconv_{layer}",
           dict(features=features, out_shape=shapes[n - 1 - layer], mode=cfg.upsample,
                init_scale=cfg.conv_init, compute_dtype=cfg.compute_dtype),
           shapes[n - layer]) for layer, features in enumerate(out_features)]


class _DenseParams(nn.Module):
  """The parameters of one ``nn.Dense`` layer (same names: ``kernel``, ``bias``),
  returned instead of applied, so M can merge two of them into one matmul."""

  features: int
  init_scale: float
  use_bias: bool = True

  @nn.compact
  def __call__(self, in_features: int) -> tuple[jax.Array, jax.Array | None]:
    kernel = self.param("kernel", layers.uniform(self.init_scale),
                        (in_features, self.features), jnp.float32)
    bias = (self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
            if self.use_bias else None)
    return kernel, bias


def _has_action(config: ModelConfig, k: int) -> bool:
  """Whether M's transition ``k`` reads the action (C0: only the first)."""
  return k == 0 or config.action_every_layer


def _m_transitions(transitions, latent: jax.Array, action: jax.Array,
                   config: ModelConfig) -> jax.Array:
  """M's layers from their stacked ``(kernel, bias)`` pairs: transition ``k``'s kernel
  holds the state rows (``[blue | green]``), then the action rows where it reads the
  action, then zero rows up to its length (``prepare``'s alignment padding), and the
  input is stacked the same way, so each transition is one matmul. A ``None`` bias is
  folded into the kernel (``stack_transitions(fold_bias=True)``): the row after the
  action rows, which the stacked input meets with a 1."""
  size = config.latent_size
  blue, green = latent, None
  for k, (kernel, bias) in enumerate(transitions):
    parts = [blue] if green is None else [blue, green]
    if _has_action(config, k):
      parts.append(action.astype(blue.dtype))
    if bias is None:
      parts.append(jnp.ones(blue.shape[:-1] + (1,), blue.dtype))
    width = sum(p.shape[-1] for p in parts)
    inputs = jnp.concatenate(parts, axis=-1) if len(parts) > 1 else parts[0]
    if kernel.shape[0] > width:  # prepared: zero rows pad the contraction
      # A pad, not a concatenation with zeros: XLA fuses it with the next GEMM's
      # operand as it fuses its own padding (9 launches fewer per 3-step iteration).
      inputs = jnp.pad(inputs, [(0, 0)] * (inputs.ndim - 1) + [(0, kernel.shape[0] - width)])
    (inputs, kernel), acc = layers.cast_inputs(config.compute_dtype, inputs, kernel)
    z = jnp.matmul(inputs, kernel, preferred_element_type=acc)
    a = jnp.tanh(z if bias is None else z + bias)
    blue = blue + a[..., :size] if config.residual else a[..., :size]
    green = a[..., size:]
  return blue


class Manipulator(nn.Module):
  """M: ``[N, latent]``, ``[N, action]`` -> ``[N, latent]`` (before discretization).

  Layer ``k`` holds ``state_k`` (kernel from ``[blue | green]``, bias) and
  ``action_k`` (kernel from the action, no bias), and computes both products as one
  matmul of ``[blue | green | action]`` with the stacked kernels: one GEMM per layer
  instead of two (and one instead of two in the backward pass), which is what bounds
  the planner's latency (BUILD_NOTES.md, "Planner"). The matmul's operands are in
  ``config.compute_dtype`` (``layers.cast_inputs``); its output and M's state are
  float32 either way. ``prepare`` stacks the kernels once for many calls.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, latent: jax.Array, action: jax.Array) -> jax.Array:
    cfg = self.config
    size = cfg.latent_size
    num = cfg.m_layers - 1
    m = {}
    for k in range(num):
      width = size if k == num - 1 else 2 * size
      kernel, bias = _DenseParams(width, cfg.m_init, name=f"state_{k}")(
          size if k == 0 else 2 * size)
      m[f"state_{k}"] = {"kernel": kernel, "bias": bias}
      if _has_action(cfg, k):
        k_act, _ = _DenseParams(width, cfg.action_init, use_bias=False,
                                name=f"action_{k}")(action.shape[-1])
        m[f"action_{k}"] = {"kernel": k_act}
    return _m_transitions(stack_transitions(m), latent, action, cfg)


class Model(NamedTuple):
  """The three modules as unbatched functions with the configuration bound."""

  encode: Callable  # (params, voxels [X, Y, Z]) -> latent [L]
  manipulate: Callable  # (params, latent [L], action [A]) -> latent [L]
  decode: Callable  # (params, latent [L]) -> voxels [X, Y, Z]
  # Optional (params) -> params giving the same functions, computed once before many
  # calls (e.g. outside the planner's loop); None: use params as they are.
  prepare: Callable | None = None


def _check_shape(name: str, x: jax.typing.ArrayLike, shape: tuple[int, ...]) -> jax.Array:
  x = jnp.asarray(x)
  if x.shape != tuple(shape):
    raise ValueError(f"{name} must have shape {tuple(shape)} (unbatched; use jax.vmap for "
                     f"batches), got {x.shape}")
  return x


def _flax_init(key: jax.Array, config: ModelConfig) -> Params:
  k_enc, k_man, k_dec = jax.random.split(key, 3)
  # float32 dummies: parameters are float32 whatever the default dtype (x64 mode).
  voxels = jnp.zeros((1,) + config.voxel_shape + (1,), jnp.float32)
  latent = jnp.zeros((1, config.latent_size), jnp.float32)
  action = jnp.zeros((1, config.action_size), jnp.float32)
  return {
      "encoder": Encoder(config).init(k_enc, voxels)["params"],
      "manipulator": Manipulator(config).init(k_man, latent, action)["params"],
      "decoder": Decoder(config).init(k_dec, latent)["params"],
  }


def _init_scale(path: tuple[Any, ...], config: ModelConfig) -> float:
  """The paper's U[-scale, scale] range of one parameter (biases: 0)."""
  module, layer, name = (getattr(p, "key", p) for p in path)
  if name == "bias":
    return 0.0
  if module != "manipulator":
    return config.conv_init
  return config.action_init if layer.startswith("action_") else config.m_init


def abstract_params(config: ModelConfig) -> Params:
  """``jax.ShapeDtypeStruct`` tree of the parameters of ``config`` (no computation)."""
  return jax.eval_shape(functools.partial(_flax_init, config=config), jax.random.key(0))


def init(key: jax.Array, config: ModelConfig) -> Params:
  """Initial parameters ``{"encoder", "manipulator", "decoder"}``.

  Weights ~ U[-s, s] with the paper's ranges (E, D: ``conv_init``; M: ``m_init``,
  from the action inputs ``action_init``), biases zero. All of them are cut from one
  uniform draw (one RNG call compiles fast, where one per parameter takes tens of
  seconds on a small CPU); the modules' own initializers give the same ranges.
  """
  shapes = abstract_params(config)
  flat, treedef = jax.tree_util.tree_flatten_with_path(shapes)
  total = sum(int(np.prod(s.shape)) for _, s in flat)
  noise = jax.random.uniform(key, (total,), jnp.float32, -1.0, 1.0)
  leaves, offset = [], 0
  for path, s in flat:
    size = int(np.prod(s.shape))
    leaves.append(noise[offset:offset + size].reshape(s.shape) * _init_scale(path, config))
    offset += size
  return jax.tree.unflatten(treedef, leaves)


def encode(params: Params, voxels: jax.typing.ArrayLike, config: ModelConfig) -> jax.Array:
  """E (eq. 1), discretized unless ``config.discretize`` is False.

  Args:
    params: model parameters (``init``).
    voxels: [X, Y, Z] float occupancy in [0, 1], ``config.voxel_shape``.
    config: the model configuration.

  Returns:
    latent: [L] with ``L = config.latent_size``.
  """
  voxels = _check_shape("voxels", voxels, config.voxel_shape)
  latent = Encoder(config).apply({"params": params["encoder"]}, voxels[None, ..., None])[0]
  return layers.discretize(latent, config.resolution) if config.discretize else latent


def manipulate(params: Params, latent: jax.typing.ArrayLike, action: jax.typing.ArrayLike,
               config: ModelConfig) -> jax.Array:
  """M (eq. 2), discretized unless ``config.discretize`` is False.

  Args:
    params: model parameters.
    latent: [L] encoded state.
    action: [A] manipulation ``(g1x, g1y, g2x, g2y, dx, dy)``.
    config: the model configuration.

  Returns:
    latent: [L], the predicted encoding of the resulting state.
  """
  latent = _check_shape("latent", latent, (config.latent_size,))
  action = _check_shape("action", action, (config.action_size,))
  m = params["manipulator"]
  if PREPARED in m:
    with jax.named_scope("Manipulator"):  # as Flax names the module's ops
      out = _m_transitions(m[PREPARED], latent, action, config)
  else:
    out = Manipulator(config).apply({"params": m}, latent[None], action[None])[0]
  return layers.discretize(out, config.resolution) if config.discretize else out


PREPARED = "prepared_transitions"  # M's key for stacked transitions
# Contraction lengths are padded to a multiple of this. XLA's H100 GEMMs pad an
# unaligned contraction themselves (1030 -> 1056), inside a loop every iteration;
# with 16 (1030 -> 1040) they still padded 1040 to 1056 there.
K_ALIGN = 32


def prepare(params: Params, config: ModelConfig) -> Params:
  """``params`` with M's kernels stacked once: ``manipulate`` then computes the same
  function (up to float summation order) without re-stacking them per call.

  M's transition ``k`` multiplies ``[blue | green | action]`` by ``[state_k; action_k]``
  (one GEMM). Built inside ``manipulate``, that stacking would be repeated by every
  call, and XLA does not hoist it out of a loop: compiled for an H100, the planner's
  3-step search would then copy all nine stacked kernels of C4's M twice in every
  iteration (a padded copy for the forward GEMMs, a concatenated one for the
  backward): 18 of 132 kernel launches and ~135 MB of copying per iteration.
  With the kernels prepared before the loop it launches 114 and copies none of them
  (``experiments/benchmark.py --task=kernels``; BUILD_NOTES.md, "Kernel launches"). The
  stacked kernels' contraction is zero-padded to a multiple of 32 (as XLA's GPU GEMMs
  pad it anyway) and cast to ``config.compute_dtype``.

  The decoder's GEMM up-convolutions get their GEMM weights built once likewise
  (``layers.PeriodicUpConv.prepared``; its ``kernel`` is replaced by the
  ``phase_weight``), for the voxel planner, which decodes in every iteration. Encoder
  parameters are passed through. Not for training: gradients would reach the
  prepared copies, not the parameters they were built from.

  Args:
    params: model parameters (``init``).
    config: the model configuration.

  Returns:
    params with ``params["manipulator"]`` replaced by the stacked transitions and the
    decoder's up-convolution kernels by their GEMM weights (where it has any).
  """
  m = params["manipulator"]
  if PREPARED in m:
    return params
  decoder = dict(params["decoder"])
  for name, kwargs, in_shape in _up_conv_specs(config):
    layer = decoder[name]
    w = layers.PeriodicUpConv(**kwargs).prepared(layer["kernel"], in_shape)
    if w is not None:
      decoder[name] = {layers.PHASE_WEIGHT: w, "bias": layer["bias"]}
  transitions = []
  for kernel, bias in stack_transitions(m, K_ALIGN):
    (kernel,), _ = layers.cast_inputs(config.compute_dtype, kernel)
    transitions.append((kernel, bias))
  return {**params, "manipulator": {PREPARED: tuple(transitions)}, "decoder": decoder}


def stack_transitions(m: Params, align: int = 1, fold_bias: bool = False
                      ) -> tuple[tuple[jax.Array, jax.Array | None], ...]:
  """M's parameters (``params["manipulator"]``) as one ``(kernel, bias)`` per
  transition, the form ``manipulate`` also takes as ``{PREPARED: transitions}``.

  Transition ``k``'s kernel is ``[state_k; action_k]`` (the action rows where it reads
  the action), then zero rows up to a multiple of ``align`` rows; ``bias`` is
  ``state_k``'s. With ``fold_bias`` the bias is one more row after the action rows
  (before the zeros) and ``None`` takes its place: the GEMM then adds it (its input
  has a 1 there), and its gradient is that row of the kernel's. Kernels keep their
  dtype. ``unstack_transitions`` inverts it.
  """
  transitions = []
  for k in range(sum(name.startswith("state_") for name in m)):
    kernel, bias = m[f"state_{k}"]["kernel"], m[f"state_{k}"]["bias"]
    rows = [kernel]
    if f"action_{k}" in m:
      rows.append(m[f"action_{k}"]["kernel"])
    if fold_bias:
      rows.append(bias[None].astype(kernel.dtype))
      bias = None
    if len(rows) > 1:
      kernel = jnp.concatenate(rows, axis=0)
    if kernel.shape[0] % align:
      kernel = jnp.pad(kernel, ((0, -kernel.shape[0] % align), (0, 0)))
    transitions.append((kernel, bias))
  return tuple(transitions)


def unstack_transitions(transitions, like: Params) -> Params:
  """M's parameter tree from ``stack_transitions``' output; ``like`` is an M tree (or
  its ``jax.ShapeDtypeStruct``s) giving the layers and their shapes."""
  m = {}
  for k, (kernel, bias) in enumerate(transitions):
    rows = like[f"state_{k}"]["kernel"].shape[0]
    end = rows + (like[f"action_{k}"]["kernel"].shape[0] if f"action_{k}" in like else 0)
    if bias is None:  # folded: the row after the action rows
      bias = kernel[end].astype(like[f"state_{k}"]["bias"].dtype)
    m[f"state_{k}"] = {"kernel": kernel[:rows], "bias": bias}
    if f"action_{k}" in like:
      m[f"action_{k}"] = {"kernel": kernel[rows:end]}
  return m


def decode(params: Params, latent: jax.typing.ArrayLike, config: ModelConfig) -> jax.Array:
  """D (eq. 3).

  Args:
    params: model parameters.
    latent: [L].
    config: the model configuration.

  Returns:
    voxels: [X, Y, Z] float; in (-1, 1) for ``decoder_output="tanh"``, [0, 1] for
    ``"clip"``.
  """
  latent = _check_shape("latent", latent, (config.latent_size,))
  return Decoder(config).apply({"params": params["decoder"]}, latent[None])[0]


def rollout(params: Params, latent: jax.typing.ArrayLike, actions: jax.typing.ArrayLike,
            config: ModelConfig) -> jax.Array:
  """M applied ``n`` times in a ``lax.scan`` (``n`` static, from ``actions``' shape).

  Args:
    params: model parameters.
    latent: [L] start encoding.
    actions: [n, A] manipulations, applied in order.
    config: the model configuration.

  Returns:
    latents: [n, L]; row ``i`` is the encoding after manipulation ``i``.
  """
  latent = _check_shape("latent", latent, (config.latent_size,))
  actions = jnp.asarray(actions)
  if actions.ndim != 2 or actions.shape[1] != config.action_size:
    raise ValueError(f"actions must have shape [n, {config.action_size}], got {actions.shape}")

  def step(c, action):
    c = manipulate(params, c, action, config)
    return c, c

  return jax.lax.scan(step, latent, actions)[1]


def predict(params: Params, voxels: jax.typing.ArrayLike, actions: jax.typing.ArrayLike,
            config: ModelConfig) -> jax.Array:
  """``D(M^n(E(s)))``: the predicted state after ``n`` manipulations.

  Args:
    params: model parameters.
    voxels: [X, Y, Z] start state.
    actions: [n, A] manipulations (``n = 0`` gives the reconstruction ``D(E(s))``).
    config: the model configuration.

  Returns:
    voxels: [X, Y, Z] predicted final state.
  """
  latent = encode(params, voxels, config)
  actions = jnp.asarray(actions)
  if actions.ndim == 2 and actions.shape[0] == 0 and actions.shape[1] == config.action_size:
    return decode(params, latent, config)
  return decode(params, rollout(params, latent, actions, config)[-1], config)


@dataclasses.dataclass(frozen=True)
class _Bound:
  """``fn`` with ``config`` bound; equal and hashing alike for equal configs, so two
  ``make_model(config)`` calls hit the same jit cache entry (``functools.partial``
  compares by identity and made every call a new compile)."""

  fn: Callable
  config: ModelConfig

  def __call__(self, *args):
    return self.fn(*args, config=self.config)


def make_model(config: ModelConfig) -> Model:
  """The ``Model`` of ``config``: ``encode``, ``manipulate``, ``decode`` bound to it."""
  return Model(encode=_Bound(encode, config), manipulate=_Bound(manipulate, config),
               decode=_Bound(decode, config), prepare=_Bound(prepare, config))


def param_count(params: Params) -> int:
  """Number of scalar parameters."""
  return sum(int(x.size) for x in jax.tree.leaves(params))


def check_params(params: Params, config: ModelConfig) -> None:
  """Raises ValueError naming the first leaf whose path, shape or dtype differs from
  the parameters of ``config`` (e.g. parameters of another configuration)."""
  want = dict(jax.tree_util.tree_flatten_with_path(abstract_params(config))[0])
  try:
    have = dict(jax.tree_util.tree_flatten_with_path(params)[0])
  except Exception as e:  # not a pytree at all
    raise ValueError(f"params is not a parameter tree: {e}") from e
  name = jax.tree_util.keystr
  missing = [name(p) for p in want if p not in have]
  extra = [name(p) for p in have if p not in want]
  if missing or extra:
    raise ValueError(f"params do not match the ModelConfig: missing {missing[:5]}, "
                     f"unexpected {extra[:5]}")
  for path, w in want.items():
    h = have[path]
    if tuple(jnp.shape(h)) != w.shape or jnp.result_type(h) != w.dtype:
      raise ValueError(f"params{name(path)} has shape {tuple(jnp.shape(h))} "
                       f"{jnp.result_type(h)}, the ModelConfig needs {w.shape} {w.dtype}")
