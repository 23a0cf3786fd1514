"""Configuration of the EM*D network (paper, System Architecture and Table 1)."""

from __future__ import annotations

import dataclasses

from emdjax import _validate as v


COMPUTE_DTYPES = ("float32", "bfloat16")  # ModelConfig.compute_dtype values (layers.cast_inputs)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Encoder / manipulator / decoder architecture. Defaults: the paper's C4.

  Where the paper is silent (BUILD_NOTES.md, "Model and training", has the measurements):
  z is zero-padded (only x and y are periodic); the decoder up-samples with a
  periodic transposed convolution (``upsample="transpose"``) or by repeating voxels
  before a periodic stride-1 convolution (``"resize"``); its last layer applies
  ``decoder_output`` ("tanh" like every other layer, or "clip" to [0, 1]); biases
  exist and start at zero.
  """

  features: tuple[int, ...] = (32, 32, 64, 128, 256, 512)  # encoder maps; decoder reversed
  voxel_shape: tuple[int, int, int] = (32, 32, 16)
  m_layers: int = 10  # layers of M counted as in Table 1 (input and output included)
  residual: bool = True  # C1: False
  action_every_layer: bool = True  # C0: False
  discretize: bool = True  # C3: False
  resolution: int = 16  # discretization grain: round(res * x) / res
  conv_init: float = 0.05  # E and D weights ~ U[-conv_init, conv_init]
  m_init: float = 0.001  # M weights ~ U[-m_init, m_init]
  action_init: float = 0.05  # weights from M's action inputs
  action_size: int = 6
  upsample: str = "transpose"  # decoder up-convolution: "transpose" or "resize"
  decoder_output: str = "tanh"  # decoder's last activation: "tanh" or "clip" ([0, 1])
  # Operand dtype of E's and D's convolutions and M's matrix products: "float32" (the
  # numbers of the paper's model) or "bfloat16" (operands rounded to bfloat16,
  # products accumulated and returned in float32; parameters, activations, losses and
  # gradients stay float32, so the parameter tree and checkpoints are the same).
  compute_dtype: str = "float32"

  def __post_init__(self):
    if not isinstance(self.features, tuple) or not self.features or not all(
        isinstance(f, int) and f >= 1 for f in self.features):
      raise ValueError(f"ModelConfig.features must be a non-empty tuple of positive ints, "
                       f"got {self.features!r}")
    if (not isinstance(self.voxel_shape, tuple) or len(self.voxel_shape) != 3 or
        not all(isinstance(s, int) and s >= 1 for s in self.voxel_shape)):
      raise ValueError(f"ModelConfig.voxel_shape must be a tuple of 3 positive ints, "
                       f"got {self.voxel_shape!r}")
    v.integer_at_least(self, "m_layers", 2)
    v.integer_at_least(self, "resolution", 1)
    v.integer_at_least(self, "action_size", 1)
    v.positive(self, "conv_init", "m_init", "action_init")
    v.one_of(self, "upsample", ("transpose", "resize"))
    v.one_of(self, "decoder_output", ("tanh", "clip"))
    v.one_of(self, "compute_dtype", COMPUTE_DTYPES)

  @property
  def latent_size(self) -> int:
    return self.features[-1]
