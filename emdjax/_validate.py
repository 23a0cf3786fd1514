"""Small checks shared by the config dataclasses: each error names the field."""

from __future__ import annotations

import math
from typing import Any


def _name(obj: Any, field: str) -> str:
  return f"{type(obj).__name__}.{field}"


def positive(obj: Any, *fields: str) -> None:
  """Raises ValueError unless every named field is a finite number > 0."""
  for f in fields:
    v = getattr(obj, f)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
      raise ValueError(f"{_name(obj, f)} must be a finite number > 0, got {v!r}")


def non_negative(obj: Any, *fields: str) -> None:
  """Raises ValueError unless every named field is a finite number >= 0."""
  for f in fields:
    v = getattr(obj, f)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
      raise ValueError(f"{_name(obj, f)} must be a finite number >= 0, got {v!r}")


def integer_at_least(obj: Any, field: str, minimum: int) -> None:
  """Raises ValueError unless the field is an int >= minimum."""
  v = getattr(obj, field)
  if not isinstance(v, int) or isinstance(v, bool) or v < minimum:
    raise ValueError(f"{_name(obj, field)} must be an integer >= {minimum}, got {v!r}")


def one_of(obj: Any, field: str, choices: tuple[Any, ...]) -> None:
  """Raises ValueError unless the field is one of the choices."""
  v = getattr(obj, field)
  if v not in choices:
    raise ValueError(f"{_name(obj, field)} must be one of {choices}, got {v!r}")


def in_range(obj: Any, field: str, lo: float, hi: float) -> None:
  """Raises ValueError unless lo <= field <= hi."""
  v = getattr(obj, field)
  if not isinstance(v, (int, float)) or isinstance(v, bool) or not (lo <= v <= hi):
    raise ValueError(f"{_name(obj, field)} must lie in [{lo}, {hi}], got {v!r}")


def not_above(obj: Any, field: str, bound: str, why: str = "") -> None:
  """Raises ValueError if ``field`` exceeds the field ``bound`` (``why`` is appended)."""
  v, b = getattr(obj, field), getattr(obj, bound)
  if v > b:
    raise ValueError(f"{_name(obj, field)} ({v}) exceeds {_name(obj, bound)} ({b})"
                     + (f": {why}" if why else ""))
