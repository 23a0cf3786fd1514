"""Packs a dataset into float16 files of at most 15 MiB (to carry it off the GPU
machine), or unpacks such a copy into a dataset directory.

  python experiments/pack_dataset.py --src=data/default --dst=/tmp/packed
  python experiments/pack_dataset.py --unpack --src=/tmp/packed --dst=data/default
"""

import json

from absl import app
from absl import flags

from emdjax import _cli
from emdjax.data import compact

_SRC = flags.DEFINE_string("src", None, "dataset (or, with --unpack, compact copy)",
                           required=True)
_DST = flags.DEFINE_string("dst", None, "new output directory", required=True)
_UNPACK = flags.DEFINE_bool("unpack", False, "rebuild a dataset from a compact copy")
_MAX_MB = flags.DEFINE_float("max_file_mb", 15.0, "largest vertex file, MiB")


def _checks():
  if not _MAX_MB.value > 0:
    _cli.refuse(f"--max_file_mb must be > 0, got {_MAX_MB.value}")
  meta = _cli.dataset(_SRC.value, complete=not _UNPACK.value)
  if _UNPACK.value and "compact" not in meta:
    _cli.refuse(f"--src {_SRC.value!r} is not a compact copy (no 'compact' in meta.json)")
  _cli.new_outputs([_DST.value])


def main(argv):
  del argv
  try:
    if _UNPACK.value:
      meta = compact.unpack(_SRC.value, _DST.value)
      print(f"unpacked {meta['compact']['shape'][0]} sequences into {_DST.value}")
    else:
      record = compact.pack(_SRC.value, _DST.value, _MAX_MB.value)
      print(json.dumps({k: v for k, v in record.items() if k != "state0"}))
  except (ValueError, FileExistsError, FileNotFoundError) as err:
    raise app.UsageError(str(err)) from err


if __name__ == "__main__":
  _cli.run(main, _checks)
