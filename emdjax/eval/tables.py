"""Markdown and CSV tables with provenance: the command, versions, device and seeds.

Every table file starts with the command that regenerated it (big_vision's habit for
configs), so a number in the repository can always be traced to a run.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import json
import os
import pathlib
import platform
import shlex
import sys
from typing import Any, Sequence


@dataclasses.dataclass(frozen=True)
class Provenance:
  """Where a table came from."""

  command: str
  device: str
  versions: dict[str, str]
  seeds: tuple[int, ...]
  extra: dict[str, Any] = dataclasses.field(default_factory=dict)
  date: str = ""

  def lines(self) -> list[str]:
    out = [f"Command: `{self.command}`",
           f"Device: {self.device}",
           "Versions: " + ", ".join(f"{k} {v}" for k, v in sorted(self.versions.items())),
           "Seeds: " + ", ".join(map(str, self.seeds)),
           f"Date: {self.date}"]
    out += [f"{k}: {v}" for k, v in self.extra.items()]
    return out


def library_versions() -> dict[str, str]:
  """Versions of the libraries that decide our numbers (only those importable)."""
  import importlib.metadata as md
  out = {"python": platform.python_version()}
  for name in ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "warp-lang",
               "orbax-checkpoint", "emdjax"):
    try:
      out[name] = md.version(name)
    except md.PackageNotFoundError:
      continue
  return out


def device_description() -> str:
  """The JAX backend device this process computes on, e.g. 'gpu: NVIDIA H100 80GB HBM3'."""
  import jax
  d = jax.devices()[0]
  kind = getattr(d, "device_kind", "")
  if d.platform == "cpu":
    return f"cpu: {platform.processor() or platform.machine()} ({os.cpu_count()} cores)"
  return f"{d.platform}: {kind}"


def provenance(seeds: Sequence[int], extra: dict[str, Any] | None = None,
               argv: Sequence[str] | None = None) -> Provenance:
  """Provenance of the current process (its command line, device and versions)."""
  argv = list(sys.argv if argv is None else argv)
  command = " ".join(shlex.quote(a) for a in ["python", *argv])
  return Provenance(command=command, device=device_description(), versions=library_versions(),
                    seeds=tuple(int(s) for s in seeds), extra=dict(extra or {}),
                    date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"))


def _fmt(v: Any) -> str:
  if isinstance(v, float):
    return f"{v:.4g}"
  return str(v)


def markdown(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]],
             prov: Provenance, notes: Sequence[str] = ()) -> str:
  """A Markdown table headed by its provenance."""
  buf = io.StringIO()
  buf.write(f"# {title}\n\n")
  for line in prov.lines():
    buf.write(f"{line}  \n")
  buf.write("\n| " + " | ".join(header) + " |\n")
  buf.write("|" + "---|" * len(header) + "\n")
  for r in rows:
    if len(r) != len(header):
      raise ValueError(f"row {r!r} has {len(r)} cells, header has {len(header)}")
    buf.write("| " + " | ".join(_fmt(c) for c in r) + " |\n")
  for n in notes:
    buf.write(f"\n{n}\n")
  return buf.getvalue()


def refuse_existing(paths: Sequence[str | os.PathLike]) -> None:
  """Raises FileExistsError naming those of ``paths`` that exist (a launcher can call
  it before its work, so that a refusal does not come after the work is done)."""
  existing = [str(p) for p in paths if pathlib.Path(p).exists()]
  if existing:
    raise FileExistsError(f"refusing to overwrite {existing}; pass overwrite=True "
                          "(launchers: --overwrite) to replace them")


def write(out_dir: str | os.PathLike, stem: str, title: str, header: Sequence[str],
          rows: Sequence[Sequence[Any]], prov: Provenance, notes: Sequence[str] = (),
          overwrite: bool = False) -> list[pathlib.Path]:
  """Writes ``<stem>.md`` and ``<stem>.csv`` (provenance as leading '#' lines).

  Refuses to replace existing files unless ``overwrite``; writes to a temporary file and
  renames, so an interrupted run never leaves a half-written table.
  """
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  paths = [out / f"{stem}.md", out / f"{stem}.csv"]
  if not overwrite:
    refuse_existing(paths)
  md_text = markdown(title, header, rows, prov, notes)
  csv_buf = io.StringIO()
  for line in prov.lines():
    csv_buf.write(f"# {line}\n")
  w = csv.writer(csv_buf)
  w.writerow(header)
  for r in rows:
    w.writerow([c if not isinstance(c, float) else repr(c) for c in r])
  for path, text in zip(paths, (md_text, csv_buf.getvalue())):
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
  return paths


def write_json(path: str | os.PathLike, obj: Any, overwrite: bool = False) -> pathlib.Path:
  """Writes JSON atomically; refuses to replace an existing file unless ``overwrite``."""
  path = pathlib.Path(path)
  if not overwrite:
    refuse_existing([path])
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_suffix(path.suffix + ".tmp")
  tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=str))
  os.replace(tmp, path)
  return path


def write_with_json(out_dir: str | os.PathLike, stem: str, title: str, header: Sequence[str],
                    rows: Sequence[Sequence[Any]], prov: Provenance, results: Any,
                    notes: Sequence[str] = (), overwrite: bool = False,
                    extra: dict[str, Any] | None = None) -> list[pathlib.Path]:
  """``write`` plus ``<stem>.json`` holding ``{"provenance", "results", **extra}``."""
  paths = write(out_dir, stem, title, header, rows, prov, notes=notes, overwrite=overwrite)
  paths.append(write_json(pathlib.Path(out_dir) / f"{stem}.json",
                          {"provenance": prov.__dict__, "results": results, **(extra or {})},
                          overwrite=overwrite))
  return paths
