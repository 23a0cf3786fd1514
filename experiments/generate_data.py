r"""Generates the cloth manipulation dataset (paper, Data Generation).

CPU (C MuJoCo on all cores):
  python experiments/generate_data.py --out=data/cloth

GPU (MJX warp, one H100; the full default dataset in one run):
  python experiments/generate_data.py --out=data/cloth --backend=mjx --batch_size=512

All local GPUs (every call's worlds split evenly, 512 per GPU here on 8 GPUs):
  python experiments/generate_data.py --out=data/cloth --backend=mjx --batch_size=4096 \
      --devices=all

Killed and restarted with the same flags, it finishes the same dataset.
"""

import dataclasses
import json
import os

from absl import flags

from emdjax import _cli
from emdjax.sim import backends
from emdjax.sim import generate
from emdjax.sim.config import GenerateConfig, SimConfig

_OUT = flags.DEFINE_string("out", None, "output dataset directory", required=True)
_BACKEND = flags.DEFINE_enum("backend", "cpu", ["cpu", "mjx"], "simulator backend")
_BATCH = flags.DEFINE_integer("batch_size", None, "worlds per simulator call "
                              "(default: chunk_size on cpu, 256 on mjx)")
_POOL = flags.DEFINE_integer("pool_chunks", None, "chunks simulated together "
                             "(default: cpu, enough for 4 batches; mjx, all)")
_NTHREAD = flags.DEFINE_integer("nthread", 0, "cpu backend threads (0: all CPUs)")
_NACON = flags.DEFINE_integer("naconmax_per_world", None, "mjx contact buffer per world")
_NJMAX = flags.DEFINE_integer("njmax", None, "mjx constraint rows per world")
_GRAPH_MODE = flags.DEFINE_enum("graph_mode", None, list(backends.GRAPH_MODES),
                                "mjx CUDA graph mode (default: MJX's choice)")
_PROGRESS = flags.DEFINE_bool("progress", True, "show a progress bar")
_DEVICES = flags.DEFINE_string(
    "devices", None, "split every simulator call over devices: mjx, 'all', a count "
    "('4') or indices ('0,1'), with batch_size counting the worlds over all of them; "
    "cpu, a count of C MuJoCo simulators. Unset: one simulator")


def _define_config_flags(cls, prefix=""):
  """One flag per scalar field of a config dataclass, defaulting to its default."""
  out = {}
  for f in dataclasses.fields(cls):
    default = f.default
    name = prefix + f.name
    if isinstance(default, bool):
      out[f.name] = flags.DEFINE_bool(name, default, f"{cls.__name__}.{f.name}")
    elif isinstance(default, int):
      out[f.name] = flags.DEFINE_integer(name, default, f"{cls.__name__}.{f.name}")
    elif isinstance(default, float):
      out[f.name] = flags.DEFINE_float(name, default, f"{cls.__name__}.{f.name}")
    elif isinstance(default, str):
      out[f.name] = flags.DEFINE_string(name, default, f"{cls.__name__}.{f.name}")
  return out


_SIM_FLAGS = _define_config_flags(SimConfig)
_GEN_FLAGS = _define_config_flags(GenerateConfig)


def _configs() -> tuple[SimConfig, GenerateConfig]:
  return (SimConfig(**{k: v.value for k, v in _SIM_FLAGS.items()}),
          GenerateConfig(**{k: v.value for k, v in _GEN_FLAGS.items()}))


def _checks():
  _cli.check(_configs)
  for flag in (_BATCH, _POOL, _NACON, _NJMAX):
    if flag.value is not None and flag.value < 1:
      _cli.refuse(f"--{flag.name} must be >= 1, got {flag.value}")
  if _NTHREAD.value < 0:
    _cli.refuse(f"--nthread must be >= 0 (0: all CPUs), got {_NTHREAD.value}")
  if os.path.exists(_OUT.value) and not os.path.isdir(_OUT.value):
    _cli.refuse(f"--out {_OUT.value!r} exists and is not a directory")


def main(argv):
  del argv
  sim_config, gen_config = _configs()
  options = {}
  if _BACKEND.value == "cpu":
    options["nthread"] = _NTHREAD.value
  else:
    if _NACON.value:
      options["naconmax_per_world"] = _NACON.value
    if _NJMAX.value:
      options["njmax"] = _NJMAX.value
    if _GRAPH_MODE.value:
      options["graph_mode"] = _GRAPH_MODE.value
  # generate raises ValueError only for its arguments and for an output path that holds
  # another dataset, before it simulates anything.
  summary = _cli.check(generate.generate, _OUT.value, sim_config, gen_config,
                       backend=_BACKEND.value, batch_size=_BATCH.value,
                       progress=_PROGRESS.value, pool_chunks=_POOL.value,
                       backend_options=options, devices=_DEVICES.value)
  print(f"dataset    {summary['path']}")
  print(f"sequences  {summary['sequences']} ({summary['generated']} generated this run)")
  print(f"rejected   {summary['rejected']}")
  print(f"wall time  {summary['wall_s']:.1f} s")
  print(f"throughput {summary['world_steps_per_s']:.0f} world-steps/s "
        f"({summary['world_steps']} world-steps)")
  print(json.dumps(summary))


if __name__ == "__main__":
  _cli.run(main, _checks)
