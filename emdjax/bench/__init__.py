"""emdjax.bench: the speed benchmarks of ``experiments/benchmark.py`` and their tools.

Modules (imported explicitly; only ``sim`` needs MuJoCo):

* ``hlo``: kernel launches of a compiled XLA program, counted from its HLO text.
* ``flops``: FLOPs of one plan search, from the model's layer sizes.
* ``common``: what the tasks share: timing, peak memory, a synthetic dataset split,
  the Markdown table of the rows.
* ``sim``: simulator throughput (``--task=sim``).
* ``train``: training steps/s (``--task=train``) and where a step's time goes
  (``--task=train_parts``).
* ``plan``: plan latency and ``plan_batch`` throughput (``--task=plan``).
* ``kernels``: launches per training step and per planner iteration
  (``--task=kernels``).

Each task function returns its rows (one dict per measurement) and prints each row
as one JSON line when it is made.
"""

from __future__ import annotations
