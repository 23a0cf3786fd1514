"""Shipped pretrained models: a training run's params in bfloat16, small enough for git.

A shipped model is a directory ``<root>/<name>/`` (``root`` defaults to the package's
``emdjax/pretrained_models``) holding

* ``<module>.npz`` per top-level module of the params (``encoder``, ``manipulator``,
  ``decoder``; a module larger than ``MAX_FILE_BYTES`` is cut into
  ``<module>-<k>.npz``): each leaf under its ``/``-joined path, as the bits of its
  bfloat16 value in ``uint16`` (plain NumPy reads it: ``bits.astype(np.uint32) << 16``
  viewed as float32 is the value);
* ``tasks.npz`` (optional): planning goals shipped beside the model, ``<goal>/start``,
  ``<goal>/goal`` (``[V, 3]`` float32 metres) and ``<goal>/actions`` (``[n, 6]``);
* ``meta.json``: the format version, the experiment config dict, the dataset's name,
  content hash (``dataset_hash``), ``SimConfig`` and the run's ``VoxelConfig``, the
  training command, steps, wall time and device, the goals' descriptions, and the
  sha256 and size of every other file.

``load(name)`` checks every file against its recorded sha256 before it reads it, and
returns ``(experiment, params)`` with float32 params. Files are at most
``MAX_FILE_BYTES`` (4 MiB) each and ``MAX_TOTAL_BYTES`` (8 MB) together.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import tempfile
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

FORMAT_VERSION = 1
MAX_FILE_BYTES = 4 * 2**20
MAX_TOTAL_BYTES = 8 * 10**6
MODELS_DIR = pathlib.Path(__file__).resolve().parent / "pretrained_models"
DEFAULT_NAME = "C4-small"
META = "meta.json"
TASKS = "tasks.npz"


class PretrainedFileError(RuntimeError):
  """A shipped file is missing or does not match its recorded sha256."""


def sha256(path: str | os.PathLike) -> str:
  """The hex sha256 of a file's bytes."""
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def dataset_hash(path: str | os.PathLike) -> str:
  """The content hash of a dataset directory: sha256 over ``name sha256(file)`` lines of
  its regular files in name order (``progress.json`` and temporary files excluded)."""
  path = pathlib.Path(path)
  if not (path / "meta.json").is_file():
    raise FileNotFoundError(f"no dataset at {str(path)!r} (missing meta.json)")
  h = hashlib.sha256()
  for f in sorted(p for p in path.iterdir() if p.is_file()):
    if f.name == "progress.json" or f.name.endswith(".tmp"):
      continue
    h.update(f"{f.name} {sha256(f)}\n".encode())
  return h.hexdigest()


def to_bfloat16_bits(x) -> np.ndarray:
  """float32 values -> ``uint16`` bits of their bfloat16 rounding (round to nearest even)."""
  return np.asarray(jnp.asarray(x, jnp.bfloat16)).view(np.uint16)


def from_bfloat16_bits(bits: np.ndarray) -> np.ndarray:
  """``uint16`` bfloat16 bits -> float32 values (exact)."""
  bits = np.asarray(bits)
  if bits.dtype != np.uint16:
    raise ValueError(f"bfloat16 bits must be uint16, got {bits.dtype}")
  return (bits.astype(np.uint32) << 16).view(np.float32)


def _flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
  out = {}
  for k, v in tree.items():
    if "/" in str(k):
      raise ValueError(f"param key {k!r} contains '/'")
    path = f"{prefix}{k}"
    if isinstance(v, dict):
      out.update(_flatten(v, path + "/"))
    else:
      out[path] = np.asarray(v, np.float32)
  return out


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
  out: dict = {}
  for path, x in flat.items():
    *parents, leaf = path.split("/")
    d = out
    for p in parents:
      d = d.setdefault(p, {})
    d[leaf] = x
  return out


def _shards(module: str, leaves: dict[str, np.ndarray], max_bytes: int) -> list[tuple[str, dict]]:
  """Cuts one module's leaves (in order) into files of at most ``max_bytes`` of data."""
  margin = 4096  # zip headers per file and per member
  groups, current, size = [], {}, 0
  for path, x in leaves.items():
    nbytes = 2 * x.size + 256
    if nbytes + margin > max_bytes:
      raise ValueError(f"param {path} alone needs {nbytes} bytes in bfloat16, more than "
                       f"the {max_bytes}-byte file limit")
    if current and size + nbytes + margin > max_bytes:
      groups.append(current)
      current, size = {}, 0
    current[path] = x
    size += nbytes
  groups.append(current)
  if len(groups) == 1:
    return [(f"{module}.npz", groups[0])]
  return [(f"{module}-{k}.npz", g) for k, g in enumerate(groups)]


class Task(NamedTuple):
  """A planning goal shipped beside a model (``tasks.npz``)."""

  start: np.ndarray  # [V, 3] float32 metres, its own frame
  goal: np.ndarray  # [V, 3] float32, the goal's frame
  actions: np.ndarray  # [n, 6] float32, the scripted (or dataset) actions


def _check_tasks(tasks: dict[str, Task]) -> None:
  v = None
  for name, t in tasks.items():
    if not name or "/" in name:
      raise ValueError(f"task names must be non-empty and without '/', got {name!r}")
    s, g, a = (np.asarray(x) for x in t)
    v = s.shape[0] if v is None else v
    if s.shape != (v, 3) or g.shape != (v, 3):
      raise ValueError(f"task {name!r}: start and goal must be [{v}, 3], got {s.shape}, "
                       f"{g.shape}")
    if a.ndim != 2 or a.shape[1] != 6 or a.shape[0] < 1:
      raise ValueError(f"task {name!r}: actions must be [n >= 1, 6], got {a.shape}")
    if not all(np.all(np.isfinite(x)) for x in (s, g, a)):
      raise ValueError(f"task {name!r} holds non-finite values")


def training_wall_s(run_dir: str | os.PathLike, upto_step: int | None = None) -> float | None:
  """Seconds of training steps logged in a run's ``metrics.jsonl`` (sum of each logged
  interval's steps over its ``steps_per_s``; validation and checkpointing excluded);
  None without a log."""
  path = pathlib.Path(run_dir) / "metrics.jsonl"
  if not path.is_file():
    return None
  total, last = 0.0, 0
  with open(path) as f:
    for line in filter(str.strip, f):
      r = json.loads(line)
      if "steps_per_s" not in r:
        continue
      if upto_step is not None and r["step"] > upto_step:
        break
      total += (r["step"] - last) / max(float(r["steps_per_s"]), 1e-12)
      last = r["step"]
  return total


def logged_steps(run_dir: str | os.PathLike) -> int | None:
  """The highest step a run's ``metrics.jsonl`` logs; None without a log or steps."""
  path = pathlib.Path(run_dir) / "metrics.jsonl"
  if not path.is_file():
    return None
  with open(path) as f:
    steps = [json.loads(line).get("step") for line in filter(str.strip, f)]
  steps = [s for s in steps if isinstance(s, int)]
  return max(steps) if steps else None


def export(run_dir: str | os.PathLike, name: str, out_dir: str | os.PathLike = MODELS_DIR, *,
           data: str | os.PathLike, command: str, device: str,
           wall_s: float | None = None, tasks: dict[str, Task] | None = None,
           task_info: dict[str, dict] | None = None, overwrite: bool = False,
           max_file_bytes: int = MAX_FILE_BYTES,
           max_total_bytes: int = MAX_TOTAL_BYTES) -> pathlib.Path:
  """Writes the validation-best params of a training run as a shipped model.

  Args:
    run_dir: the training workdir (``emdjax.eval.runs.load_run``).
    name: the model's name, its directory under ``out_dir``.
    out_dir: the root of shipped models (default the package's).
    data: the dataset the run trained on (its name, content hash and ``SimConfig``
      are recorded).
    command: the exact training command.
    device: what it trained on, e.g. ``"gpu: NVIDIA H100 80GB HBM3"``.
    wall_s: training wall time in seconds (default: ``training_wall_s`` of the run's
      log, recorded as such).
    tasks: planning goals to ship beside it (``tasks.npz``); ``task_info`` adds JSON
      fields per goal to ``meta.json`` (e.g. ``note``: where it comes from,
      ``scripted_error``: its scripted actions re-executed, the floor).
    overwrite: replace an existing ``out_dir/name``.
    max_file_bytes, max_total_bytes: the size limits (refused, nothing written, when
      exceeded).

  Returns:
    The model's directory.

  Raises:
    FileExistsError: ``out_dir/name`` exists and not ``overwrite``.
    ValueError: bad arguments, or the files exceed a size limit.
  """
  from emdjax.data import dataset as dataset_lib  # pylint: disable=g-import-not-at-top
  from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  if not name or "/" in name or name.startswith("."):
    raise ValueError(f"name must be a plain directory name, got {name!r}")
  if not command.strip() or not device.strip():
    raise ValueError("command and device must be given (the training command and device)")
  final = pathlib.Path(out_dir) / name
  if final.exists() and not overwrite:
    raise FileExistsError(f"refusing to overwrite {final}; pass overwrite=True "
                          "(export_pretrained.py: --overwrite) to replace it")
  data_meta = dataset_lib.load_meta(str(data))
  if "sim_config" not in data_meta:
    raise ValueError(f"the dataset at {str(data)!r} records no sim_config")
  tasks = dict(tasks or {})
  _check_tasks(tasks)
  exp, params, meta = runs.load_run(str(run_dir), "best")
  # Steps trained: the last checkpoint's, else the last logged (a run brought home with
  # only its best checkpoint and log), else the best checkpoint's.
  last_steps = checkpoint.steps(str(run_dir), "last")
  steps = (last_steps[-1] if last_steps else
           logged_steps(run_dir) or meta["step"])
  modules = {k: _flatten(v) for k, v in params.items()} if isinstance(params, dict) else None
  if not modules:
    raise ValueError(f"the params of {run_dir} are not a dict of modules")
  wall_source = "given"
  if wall_s is None:
    wall_s = training_wall_s(run_dir, steps)
    wall_source = ("metrics.jsonl: logged steps / steps_per_s (excludes validation)"
                   if wall_s is not None else "unknown (no metrics.jsonl, none given)")
  files: list[tuple[str, str, dict]] = []
  for module, leaves in modules.items():
    files += [(f, module, g) for f, g in _shards(module, leaves, max_file_bytes)]
  pathlib.Path(out_dir).mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{name}.", dir=out_dir))
  try:
    for fname, _, leaves in files:
      np.savez(tmp / fname, **{p: to_bfloat16_bits(x) for p, x in leaves.items()})
    if tasks:
      np.savez(tmp / TASKS, **{f"{n}/{part}": np.asarray(getattr(t, part), np.float32)
                               for n, t in tasks.items() for part in Task._fields})
    names = [f for f, _, _ in files] + ([TASKS] if tasks else [])
    module_of = {f: m for f, m, _ in files}
    sizes = {f: (tmp / f).stat().st_size for f in names}
    big = {f: s for f, s in sizes.items() if s > max_file_bytes}
    if big:
      raise ValueError(f"files over the {max_file_bytes}-byte limit: {big}")
    record = {
        "format_version": FORMAT_VERSION, "name": name,
        "experiment": meta["config"],
        "params": {"dtype": "bfloat16 (stored as uint16 bits)", "step": meta["step"],
                   "which": "best", "best_val_loss_s": meta.get("best_val_loss_s"),
                   "count": int(sum(x.size for m in modules.values() for x in m.values()))},
        "dataset": {"name": pathlib.Path(data).resolve().name,
                    "sha256": dataset_hash(data),
                    "sequences": data_meta.get("split_sizes"),
                    "backend": data_meta.get("backend")},
        "sim_config": data_meta["sim_config"],
        "voxel_config": dataclasses.asdict(exp.voxel),
        "training": {"command": command, "device": device, "steps": steps,
                     "best_step": meta["step"], "wall_s": wall_s,
                     "wall_s_source": wall_source, "seed": meta.get("seed"),
                     "versions": meta.get("versions")},
        "tasks": {n: {"steps": int(np.asarray(t.actions).shape[0]),
                      **(task_info or {}).get(n, {})} for n, t in tasks.items()},
        "files": {f: {"sha256": sha256(tmp / f), "bytes": sizes[f], "module": module_of.get(f)}
                  for f in names},
    }
    # Insertion order kept: the goals' order is the order they are planned and shown in.
    (tmp / META).write_text(json.dumps(record, indent=1, default=str))
    total = sum(p.stat().st_size for p in tmp.iterdir())
    if total > max_total_bytes:
      raise ValueError(f"the model's files take {total} bytes, over the {max_total_bytes}-"
                       f"byte limit: {sizes}")
    old = None
    if final.exists():
      old = final.with_name(f".{name}.old")
      if old.exists():
        shutil.rmtree(old)
      final.rename(old)
    tmp.rename(final)
    if old is not None:
      shutil.rmtree(old)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return final


def _model_dir(name: str, root: str | os.PathLike | None) -> pathlib.Path:
  root = MODELS_DIR if root is None else pathlib.Path(root)
  return root / name


def load_meta(name: str = DEFAULT_NAME, root: str | os.PathLike | None = None,
              verify: bool = True) -> dict[str, Any]:
  """The ``meta.json`` of a shipped model, its files checked against their sha256.

  Raises:
    PretrainedFileError: naming the missing or corrupted file (and its expected hash).
  """
  d = _model_dir(name, root)
  meta_path = d / META
  if not meta_path.is_file():
    known = sorted(p.name for p in d.parent.iterdir() if (p / META).is_file()) \
        if d.parent.is_dir() else []
    raise PretrainedFileError(
        f"missing {meta_path}: no shipped model {name!r} (shipped: {known or 'none'}). "
        f"Export one with experiments/export_pretrained.py")
  try:
    meta = json.loads(meta_path.read_text())
  except json.JSONDecodeError as e:
    raise PretrainedFileError(f"corrupted {meta_path}: not JSON ({e})") from e
  if meta.get("format_version") != FORMAT_VERSION:
    raise PretrainedFileError(f"{meta_path} has format_version "
                              f"{meta.get('format_version')!r}; this code reads {FORMAT_VERSION}")
  if verify:
    for fname, info in meta["files"].items():
      path = d / fname
      if not path.is_file():
        raise PretrainedFileError(f"missing {path} (expected sha256 {info['sha256']})")
      got = sha256(path)
      if got != info["sha256"]:
        raise PretrainedFileError(f"corrupted {path}: sha256 {got}, expected "
                                  f"{info['sha256']}")
  return meta


def _read_npz(path: pathlib.Path, expected: str) -> dict[str, np.ndarray]:
  try:
    with np.load(path, allow_pickle=False) as z:
      return {k: z[k] for k in z.files}
  except (OSError, ValueError) as e:  # pragma: no cover - the sha256 check comes first
    raise PretrainedFileError(f"corrupted {path} (expected sha256 {expected}): {e}") from e


def load(name: str = DEFAULT_NAME, root: str | os.PathLike | None = None):
  """``(experiment, params)`` of a shipped model, params as float32.

  Args:
    name: the model (a directory of ``root``).
    root: where shipped models live (default the package's ``pretrained_models``).

  Raises:
    PretrainedFileError: a file is missing or does not match its sha256 (the message
      names the file and the expected hash).
  """
  from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
  from emdjax.model import emd  # pylint: disable=g-import-not-at-top
  meta = load_meta(name, root)
  d = _model_dir(name, root)
  flat: dict[str, np.ndarray] = {}
  for fname, info in meta["files"].items():
    if info.get("module") is None:
      continue
    for path, bits in _read_npz(d / fname, info["sha256"]).items():
      flat[f"{info['module']}/{path}"] = from_bfloat16_bits(bits)
  experiment = runs.experiment_from_dict(meta["experiment"])
  params = jax.tree.map(jnp.asarray, _unflatten(flat))
  emd.check_params(params, experiment.model)
  return experiment, params


def load_tasks(name: str = DEFAULT_NAME, root: str | os.PathLike | None = None
               ) -> dict[str, Task]:
  """The planning goals shipped beside a model, ``{name: Task}`` in ``meta.json``'s
  order (empty when none are shipped); files checked as ``load`` does."""
  meta = load_meta(name, root)
  if TASKS not in meta["files"]:
    return {}
  arrays = _read_npz(_model_dir(name, root) / TASKS, meta["files"][TASKS]["sha256"])
  return {n: Task(*(arrays[f"{n}/{part}"] for part in Task._fields)) for n in meta["tasks"]}


def sim_config(meta: dict[str, Any]):
  """The ``SimConfig`` of a shipped model's dataset."""
  from emdjax.sim import config as sim_config_lib  # pylint: disable=g-import-not-at-top
  return sim_config_lib.SimConfig.from_dict(meta["sim_config"])


__all__ = ["DEFAULT_NAME", "MAX_FILE_BYTES", "MAX_TOTAL_BYTES", "MODELS_DIR",
           "PretrainedFileError", "Task", "dataset_hash", "export", "from_bfloat16_bits",
           "load", "load_meta", "load_tasks", "sha256", "sim_config", "to_bfloat16_bits",
           "training_wall_s"]
