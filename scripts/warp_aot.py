r"""Builds MuJoCo Warp's CUDA kernels for one GPU architecture on a machine without a GPU.

A fresh GPU machine spends ~5 minutes compiling MuJoCo Warp's kernels before the first
physics step (BUILD_NOTES.md: 329 s on an H100, 198 s of it one flex narrowphase
module), out of a device budget of 30 minutes. NVRTC ships inside the warp-lang wheel
and needs no GPU or driver, so the kernels can be compiled here instead:

1. run the MJX warp simulator on Warp's CPU device for the config the generator uses,
   recording every Warp module it loads and the ``block_dim`` each launch asked for
   (the module identity, and so the cache file name, depends on both);
2. compile each recorded module for ``sm_<arch>`` as CUBIN into a Warp cache tree
   (``<out>/warp/<warp version>/<module id>/``), the layout of ``~/.cache/warp``;
3. pack it as ``<out>/warp_cache.tgz.*`` (15 MiB files), what ``gpu_pipeline.sh``
   restores from ``.warpcache/``.

The GPU side must load CUBIN (``MjxSimulator`` sets ``warp.config.cuda_output =
"cubin"`` unless it was set): Warp would otherwise pick PTX when the driver is newer
than its bundled toolkit, and look for a ``.ptx`` file. Whether every module is found
on the GPU is checked there: Warp logs "(cached)" or "(compiled)" per module.

  python scripts/warp_aot.py --out=.warpcache --arch=90   # H100 and H200: sm_90

Module identities were the same under Python 3.11 (this venv) and 3.12 with the GPU
machine's own wheels (measured; BUILD_NOTES.md); the output tree is reused, and only
this run's modules are packed.
"""

import concurrent.futures
import os
import sys
import tarfile
import threading
import time

from absl import app
from absl import flags
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

_OUT = flags.DEFINE_string("out", ".warpcache", "directory for the cache tree and the tgz")
_ARCH = flags.DEFINE_list("arch", ["90"], "CUDA compute capabilities (90: H100, H200)")
_GRID = flags.DEFINE_integer("grid", None, "cloth grid (default: SimConfig's)")
_WORKERS = flags.DEFINE_integer("workers", 2, "modules compiled at once")
_EXTRA_BLOCK_DIMS = flags.DEFINE_bool(
    "model_block_dims", True, "also compile modules that the CPU launched with "
    "block_dim=1 at every block_dim of the model's BlockDim table (MuJoCo Warp falls "
    "back to 1 on the CPU where CUDA uses that table)")


def record_loads():
  """Patches ``warp`` so that every ``Module.load`` is recorded with the block_dim its
  launch asked for (Warp resolves it to 1 on the CPU before loading); returns the
  record: ``{module name: (module, set of CUDA block_dims)}``."""
  from warp._src import context  # pylint: disable=g-import-not-at-top
  seen, asked = {}, threading.local()
  resolve, load = context._resolve_launch_block_dim, context.Module.load  # pylint: disable=protected-access

  def resolve_recorded(device, block_dim):
    asked.value = block_dim
    return resolve(device, block_dim)

  def load_recorded(self, device, block_dim=None, *args, **kwargs):
    want = getattr(asked, "value", None)
    asked.value = None
    if want is None or (isinstance(want, int) and want <= 0):
      want = 256 if block_dim is not None else self.options["block_dim"]  # CUDA default
    seen.setdefault(self.name, (self, set()))[1].add(int(want))
    return load(self, device, block_dim, *args, **kwargs)

  context._resolve_launch_block_dim = resolve_recorded  # pylint: disable=protected-access
  context.Module.load = load_recorded
  return seen


def run_simulator(grid):
  """One short two-handed manipulation of two worlds through ``MjxSimulator``: every
  kernel of a generator step is launched (MuJoCo Warp's control flow is static)."""
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  from emdjax.sim.config import SimConfig  # pylint: disable=g-import-not-at-top
  config = SimConfig() if grid is None else SimConfig(grid=grid)
  sim = backends.MjxSimulator(config, batch_size=2)
  flat = np.broadcast_to(sim.rest, (2,) + sim.rest.shape).astype(np.float64)
  h = config.size / 2
  actions = np.array([[-h, -h, h, -h, 0.1, 0.2], [-h, h, 9.0, 9.0, -0.1, 0.0]])
  sim.simulate(flat, actions)
  return sim


def model_block_dims(sim):
  """The distinct values of the model's ``BlockDim`` table (CUDA launch sizes)."""
  table = getattr(sim.mjx_model._impl, "block_dim", None)  # pylint: disable=protected-access
  if table is None:  # an MJX without the table: nothing extra to compile
    return set()
  return {int(x) for x in vars(table).values() if isinstance(x, (int, np.integer)) and x > 1}


def variants(seen, extra):
  """(module, block_dim) pairs to compile: each block_dim a launch asked for, and
  ``extra`` ones where it asked for 1 (MuJoCo Warp's CPU fallbacks)."""
  out = []
  for module, dims in seen.values():
    want = set(dims) | (extra if 1 in dims else set())
    out.extend((module, d) for d in sorted(want))
  return out


def compile_variant(module, block_dim, arch, root):
  import warp  # pylint: disable=g-import-not-at-top
  options = module.resolve_options(warp.config, block_dim=block_dim)
  ident = module.get_module_identifier(block_dim=block_dim)
  t = time.time()
  module._compile(None, output_dir=os.path.join(root, ident), output_arch=arch,  # pylint: disable=protected-access
                  use_ptx=False, options=options)
  return ident, block_dim, arch, time.time() - t


def pack(root, out, idents):
  """``<out>/warp_cache.tgz.aa, .ab, ...`` of the module directories ``idents`` under
  ``root`` (``warp/<version>/``), in files of 15 MiB, holding only what a CUDA load
  reads (binaries and metadata); other directories in ``root`` (an earlier run's) are
  left out."""
  for old in os.listdir(out):
    if old.startswith("warp_cache.tgz."):
      os.remove(os.path.join(out, old))
  tgz = os.path.join(out, "warp_cache.tgz")
  base = os.path.dirname(os.path.dirname(root))  # the parent of warp/<version>
  with tarfile.open(tgz, "w:gz") as tar:
    for ident in sorted(set(idents)):
      for f in sorted(os.listdir(os.path.join(root, ident))):
        if f.endswith((".cubin", ".ptx", ".meta")):
          path = os.path.join(root, ident, f)
          tar.add(path, arcname=os.path.relpath(path, base))
  size = os.path.getsize(tgz)
  part, n = 15 << 20, 0
  with open(tgz, "rb") as src:
    while chunk := src.read(part):
      with open(f"{tgz}.{chr(97 + n // 26)}{chr(97 + n % 26)}", "wb") as dst:
        dst.write(chunk)
      n += 1
  os.remove(tgz)
  return size, n


def main(argv):
  del argv
  import warp  # pylint: disable=g-import-not-at-top
  out = os.path.abspath(_OUT.value)
  root = os.path.join(out, "warp", warp.__version__)
  os.makedirs(root, exist_ok=True)
  seen = record_loads()
  t0 = time.time()
  sim = run_simulator(_GRID.value)
  extra = model_block_dims(sim) if _EXTRA_BLOCK_DIMS.value else set()
  jobs = [(m, d, int(a)) for m, d in variants(seen, extra) for a in _ARCH.value]
  print(f"CPU run: {len(seen)} modules in {time.time() - t0:.0f} s; compiling "
        f"{len(jobs)} CUDA variants (extra block_dims {sorted(extra)})", flush=True)
  t1 = time.time()
  idents = []
  with concurrent.futures.ThreadPoolExecutor(_WORKERS.value) as pool:
    futures = [pool.submit(compile_variant, m, d, a, root) for m, d, a in jobs]
    for i, f in enumerate(concurrent.futures.as_completed(futures), 1):
      ident, d, a, s = f.result()
      idents.append(ident)
      print(f"[{i}/{len(jobs)} {time.time() - t1:.0f}s] {ident} block_dim={d} "
            f"sm_{a}: {s:.1f} s", flush=True)
  size, parts = pack(root, out, idents)
  print(f"done: {len(jobs)} variants in {time.time() - t1:.0f} s; {out}/warp_cache.tgz.* "
        f"({parts} files, {size / 2**20:.1f} MiB)")


if __name__ == "__main__":
  app.run(main)
