"""Table 3: prediction and reconstruction scores of a trained EM*D net on a split.

For every example ``(s_i, m_i, s_i+1)`` of the split (augmented with rotation,
mirroring and grasp swap, never failure-to-grasp, as the paper's scores), the MSE and
binary error of ``D(E(s_i))``, ``D(E(s_i+1))`` and ``D(M(E(s_i), m_i))``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from emdjax.data import augment
from emdjax.data import config as data_config
from emdjax.data import dataset
from emdjax.eval import metrics
from emdjax.model import config as model_config_lib
from emdjax.train import losses

PATHWAYS = ("rec_before", "rec_after", "pred")
MEASURES = ("mse", "binary")


@functools.partial(jax.jit, static_argnames=("model_config", "voxel_config",
                                             "augment_config", "chunk"))
def _chunk_scores(params, split, key, start, *, model_config, voxel_config,
                  augment_config, chunk):
  if augment_config is None:
    batch, valid = augment.examples(split, voxel_config, start, chunk)
  else:
    batch, valid = augment.augmented_examples(key, split, voxel_config, augment_config,
                                              start, chunk)
  scores = jax.vmap(lambda b, a, c: losses.example_metrics(params, b, a, c, model_config))(
      batch.s_before, batch.action, batch.s_after)
  return scores, valid


def prediction_scores(params, split: dataset.Split,
                      model_config: model_config_lib.ModelConfig,
                      voxel_config: data_config.VoxelConfig,
                      key: jax.Array | None,
                      augment_config: data_config.AugmentConfig | None = data_config.AugmentConfig(),
                      chunk: int = 64, max_examples: int | None = None) -> dict[str, np.ndarray]:
  """Per-example scores over a split, evaluated in jitted chunks of one shape.

  Args:
    params: trained parameters.
    split: ``Split`` (NumPy memmaps or device arrays).
    model_config, voxel_config: static configs.
    key: augmentation key; ignored when ``augment_config`` is None (no augmentation).
    augment_config: which augmentations to apply (``failures`` is never used).
    chunk: examples per jitted call.
    max_examples: evaluate only the first examples of the split (None: all).

  Returns:
    ``{"<pathway>_<measure>": [E] float64, "loss_c": [E]}`` for the E examples.
  """
  split = dataset.Split(*(jnp.asarray(x) for x in split))
  total = augment.num_examples(split)
  if max_examples is not None:
    total = min(total, int(max_examples))
  if total < 1:
    raise ValueError("prediction_scores: the split has no examples")
  if key is None:
    key = jax.random.key(0)
  out: dict[str, list[np.ndarray]] = {}
  for start in range(0, total, chunk):
    scores, valid = _chunk_scores(params, split, key, start, model_config=model_config,
                                  voxel_config=voxel_config, augment_config=augment_config,
                                  chunk=chunk)
    keep = np.array(valid)
    keep[max(0, total - start):] = False
    for name, value in jax.device_get(scores).items():
      out.setdefault(name, []).append(np.asarray(value, np.float64)[keep])
  return {k: np.concatenate(v) for k, v in out.items()}


def summarize_scores(scores: dict[str, np.ndarray]) -> dict[str, dict[str, dict[str, float]]]:
  """``{measure: {pathway: {mean, std, median, n}}}`` from ``prediction_scores``."""
  return {m: {p: metrics.summarize(scores[f"{p}_{m}"]) for p in PATHWAYS} for m in MEASURES}
