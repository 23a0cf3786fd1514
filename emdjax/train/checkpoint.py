"""Checkpoints of training runs: the only module of emdjax that touches orbax.

Layout under a run's ``workdir``::

  checkpoints/last/<step>/{params, train_state, metadata}   periodic (2 newest kept)
  checkpoints/best/<step>/{params, metadata}                validation-best (newest)

``params`` and ``train_state`` (step and optimizer state) are array trees (orbax
``StandardSave``, restorable one at a time); ``metadata`` is JSON beside them:
experiment name and full configuration, seed, step, learning rate, plateau counter,
best validation loss and step, library versions. Restoring always goes into an
abstract target built from the configuration, so a checkpoint of another
configuration or shape, or a corrupt one, raises instead of loading something else.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import shutil
from typing import Any

import jax
import orbax.checkpoint as ocp

from emdjax.model import emd
from emdjax.model.config import ModelConfig
from emdjax.train import config as train_config

KINDS = ("last", "best")
_KEEP = {"last": 2, "best": 1}


def versions() -> dict[str, str]:
  """Versions of the libraries that shape a checkpoint, for its metadata."""
  out = {}
  for pkg in ("emdjax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy"):
    try:
      out[pkg] = importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
      out[pkg] = "unknown"
  return out


def _directory(workdir: str, kind: str) -> str:
  if kind not in KINDS:
    raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
  return os.path.join(os.path.abspath(workdir), "checkpoints", kind)


def _manager(workdir: str, kind: str, read_only: bool) -> ocp.CheckpointManager:
  options = ocp.CheckpointManagerOptions(
      max_to_keep=None if read_only else _KEEP[kind], create=not read_only,
      read_only=read_only, enable_async_checkpointing=False)
  return ocp.CheckpointManager(_directory(workdir, kind), options=options)


def steps(workdir: str, kind: str = "last") -> list[int]:
  """Steps of the stored checkpoints of ``kind`` (empty if there are none)."""
  directory = _directory(workdir, kind)
  if not os.path.isdir(directory):
    return []
  return sorted(_manager(workdir, kind, read_only=True).all_steps())


def save(workdir: str, kind: str, step: int, items: dict[str, Any],
         metadata: dict[str, Any]) -> None:
  """Writes ``items`` (name -> pytree of arrays) and JSON ``metadata`` as ``step``.

  A stored checkpoint of the same step is replaced (a resumed run re-reaching it).
  """
  mngr = _manager(workdir, kind, read_only=False)
  if step in mngr.all_steps():
    mngr.delete(step)
  if "metadata" in items:
    raise ValueError("items must not be named 'metadata'")
  args = {name: ocp.args.StandardSave(tree) for name, tree in items.items()}
  mngr.save(step, args=ocp.args.Composite(metadata=ocp.args.JsonSave(metadata), **args))
  mngr.wait_until_finished()
  mngr.close()


def delete_after(workdir: str, kind: str, step: int) -> None:
  """Removes checkpoints of ``kind`` newer than ``step`` (written after the one a run
  resumes from, so they belong to the abandoned future)."""
  for s in steps(workdir, kind):
    if s > step:
      shutil.rmtree(os.path.join(_directory(workdir, kind), str(s)))


def load_metadata(workdir: str, kind: str = "last", step: int | None = None) -> dict[str, Any]:
  """The JSON metadata of checkpoint ``step`` (default: the newest) of ``kind``.

  Raises:
    FileNotFoundError: no checkpoint of that kind (or step) in ``workdir``.
    ValueError: the metadata is unreadable.
  """
  step = _pick(workdir, kind, step)
  try:
    return _manager(workdir, kind, read_only=True).restore(
        step, args=ocp.args.Composite(metadata=ocp.args.JsonRestore()))["metadata"]
  except Exception as e:
    raise ValueError(f"checkpoint {_directory(workdir, kind)}/{step} has unreadable metadata "
                     f"(corrupt?): {type(e).__name__}: {e}") from e


def restore(workdir: str, kind: str, abstract: dict[str, Any], step: int | None = None
            ) -> tuple[dict[str, Any], dict[str, Any]]:
  """Restores items of checkpoint ``step`` (default: newest) of ``kind``.

  Args:
    workdir: the run directory.
    kind: "last" or "best".
    abstract: item name -> pytree of ``jax.ShapeDtypeStruct`` (``jax.eval_shape`` of
      what was saved); only these items are read.
    step: which checkpoint; None for the newest.

  Returns:
    ``(items, metadata)``.

  Raises:
    FileNotFoundError: no such checkpoint.
    ValueError: stored arrays do not fit ``abstract`` (another configuration or
      shape) or cannot be read (corrupt).
  """
  step = _pick(workdir, kind, step)
  metadata = load_metadata(workdir, kind, step)
  try:
    args = {name: ocp.args.StandardRestore(_on_this_device(tree))
            for name, tree in abstract.items()}
    restored = _manager(workdir, kind, read_only=True).restore(
        step, args=ocp.args.Composite(**args))
    items = {name: restored[name] for name in abstract}
  except Exception as e:
    raise ValueError(f"checkpoint {_directory(workdir, kind)}/{step} does not fit the "
                     f"requested configuration or is corrupt: {type(e).__name__}: {e}") from e
  return items, metadata


def _on_this_device(tree):
  """``tree`` with every leaf that names no sharding placed on this process's first
  device, so that a checkpoint written on another platform (a GPU run restored on a
  CPU) restores here instead of failing orbax's topology check."""
  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  return jax.tree.map(
      lambda x: x if getattr(x, "sharding", None) is not None else
      jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def _pick(workdir: str, kind: str, step: int | None) -> int:
  available = steps(workdir, kind)
  if not available:
    raise FileNotFoundError(f"no {kind!r} checkpoint in {_directory(workdir, kind)}")
  if step is None:
    return available[-1]
  if step not in available:
    raise FileNotFoundError(f"no {kind!r} checkpoint of step {step} in "
                            f"{_directory(workdir, kind)}; stored steps: {available}")
  return step


def model_config_from_dict(d: dict[str, Any]) -> ModelConfig:
  """The ``ModelConfig`` of a metadata dict (JSON lists back to tuples); speed-only
  fields it lacks (``train.config.SPEED_ONLY_STORED_FIELDS``) are dropped."""
  d = train_config.drop_speed_only("model", d)
  fields = {f.name for f in dataclasses.fields(ModelConfig)}
  unknown = set(d) - fields
  if unknown:
    raise ValueError(f"model configuration has unknown fields {sorted(unknown)}")
  return ModelConfig(**{k: tuple(x) if isinstance(x, list) else x for k, x in d.items()})


def load_params(workdir: str, which: str = "best") -> tuple[emd.Params, dict[str, Any]]:
  """Model parameters of a training run, for evaluation and planning.

  Args:
    workdir: the run directory given to ``emdjax.train.trainer.train``.
    which: "best" (validation-best, the paper's choice) or "last".

  Returns:
    ``(params, metadata)``; ``metadata["config"]["model"]`` rebuilds the model with
    ``model_config_from_dict``.

  Raises:
    FileNotFoundError: no such checkpoint.
    ValueError: corrupt checkpoint or arrays not matching its recorded configuration.
  """
  metadata = load_metadata(workdir, which)
  config = model_config_from_dict(metadata["config"]["model"])
  tree, metadata = restore(workdir, which, {"params": emd.abstract_params(config)},
                           metadata["step"])
  emd.check_params(tree["params"], config)
  return tree["params"], metadata
