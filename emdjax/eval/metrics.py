"""Error measures of the paper (Results sections) and their summaries."""

from __future__ import annotations

import numpy as np

from emdjax.train import losses


# One definition of the paper's binary score, shared with training's Table 3 metrics.
binary_error = losses.binary_error


def summarize(values) -> dict[str, float]:
  """Mean, standard deviation (population, as the paper's tables), median and count."""
  x = np.asarray(values, dtype=np.float64).reshape(-1)
  if x.size == 0:
    raise ValueError("summarize() needs at least one value")
  if not np.all(np.isfinite(x)):
    raise ValueError(f"summarize() got {int(np.sum(~np.isfinite(x)))} non-finite values")
  return {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)),
          "n": int(x.size)}
