"""scripts/warp_aot.py: recording launches, compiling CUDA kernels without a GPU, packing."""

import importlib.util
import os
import tarfile

import pytest

wp = pytest.importorskip("warp")

_SPEC = importlib.util.spec_from_file_location(
    "warp_aot", os.path.join(os.path.dirname(__file__), "..", "scripts", "warp_aot.py"))
warp_aot = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(warp_aot)


@wp.kernel
def _double(a: wp.array(dtype=float)):
  i = wp.tid()
  a[i] = 2.0 * a[i]


@pytest.fixture
def restore_warp():
  from warp._src import context  # pylint: disable=g-import-not-at-top
  saved = context._resolve_launch_block_dim, context.Module.load  # pylint: disable=protected-access
  yield
  context._resolve_launch_block_dim, context.Module.load = saved  # pylint: disable=protected-access


def test_record_loads_keeps_the_block_dim_cuda_would_use(restore_warp):
  del restore_warp
  seen = warp_aot.record_loads()
  a = wp.array([1.0, 2.0], dtype=float, device="cpu")
  wp.launch(_double, dim=2, inputs=[a], device="cpu")  # no block_dim: CUDA's 256
  wp.launch(_double, dim=2, inputs=[a], device="cpu", block_dim=64)
  assert a.numpy().tolist() == [4.0, 8.0]
  module, dims = seen[_double.module.name]
  assert module is _double.module
  assert dims == {256, 64}  # the CPU itself ran both at block_dim 1


def test_variants_add_table_block_dims_only_where_the_cpu_asked_for_one():
  class M:
    options = {"block_dim": 256}

  a, b = M(), M()
  seen = {"a": (a, {256}), "b": (b, {1})}
  got = warp_aot.variants(seen, {32, 128})
  assert got == [(a, 256), (b, 1), (b, 32), (b, 128)]


def test_compiles_cubin_under_the_name_a_cuda_load_looks_for_and_packs_it(tmp_path):
  root = tmp_path / "warp" / wp.__version__
  module = _double.module
  ident, block_dim, arch, _ = warp_aot.compile_variant(module, 128, 90, str(root))
  assert (ident, block_dim, arch) == (module.get_module_identifier(block_dim=128), 128, 90)
  name = module._get_compile_output_name(None, 90, use_ptx=False, block_dim=128)  # pylint: disable=protected-access
  assert name.endswith(".sm90.cubin")
  assert (root / ident / name).stat().st_size > 0
  assert (root / ident / f"{ident}.meta").exists()
  out = tmp_path / "pack"
  out.mkdir()
  (out / "warp_cache.tgz.zz").write_bytes(b"stale")  # an old pack is replaced
  (root / "wp_stale_0000000").mkdir()  # an earlier run's module: not packed
  (root / "wp_stale_0000000" / "wp_stale_0000000.sm90.cubin").write_bytes(b"old")
  size, parts = warp_aot.pack(str(root), str(out), [ident])
  assert parts == 1 and size > 0
  assert sorted(os.listdir(out)) == ["warp_cache.tgz.aa"]
  with tarfile.open(out / "warp_cache.tgz.aa") as tar:
    names = tar.getnames()
  assert f"warp/{wp.__version__}/{ident}/{name}" in names
  assert not any(n.endswith(".cu") or "stale" in n for n in names)


def test_prefer_cubin_keeps_a_chosen_format(monkeypatch):
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  monkeypatch.setattr(wp.config, "cuda_output", None)
  backends.prefer_cubin()
  assert wp.config.cuda_output == "cubin"
  monkeypatch.setattr(wp.config, "cuda_output", "ptx")
  backends.prefer_cubin()
  assert wp.config.cuda_output == "ptx"
