"""Share of busy slot-steps for MJX rounds: fixed batches vs refilled slots.

The generator's displacements (uniform in [-1.4, 1.4]^2) give each manipulation its
step count (move + settle). For a round of W worlds on S slots this prints the share
of slot-steps that step a live manipulation when the round runs as

* random batches of S (each batch runs to its longest manipulation),
* batches of S sorted by duration,
* refilled slots (``MjxSimulator``'s scheduler): longest first, a slot takes the
  next manipulation at the end of the chunk (one frame of steps) it finished in.

Then, for whole pools of 3-manipulation sequences with redraws (each manipulation
fails the rest check with probability ``p``; a failed sequence starts over from flat),
the busy share when the pool runs

* in rounds: manipulation j of every live sequence in
  one refilled call, then j + 1, then the failed sequences again in a new pass,
* streamed (``MjxSimulator.stream``, the generator's schedule): a freed slot takes the next ready
  manipulation of any sequence, in pool order.

A model of the schedule only: every slot-step counts the same, busy or idle.

  python scripts/probes/slot_efficiency.py   # W = 1450, 2900; S = 512; p = 0.1, 0.02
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


def _steps(g, n: int, c: SimConfig) -> np.ndarray:
  d = np.linalg.norm(g.uniform(-1.4, 1.4, (n, 2)), axis=1)
  return np.asarray(manip.num_move_steps(d, c)) + manip.num_settle_steps(c)


def pool_rounds(g, sequences: int, slots: int, chunk: int, p: float, length: int,
                c: SimConfig) -> float:
  """Busy share of a pool run in rounds, redrawn sequences in later passes."""
  busy = total = 0
  pending = sequences
  while pending:
    alive = pending
    for _ in range(length):
      if not alive:
        break
      steps = _steps(g, alive, c)
      share = refilled(steps, slots, chunk)
      busy += steps.sum()
      total += steps.sum() / share
      alive -= int((g.random(alive) < p).sum())
    pending -= alive
  return busy / total


def pool_streamed(g, sequences: int, slots: int, chunk: int, p: float, length: int,
                  c: SimConfig) -> float:
  """Busy share of a pool streamed through refilled slots (frame granularity)."""
  ready = list(range(sequences))  # a heap of sequence indices: pool order
  step = [0] * sequences
  running = []  # (finish time, sequence)
  free, t, busy = slots, 0, 0
  while ready or running:
    while free and ready:
      i = heapq.heappop(ready)
      s = int(_steps(g, 1, c)[0])
      busy += s
      heapq.heappush(running, (t + int(np.ceil(s / chunk)) * chunk, i))
      free -= 1
    t = running[0][0]
    while running and running[0][0] == t:
      _, i = heapq.heappop(running)
      free += 1
      step[i] = 0 if g.random() < p else step[i] + 1
      if step[i] < length:
        heapq.heappush(ready, i)
  return busy / (slots * t)


def main(worlds=(1450, 2900), slots: int = 512, seed: int = 0, pools=(1000, 2900),
         fails=(0.1, 0.02)):
  c = SimConfig()
  chunk = manip.steps_per_frame(c)
  g = np.random.default_rng(seed)
  for w in worlds:
    d = np.linalg.norm(g.uniform(-1.4, 1.4, (w, 2)), axis=1)
    steps = np.asarray(manip.num_move_steps(d, c)) + manip.num_settle_steps(c)
    print(f"{w} worlds on {slots} slots (mean {steps.mean():.0f} steps): random batches "
          f"{batched(steps, slots):.2f}, sorted batches {batched(np.sort(steps), slots):.2f}, "
          f"refilled {refilled(steps, slots, chunk):.2f}")
  for n in pools:
    for p in fails:  # the same random stream for both schedules (redraw tails vary)
      rounds = pool_rounds(np.random.default_rng(seed), n, slots, chunk, p, 3, c)
      streamed = pool_streamed(np.random.default_rng(seed), n, slots, chunk, p, 3, c)
      print(f"pool of {n} sequences x 3 on {slots} slots, each manipulation redrawn with "
            f"p = {p} ({1 - (1 - p) ** 3:.0%} of sequences): rounds {rounds:.2f}, "
            f"streamed {streamed:.2f}")


if __name__ == "__main__":
  main()
