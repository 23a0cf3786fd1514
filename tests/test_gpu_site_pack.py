"""scripts/gpu_site_pack.sh: staged wheels -> xz pieces -> the same site directory."""

import os
import shutil
import subprocess
import zipfile

import pytest

SCRIPT = os.path.join(os.path.dirname(__file__), "..", "scripts", "gpu_site_pack.sh")

pytestmark = pytest.mark.skipif(
    not all(shutil.which(t) for t in ("git", "unzip", "xz", "python3")),
    reason="needs git, unzip, xz and python3")


def _wheel(path, files):
  with zipfile.ZipFile(path, "w") as z:
    for name, data in files.items():
      z.writestr(name, data)


def test_pieces_unpack_to_the_wheels_contents(tmp_path):
  repo = tmp_path / "repo"
  (repo / ".gpuwheels" / "p1").mkdir(parents=True)
  (repo / ".gpuwheels" / "p2").mkdir()
  subprocess.run(["git", "init", "-q", str(repo)], check=True)
  small = {"small/__init__.py": "X = 1\n", "small-1.0.dist-info/METADATA": "Name: small\n"}
  _wheel(repo / ".gpuwheels" / "p1" / "small-1.0-py3-none-any.whl", small)
  # A large incompressible wheel, split as stage_wheels.sh splits them.
  blob = os.urandom(3 << 20)
  big = tmp_path / "warp_lang-1.0-py3-none-any.whl"
  _wheel(big, {"warp/bin/blob.so": blob, "warp/tests/t.py": "skip me\n",
               "warp/__init__.py": "V = 2\n"})
  data = big.read_bytes()
  half = len(data) // 2
  (repo / ".gpuwheels" / "p1" / f"{big.name}.part00of02").write_bytes(data[:half])
  (repo / ".gpuwheels" / "p2" / f"{big.name}.part01of02").write_bytes(data[half:])
  out = subprocess.run(["bash", SCRIPT], cwd=repo, env={**os.environ, "PIECE_MB": "2"},
                       capture_output=True, text=True, check=True)
  n = int(out.stdout.strip())
  assert n == 2 and (repo / ".gpusite" / "count").read_text().strip() == "2"
  # Equal halves, not a full first piece and a remainder: each call has equal room.
  sizes = [(repo / ".gpusite" / f"p{k}" / f"site.tar.xz.a{c}").stat().st_size
           for k, c in ((1, "a"), (2, "b"))]
  assert abs(sizes[0] - sizes[1]) <= 1 and max(sizes) <= 2 << 20, sizes
  home = tmp_path / "home"
  home.mkdir()
  env = {**os.environ, "HOME": str(home)}
  first = subprocess.run(["bash", str(repo / ".gpusite" / "p1" / "install.sh")], env=env,
                         capture_output=True, text=True, check=True)
  assert "of 2" in first.stdout and not (home / "gpusite" / ".done").exists()
  last = subprocess.run(["bash", str(repo / ".gpusite" / "p2" / "install.sh")], env=env,
                        capture_output=True, text=True, check=True)
  assert "GPU packages ready" in last.stdout
  site = home / "gpusite"
  assert (site / "small" / "__init__.py").read_text() == "X = 1\n"
  assert (site / "warp" / "bin" / "blob.so").read_bytes() == blob
  assert not (site / "warp" / "tests").exists()  # warp's tests and examples are dropped


def test_refuses_without_staged_wheels(tmp_path):
  subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
  out = subprocess.run(["bash", SCRIPT], cwd=tmp_path, capture_output=True, text=True)
  assert out.returncode == 2 and "stage_wheels.sh" in out.stderr
  assert not (tmp_path / ".gpusite").exists()
