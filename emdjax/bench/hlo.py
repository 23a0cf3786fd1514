"""Kernel launches of a compiled XLA program, counted from its HLO text.

At the batch sizes of this project (16 training examples, 10 search instances) a GPU
step is bound by kernel launches, not by FLOPs (BUILD_NOTES.md, "Planner"): the
planner's iteration time on an H100 was ~3.2 us per launch. So the number of
kernels a jitted step launches is a speed measure that needs no GPU to read:
``jax.jit(f).lower(...).compile().as_text()`` lists, per executed computation, the
fusions, library calls and copies that each become one launch, and
``deviceless_gpu_sharding`` compiles for an H100 on a machine without one.

``count(text)`` walks the program from its entry through ``while`` (with XLA's known
trip count where it has one), ``conditional`` and ``call`` instructions and counts the
launching instructions of each computation it reaches; fused computations are part
of the fusion that calls them and are not counted apart.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os
import re
from typing import Any

# Instructions that launch nothing: buffers, tuple plumbing, aliasing, waits.
NO_LAUNCH = frozenset({
    "parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
    "opt-barrier", "partition-id", "replica-id", "add-dependency", "domain", "iota-done",
})

_COMPUTATION = re.compile(r"^(ENTRY )?%(\S+) .*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%(\S+) = .*? ([a-z][a-z0-9-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"')


@dataclasses.dataclass(frozen=True)
class Loop:
  """One ``while``: its trip count (None where XLA does not know it) and the counts of
  one iteration's body and condition."""

  trip_count: int | None
  body: "Counts"
  condition: "Counts"

  def per_iteration(self, unknown_trips: int = 1) -> int:
    """Launches of one iteration: body and condition, their own loops expanded."""
    return self.body.total(unknown_trips) + self.condition.total(unknown_trips)


@dataclasses.dataclass(frozen=True)
class Counts:
  """Launching instructions of one computation, outside its loops, and its loops.

  Attributes:
    name: the computation's name in the HLO text.
    launches: launching instructions in the computation itself (loops excluded;
      ``call`` and ``conditional`` bodies included, the largest branch for the latter).
    by_opcode: ``launches`` per opcode (``fusion``, ``custom-call``, ``copy``, ...).
    by_scope: ``launches`` per JAX name scope, from each instruction's ``op_name``
      (e.g. ``.../jvp(Manipulator)``); see ``scope_key``.
    loops: the ``while`` loops it runs, in program order.
  """

  name: str
  launches: int
  by_opcode: dict[str, int]
  by_scope: dict[str, int]
  loops: tuple[Loop, ...]

  def total(self, unknown_trips: int = 1) -> int:
    """Launches of one execution, every loop expanded by its trip count (a loop of
    unknown trip count counts ``unknown_trips`` iterations)."""
    return self.launches + sum(
        (loop.trip_count if loop.trip_count is not None else unknown_trips)
        * loop.per_iteration(unknown_trips) for loop in self.loops)

  def largest_loop(self) -> Loop | None:
    """The loop whose one iteration launches the most (searching nested loops too)."""
    best = None
    stack = list(self.loops)
    while stack:
      loop = stack.pop()
      if best is None or loop.per_iteration() > best.per_iteration():
        best = loop
      stack.extend(loop.body.loops)
    return best

  def as_dict(self) -> dict[str, Any]:
    """A JSON-ready view (nested loops included)."""
    return {"name": self.name, "launches": self.launches, "total": self.total(),
            "by_opcode": dict(self.by_opcode), "by_scope": dict(self.by_scope),
            "loops": [{"trip_count": l.trip_count, "per_iteration": l.per_iteration(),
                       "body": l.body.as_dict(), "condition": l.condition.as_dict()}
                      for l in self.loops]}


def scope_key(op_name: str, depth: int = 3) -> str:
  """A short name scope: the ``op_name`` path without its ``jit(...)`` wrappers and
  loop markers, its last ``depth`` parts kept, digits folded (``state_3`` ->
  ``state_#``)."""
  parts = [p for p in op_name.split("/")
           if p and not p.startswith("jit(") and p not in ("while", "body", "cond",
                                                             "closed_call")]
  return re.sub(r"\d+", "#", "/".join(parts[-depth:])) or "(none)"


def parse(text: str) -> tuple[dict[str, list[tuple[str, str]]], str]:
  """``{computation: [(opcode, line), ...]}`` and the entry computation's name."""
  computations: dict[str, list[tuple[str, str]]] = {}
  current, entry = None, None
  for line in text.splitlines():
    m = _COMPUTATION.match(line)
    if m:
      current = m.group(2)
      computations[current] = []
      if m.group(1):
        entry = current
      continue
    if line.startswith("}"):
      current = None
      continue
    if current is not None:
      m = _INSTRUCTION.match(line)
      if m:
        computations[current].append((m.group(2), line))
  if entry is None:
    raise ValueError("no ENTRY computation in the HLO text (pass the text of a compiled "
                     "program: jax.jit(f).lower(...).compile().as_text())")
  return computations, entry


def _called(line: str, attribute: str) -> list[str]:
  m = re.search(attribute + r"=\{([^}]*)\}", line)
  if m:
    return re.findall(r"%([^,\s}]+)", m.group(1))
  m = re.search(attribute + r"=%([^,\s}]+)", line)
  return [m.group(1)] if m else []


def _count(computations, name: str) -> Counts:
  if name not in computations:
    raise ValueError(f"the HLO text calls computation {name!r}, which it does not define")
  by_opcode: collections.Counter = collections.Counter()
  by_scope: collections.Counter = collections.Counter()
  loops = []

  def absorb(sub: Counts) -> None:
    by_opcode.update(sub.by_opcode)
    by_scope.update(sub.by_scope)
    loops.extend(sub.loops)

  for opcode, line in computations[name]:
    if opcode in NO_LAUNCH or opcode.endswith("-done"):
      continue
    if opcode == "while":
      trip = _TRIP.search(line)
      loops.append(Loop(int(trip.group(1)) if trip else None,
                        _count(computations, _called(line, "body")[0]),
                        _count(computations, _called(line, "condition")[0])))
    elif opcode == "call":
      absorb(_count(computations, _called(line, "to_apply")[0]))
    elif opcode == "conditional":
      branches = (_called(line, "branch_computations")
                  or _called(line, "true_computation") + _called(line, "false_computation"))
      counted = [_count(computations, b) for b in branches]
      if counted:
        absorb(max(counted, key=lambda c: c.total()))
      by_opcode["conditional"] += 1  # the branch index is read back: one more step
      by_scope["conditional"] += 1
    else:
      by_opcode[opcode] += 1
      m = _OP_NAME.search(line)
      by_scope[scope_key(m.group(1)) if m else "(none)"] += 1
  return Counts(name, sum(by_opcode.values()), dict(by_opcode), dict(by_scope),
                tuple(loops))


def count(text: str) -> Counts:
  """The launch counts of the compiled program ``text`` (see the module docstring)."""
  computations, entry = parse(text)
  return _count(computations, entry)


# H100 80GB HBM3 (SXM) as XLA's GPU compiler describes a device (its
# stream_executor::GpuTargetConfigProto, text format); the numbers are the card's.
H100_TARGET_CONFIG = """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
  shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 }
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 12 minor: 9 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""


@functools.lru_cache(maxsize=None)
def deviceless_gpu_sharding():
  """A sharding on an H100 that exists only for compiling: ``jax.ShapeDtypeStruct``s
  with it lower and compile for that GPU on a machine without one (no autotuning,
  so XLA's GEMM tilings are its heuristics', not a device's measurements).

  Needs JAX's CUDA plugin (``scripts/setup_aot_env.sh`` makes a side environment with
  it) and, without a GPU, ``JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1`` set before JAX starts.

  Raises:
    RuntimeError: naming the missing piece when the plugin cannot describe the GPU.
  """
  import jax  # pylint: disable=g-import-not-at-top
  from jax.experimental import topologies  # pylint: disable=g-import-not-at-top
  try:
    topology = topologies.get_topology_desc(platform="cuda", topology="1x1x1",
                                            target_config=H100_TARGET_CONFIG)
  except Exception as e:  # pylint: disable=broad-except
    hint = ("" if os.environ.get("JAX_SKIP_CUDA_CONSTRAINTS_CHECK") else
            " Without a GPU, set JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 before JAX starts.")
    raise RuntimeError(
        "a deviceless H100 compile needs JAX's CUDA plugin (jax[cuda12] of the same "
        f"version as jax, {jax.__version__}; scripts/setup_aot_env.sh makes a side "
        f"environment with it).{hint} The plugin said: {e}") from e
  mesh = topologies.make_mesh(topology, (1,), ("d",))
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def specs(tree: Any, sharding: Any = None) -> Any:
  """``tree`` (arrays, shape structs, or a function's ``jax.eval_shape`` output) as
  ``jax.ShapeDtypeStruct``s, placed by ``sharding`` when given."""
  import jax  # pylint: disable=g-import-not-at-top
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
                      tree)
