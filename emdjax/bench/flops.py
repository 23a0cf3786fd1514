"""FLOPs of one plan search (``plan_flops``) from the model's layer sizes.

The planner's iterations are counted in multiply-adds (2 FLOPs each) of M's dense
layers, forward and input-gradient, and of E and D's convolutions
(``manipulator_sizes``, ``conv_flops``); ``experiments/benchmark.py --task=plan``
reports achieved TFLOP/s from them and ``experiments/search_budget.py`` the GFLOP per
plan of each budget.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from emdjax import perf as perf_lib
from emdjax.plan import checks
from emdjax.plan.config import PlanConfig


class PlanFlops(NamedTuple):
  """FLOPs (multiply-add = 2) of one plan search, from ``plan_flops``.

  Attributes:
    per_iteration: one iteration, all instances: loss forward plus the backward
      pass for the action gradient (input gradients only; no weight gradients).
    setup: encoding start (and goal, latent mode) plus the final
      ``D(M^n(E(start), plan))``.
    max_total: ``setup + max_iterations * per_iteration``.
  """

  per_iteration: int
  setup: int
  max_total: int


def manipulator_sizes(model_config) -> list[tuple[int, int]]:
  """(fan_in, fan_out) of M's dense layers as Table 1 describes them.

  ``m_layers`` counts layers as Table 1 does (input and output included), so M has
  ``m_layers - 1`` weight layers: the first maps ``[latent, action]`` (L + 6) to the
  hidden width 2L (state section + free section), the middle ones map
  ``[hidden, action]`` (2L + 6; 2L without ``action_every_layer``) to 2L, the last
  maps it to L. For C4: 518 -> 1024, 7 x (1030 -> 1024), 1030 -> 512.
  """
  lat, act = model_config.latent_size, model_config.action_size
  k = model_config.m_layers - 1
  mid_in = 2 * lat + (act if model_config.action_every_layer else 0)
  sizes = []
  for i in range(k):
    fan_in = lat + act if i == 0 else mid_in
    fan_out = lat if i == k - 1 else 2 * lat
    sizes.append((fan_in, fan_out))
  return sizes


def conv_flops(model_config) -> tuple[int, int]:
  """Forward FLOPs of E and of D for one state, from the ``ModelConfig``.

  E: 3x3x3 'SAME' convolutions, stride 2x2x1 then 2x2x2 (Table 1), each
  ``2 * 27 * c_in * c_out * output_voxels``. D mirrors E layer by layer. With
  ``upsample="transpose"`` a layer is counted as the convolution it transposes
  (``2 * 27 * c_in * c_out * input_voxels``: the inserted zeros are not work); with
  ``"resize"`` (repeat, then a stride-1 convolution) it costs
  ``2 * 27 * c_in * c_out * output_voxels``.
  """
  shapes = [tuple(model_config.voxel_shape)]
  for i in range(len(model_config.features)):
    stride = (2, 2, 1) if i == 0 else (2, 2, 2)
    shapes.append(tuple(math.ceil(s / st) for s, st in zip(shapes[-1], stride)))
  resize = getattr(model_config, "upsample", "transpose") == "resize"
  channels = (1,) + tuple(model_config.features)
  enc = dec = 0
  for i in range(len(model_config.features)):
    macs = 27 * channels[i] * channels[i + 1]
    enc += 2 * macs * math.prod(shapes[i + 1])
    dec += 2 * macs * math.prod(shapes[i] if resize else shapes[i + 1])
  return enc, dec


def plan_flops(model: Any, n: int, config: PlanConfig = PlanConfig(), *,
               encoder_flops: int | None = None,
               decoder_flops: int | None = None,
               perf: perf_lib.PerfConfig | None = None) -> PlanFlops:
  """FLOPs of one plan search.

  With ``S = sum_l fan_in_l * fan_out_l`` over M's dense layers, ``I`` instances,
  ``E``/``D`` the forward FLOPs of encoder/decoder for one state:

    latent mode:  per_iteration = I * n * (2S + 2S)            (forward + input grads)
                  setup = 2 E + n * 2S + D
    voxel mode:   per_iteration = I * (n * 4S + 2 D)
                  setup = E + n * 2S + D

  With ``perf.grad_mode="forward"`` the 6 n tangents ride along every forward operation
  instead of one backward pass: per_iteration = I * (1 + 6 n) * n * 2S (latent) or
  I * (1 + 6 n) * (n * 2S + D) (voxel).

  Elementwise work (tanh, discretization, losses, iRprop-) is left out (< 1%). C4,
  n = 3, I = 10: S = 8,440,832, so a latent-mode iteration is 1.013 GFLOP and 100
  iterations 101 GFLOP.

  Args:
    model: a ``ModelConfig`` or a sequence of M's dense ``(fan_in, fan_out)``.
    n: plan length.
    config: ``mode``, ``num_instances`` and ``max_iterations`` are used.
    encoder_flops, decoder_flops: forward FLOPs of E and D for one state; computed
      by ``conv_flops`` when ``model`` is a ``ModelConfig`` and not given.
    perf: its ``grad_mode`` (None: ``perf.resolve()``'s).

  Returns:
    ``PlanFlops``.
  """
  n = checks.check_n(n)
  checks.check_config(config)
  if hasattr(model, "m_layers"):
    sizes = manipulator_sizes(model)
    enc, dec = conv_flops(model)
    encoder_flops = enc if encoder_flops is None else encoder_flops
    decoder_flops = dec if decoder_flops is None else decoder_flops
  else:
    sizes = [(int(a), int(b)) for a, b in model]
  encoder_flops = 0 if encoder_flops is None else int(encoder_flops)
  if decoder_flops is None:
    if config.mode == "voxel":
      raise ValueError("decoder_flops is required in voxel mode when model is a list of "
                       "dense sizes")
    decoder_flops = 0
  forward = perf_lib.or_resolve(perf).grad_mode == "forward"
  s = sum(a * b for a, b in sizes)
  i = config.num_instances
  rows = 1 + 6 * n  # forward mode: the primal and one tangent per plan number
  if config.mode == "latent":
    per_it = i * rows * n * 2 * s if forward else i * n * 4 * s
    setup = 2 * encoder_flops + n * 2 * s + decoder_flops
  else:
    per_it = (i * rows * (n * 2 * s + decoder_flops) if forward
              else i * (n * 4 * s + 2 * decoder_flops))
    setup = encoder_flops + n * 2 * s + decoder_flops
  return PlanFlops(per_iteration=per_it, setup=setup,
                   max_total=setup + config.max_iterations * per_it)


__all__ = ["PlanFlops", "conv_flops", "manipulator_sizes", "plan_flops"]
