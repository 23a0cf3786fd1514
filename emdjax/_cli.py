"""Launcher plumbing: check flags and inputs before any work; refuse in one line.

A launcher ends with ``_cli.run(main, checks)``. ``checks`` runs after the flags
are parsed and before ``main``; it validates flag values and inputs with the helpers
below (a missing dataset or run, an existing output, a bad value). A flag error, a
failed check or an ``app.UsageError`` ends the process with one line on stderr,
``<launcher>: error: <reason>``, and exit status 2: no traceback, no work done.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Callable, NoReturn, Sequence

from absl import app
from absl import flags

# What a check raises for a bad value or a missing / existing path.
_REFUSALS = (app.UsageError, ValueError, OSError)
EXIT_REFUSED = 2


def refuse(message: str) -> NoReturn:
  """Refuses the command with ``message`` (raised as ``app.UsageError``)."""
  raise app.UsageError(message)


def check(fn: Callable[..., Any], *args, **kwargs) -> Any:
  """``fn(*args, **kwargs)``; a ValueError or OSError it raises becomes a refusal."""
  try:
    return fn(*args, **kwargs)
  except _REFUSALS as err:
    raise app.UsageError(str(err)) from err


def int_list(values: Sequence[str] | None, flag: str) -> tuple[int, ...] | None:
  """A list flag's values as integers (None stays None); refuses anything else."""
  if values is None:
    return None
  try:
    return tuple(int(v) for v in values)
  except ValueError:
    refuse(f"--{flag} must be comma-separated integers, got {','.join(values)!r}")


def dataset(path: str, complete: bool = True, splits: Sequence[str] = ()) -> dict:
  """The metadata of the dataset at ``path``; refuses a missing (or unfinished) one
  and a split name it does not have."""
  from emdjax.data import dataset as dataset_lib  # pylint: disable=g-import-not-at-top
  meta = check(dataset_lib.load_meta, path)
  if complete and meta.get("complete") is not True:
    refuse(f"the dataset at {path!r} is not complete (its generation has not finished)")
  for split in splits:
    check(dataset_lib.split_range, meta, split)
  return meta


def trained_run(workdir: str, which: str = "best") -> dict:
  """The checkpoint metadata of the run in ``workdir``; refuses a missing one."""
  from emdjax.train import checkpoint  # pylint: disable=g-import-not-at-top
  if not os.path.isdir(workdir):
    refuse(f"no training run at {workdir!r}")
  return check(checkpoint.load_metadata, workdir, which)


def new_outputs(paths: Sequence[str | os.PathLike], overwrite: bool = False) -> None:
  """Refuses if any of ``paths`` exists, unless ``overwrite``."""
  existing = [str(p) for p in paths if os.path.exists(p)]
  if existing and not overwrite:
    refuse(f"refusing to overwrite {existing}; pass --overwrite to replace them")


def new_tables(out_dir: str, stems: Sequence[str], overwrite: bool = False) -> None:
  """Refuses if a table ``<stem>.md``, ``.csv`` or ``.json`` exists in ``out_dir``."""
  new_outputs([os.path.join(out_dir, f"{stem}.{ext}") for stem in stems
               for ext in ("md", "csv", "json")], overwrite)


def at_least(minimum: int, **values: int | None) -> None:
  """Refuses unless each named flag value (None: unset) is an integer >= ``minimum``."""
  for name, value in values.items():
    if value is not None and value < minimum:
      refuse(f"--{name} must be >= {minimum}, got {value}")


def each_of(flag: str, values: Sequence[str], allowed: Sequence[str]) -> None:
  """Refuses unless every value of the list flag ``--flag`` is one of ``allowed``."""
  bad = [v for v in values if v not in allowed]
  if bad:
    refuse(f"--{flag}: {bad} not in {list(allowed)}")


def _one_line(err: BaseException) -> str:
  return " ".join(str(err).split()) or type(err).__name__


def _fail(err: BaseException) -> NoReturn:
  name = os.path.basename(sys.argv[0]) if sys.argv else "launcher"
  print(f"{name}: error: {_one_line(err)}", file=sys.stderr, flush=True)
  sys.exit(EXIT_REFUSED)


def _parse_flags(argv: list[str]) -> list[str]:
  try:
    return flags.FLAGS(argv)
  except flags.Error as err:
    _fail(err)


def run(main: Callable[[list[str]], Any],
        checks: Callable[[], Any] | None = None) -> None:
  """``absl.app.run(main)``, with ``checks()`` first and every refusal in one line."""

  def checked_main(argv):
    if checks is not None:
      try:
        checks()
      except _REFUSALS as err:
        _fail(err)
    try:
      return main(argv)
    except app.UsageError as err:
      _fail(err)

  app.run(checked_main, flags_parser=_parse_flags)
