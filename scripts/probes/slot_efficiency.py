"""Share of busy slot-steps for MJX rounds: fixed batches vs refilled slots.

The generator's displacements (uniform in [-1.4, 1.4]^2) give each manipulation its
step count (move + settle). For a round of W worlds on S slots this prints the share
of slot-steps that step a live manipulation when the round runs as

* random batches of S (each batch runs to its longest manipulation),
* batches of S sorted by duration (the generator before session 4),
* refilled slots (``MjxSimulator`` since session 4): longest first, a slot takes the
  next manipulation at the end of the chunk (one frame of steps) it finished in.

  python scripts/probes/slot_efficiency.py            # W = 1450, 2900; S = 512
"""
import heapq
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from emdjax.sim import manipulation as manip  # pylint: disable=wrong-import-position
from emdjax.sim.config import SimConfig  # pylint: disable=wrong-import-position


def batched(steps: np.ndarray, slots: int) -> float:
  padded = sum(steps[i:i + slots].max() * slots for i in range(0, len(steps), slots))
  return steps.sum() / padded


def refilled(steps: np.ndarray, slots: int, chunk: int) -> float:
  free = [0] * slots
  end = 0
  for s in np.sort(steps)[::-1]:
    finish = heapq.heappop(free) + int(np.ceil(s / chunk)) * chunk
    end = max(end, finish)
    heapq.heappush(free, finish)
  return steps.sum() / (slots * end)


def main(worlds=(1450, 2900), slots: int = 512, seed: int = 0):
  c = SimConfig()
  chunk = manip.steps_per_frame(c)
  g = np.random.default_rng(seed)
  for w in worlds:
    d = np.linalg.norm(g.uniform(-1.4, 1.4, (w, 2)), axis=1)
    steps = np.asarray(manip.num_move_steps(d, c)) + manip.num_settle_steps(c)
    print(f"{w} worlds on {slots} slots (mean {steps.mean():.0f} steps): random batches "
          f"{batched(steps, slots):.2f}, sorted batches {batched(np.sort(steps), slots):.2f}, "
          f"refilled {refilled(steps, slots, chunk):.2f}")


if __name__ == "__main__":
  main()
