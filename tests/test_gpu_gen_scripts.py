"""The device scripts: gpu_gen_probe.sh + gpu_gen_collect.sh (a generation run in the
background comes home within the device tool's file limits and unpacks to the same
dataset), gpu_train_packed.sh (training on a carried packed dataset) and pieces.sh.

Run with the C MuJoCo backend on a 5 x 5 cloth (the scripts' MJX default is for the GPU).
"""

import json
import os
import shutil
import subprocess
import sys
import tarfile

import numpy as np
import pytest

from emdjax.data import dataset

ROOT = os.path.join(os.path.dirname(__file__), "..")
GEN = "--backend=cpu --grid=5 --num_train=2 --num_test=2 --num_val=2 --chunk_size=2"

pytestmark = pytest.mark.skipif(not shutil.which("bash"), reason="needs bash")


def _env(tmp_path, **kw):
  # python3 is this interpreter; HOME is private (the probe restores and packs ~/.cache/warp).
  path = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")
  return {**os.environ, "PATH": path, "HOME": str(tmp_path / "home"), **kw}


# The collector waits for the probe at most this long; the probe's tiny generation
# takes seconds, so only a hung probe reaches it (on a loaded machine too).
WAIT_S = 1200


def _run(script, env):
  return subprocess.run(["bash", os.path.join(ROOT, "scripts", script)], env=env,
                        capture_output=True, text=True, timeout=WAIT_S + 300)


@pytest.mark.slow
def test_probe_packs_and_collect_brings_it_home(tmp_path):
  (tmp_path / "home").mkdir()
  work, probe, pack, dest = (str(tmp_path / n) for n in ("gen", "genout", "genpack", "out"))
  pid = tmp_path / "probe.pid"
  env = _env(tmp_path, GEN_LIMIT_S=str(WAIT_S), BATCH="4", WORK=work, DEST=probe,
             PACK_DEST=pack, GEN_FLAGS=GEN)
  p = subprocess.Popen(["bash", os.path.join(ROOT, "scripts", "gpu_gen_probe.sh")], env=env,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  pid.write_text(str(p.pid))
  out = _run("gpu_gen_collect.sh", _env(tmp_path, WAIT_S=str(WAIT_S), WORK=work, PROBE_DEST=probe,
                                         PACK_DEST=pack, DEST=dest, PID_FILE=str(pid)))
  probe_out = p.communicate(timeout=60)[0]
  assert p.returncode == 0, probe_out
  assert "generate rc=0" in probe_out and "pack rc=0" in probe_out, probe_out
  assert out.returncode == 0, out.stderr
  assert "probe still running: no" in out.stdout
  # What comes home: one tarball and the packed vertices (no raw chunks once finished).
  files = sorted(os.path.relpath(os.path.join(d, f), dest)
                 for d, _, fs in os.walk(dest) for f in fs)
  assert files == ["dataset/vertices_part00.npy", "probe.tgz"], files
  home = tmp_path / "home_copy"
  with tarfile.open(os.path.join(dest, "probe.tgz")) as t:
    t.extractall(home, filter="data")
  small = home / "genout" / "pack_small"
  assert sorted(os.listdir(small)) == ["actions.npy", "hands.npy", "meta.json"]
  assert (home / "genout" / "generate.log").read_text().count("generate:") >= 1
  shutil.copy(os.path.join(dest, "dataset", "vertices_part00.npy"), small)
  rebuilt = str(tmp_path / "rebuilt")
  subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "pack_dataset.py"),
                  "--unpack", f"--src={small}", f"--dst={rebuilt}"], check=True,
                 capture_output=True)
  for split in ("train", "test", "validation"):
    a, b = dataset.load(work, split), dataset.load(rebuilt, split)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_allclose(a.vertices, b.vertices, rtol=0, atol=1.4 * 2**-11)


def test_collect_of_an_unfinished_run_brings_the_chunks(tmp_path):
  # No probe alive (a stale pid file) and no packed copy: the dataset directory as it
  # stands travels as rawdata pieces, unless RAW=0.
  work = tmp_path / "gen"
  work.mkdir()
  (work / "progress.json").write_text('{"chunks_done": 1, "rejected": [0]}')
  pid = tmp_path / "probe.pid"
  pid.write_text("999999999")
  kw = dict(WAIT_S="5", WORK=str(work), PROBE_DEST=str(tmp_path / "genout"),
            PACK_DEST=str(tmp_path / "genpack"), PID_FILE=str(pid))
  out = _run("gpu_gen_collect.sh", _env(tmp_path, DEST=str(tmp_path / "a"), **kw))
  assert out.returncode == 0, out.stderr
  assert sorted(os.listdir(tmp_path / "a")) == ["probe.tgz", "rawdata"]
  with tarfile.open(tmp_path / "a" / "rawdata" / "data.tgz.aa") as t:
    assert "gen/progress.json" in t.getnames()
  out = _run("gpu_gen_collect.sh", _env(tmp_path, DEST=str(tmp_path / "b"), RAW="0", **kw))
  assert out.returncode == 0 and os.listdir(tmp_path / "b") == ["probe.tgz"]
  # DEST is required.
  out = _run("gpu_gen_collect.sh", _env(tmp_path, **kw))
  assert out.returncode != 0 and "DEST must name" in out.stderr


def test_tar_pieces_splits_at_15_mib_and_drops_stale_pieces(tmp_path):
  # scripts/pieces.sh, which every GPU script uses to bring folders home: incompressible
  # 20 MiB in two pieces of <= 15 MiB that join to the same bytes; an older third piece
  # of the same name is gone (it would corrupt the concatenation).
  src = tmp_path / "src" / "data"
  src.mkdir(parents=True)
  payload = np.random.default_rng(0).bytes(20 * 2**20)
  (src / "blob.bin").write_bytes(payload)
  out = tmp_path / "out" / "x"
  out.mkdir(parents=True)
  (out / "data.tgz.ac").write_bytes(b"stale")
  script = f'source "{ROOT}/scripts/pieces.sh" && tar_pieces "{out}/data.tgz" "{src.parent}" data'
  r = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  pieces = sorted(os.listdir(out))
  assert pieces == ["data.tgz.aa", "data.tgz.ab"], pieces
  assert all(os.path.getsize(out / p) <= 15 * 2**20 for p in pieces)
  joined = tmp_path / "joined.tgz"
  joined.write_bytes(b"".join((out / p).read_bytes() for p in pieces))
  with tarfile.open(joined) as t:
    assert t.extractfile("data/blob.bin").read() == payload


@pytest.mark.slow
def test_train_packed_brings_table3_and_checkpoint_home(tmp_path):
  # scripts/gpu_train_packed.sh on a tiny packed dataset and a tiny model: what comes
  # home is one results tarball (with Table 3 in range) and checkpoint pieces that load.
  data, packed = tmp_path / "data", tmp_path / "packed"
  py = lambda script, *a: subprocess.run(
      [sys.executable, os.path.join(ROOT, "experiments", script), *a], check=True,
      capture_output=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
  py("generate_data.py", f"--out={data}", *GEN.split(), "--progress=false")
  py("pack_dataset.py", f"--src={data}", f"--dst={packed}")
  dest = tmp_path / "out"
  flags = ("--num_steps=4 --eval_every=2 --checkpoint_every=2 --features=2,2,2,2,2,4")
  env = _env(tmp_path, PACKED=str(packed), WORK=str(tmp_path / "work"), DEST=str(dest),
             TRAIN_S="200", EVAL_SPLITS="test", TRAIN_FLAGS=flags, JAX_PLATFORMS="cpu")
  out = _run("gpu_train_packed.sh", env)
  assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
  assert "train rc=0" in out.stdout and "evaluate prediction rc=0" in out.stdout
  pieces = sorted(os.listdir(dest / "ckpt"))
  assert pieces == ["C4_best.tgz.aa"] and sorted(os.listdir(dest)) == ["ckpt", "results.tgz"]
  with tarfile.open(dest / "results.tgz") as t:
    names = t.getnames()
    table = json.load(t.extractfile("./table3.json"))
  for name in ("./train.log", "./metrics.jsonl", "./curves.png", "./device.txt",
               "./table3.md", "./eval_prediction.log"):
    assert name in names, names
  res = table["results"]["C4"]["test"]
  assert all(0.0 <= res[m][p]["mean"] <= 1.0 for m in ("mse", "binary")
             for p in ("rec_before", "rec_after", "pred"))
  home = tmp_path / "home_run"
  home.mkdir()
  with tarfile.open(dest / "ckpt" / "C4_best.tgz.aa") as t:
    t.extractall(home, filter="data")
  from emdjax.eval import runs
  exp, params, _ = runs.load_run(str(home))
  assert exp.name.startswith("C4") and params is not None
  # Resuming on another machine: the run packed here (scripts/gpu_run_pack.sh), its
  # pieces collected by their install.sh in a fresh HOME, and the trainer going on from
  # step 4 to step 6 in a new WORK.
  run = tmp_path / "work" / "runs" / "C4"
  carried = tmp_path / "carried"
  pack = subprocess.run(["bash", os.path.join(ROOT, "scripts", "gpu_run_pack.sh"), str(run),
                         str(carried)], env=env, capture_output=True, text=True, timeout=120)
  assert pack.returncode == 0 and pack.stdout.strip() == "1", pack.stdout + pack.stderr
  home2 = tmp_path / "home2"
  inst = subprocess.run(["bash", str(carried / "p1" / "install.sh")], capture_output=True,
                        text=True, env={**env, "HOME": str(home2)})
  assert "carried run pieces: 1 of 1" in inst.stdout, inst.stdout + inst.stderr
  env3 = {**env, "HOME": str(home2), "WORK": str(tmp_path / "work3"),
          "DEST": str(tmp_path / "out_resume"), "RESUME": str(home2 / "carried_run"),
          "LAST": "1", "TRAIN_FLAGS": flags.replace("--num_steps=4", "--num_steps=6")}
  out = _run("gpu_train_packed.sh", env3)
  assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
  assert "carried run unpacked: 4" in out.stdout
  with open(tmp_path / "work3" / "runs" / "C4" / "metrics.jsonl") as f:
    steps = [json.loads(line)["step"] for line in f]
  assert steps[0] <= 4 and max(steps) == 6, steps  # the carried rows, then steps 5-6
  assert os.listdir(tmp_path / "out_resume" / "last") == ["C4_last.tgz.aa"]
  # A carried run missing a piece is refused before any work.
  (home2 / "carried_run" / "count").write_text("2")
  env3["WORK"], env3["DEST"] = str(tmp_path / "work4"), str(tmp_path / "out4")
  out = _run("gpu_train_packed.sh", env3)
  assert out.returncode == 2 and "holds 1 of 2 pieces" in out.stderr
  assert not (tmp_path / "out4").exists()
  # The pipeline's route (gpu_pipeline.sh): a dataset directory used as it is, the
  # intervals as settings, the results left in $WORK/results and no tarball in DEST.
  work2, dest2 = tmp_path / "work2", tmp_path / "out_pipe"
  env2 = {**env, "DATA": str(data), "WORK": str(work2), "DEST": str(dest2),
          "RESULTS_TGZ": "0", "EVAL_EVERY": "1", "CKPT_EVERY": "3", "LOG_EVERY": "1",
          "TRAIN_FLAGS": "--num_steps=3 --features=2,2,2,2,2,4"}
  out = _run("gpu_train_packed.sh", env2)
  assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
  assert sorted(os.listdir(dest2)) == ["ckpt"] and not (work2 / "data").exists()
  assert (work2 / "results" / "table3.json").exists()
  with open(work2 / "runs" / "C4" / "metrics.jsonl") as f:
    rows = [json.loads(line) for line in f]
  evals = sorted({r["step"] for r in rows if any(k.startswith("val") for k in r)})
  assert evals == [1, 2, 3], rows
  # Bad input: a clear error that names it, nothing written.
  env2["DATA"], env2["DEST"] = str(tmp_path / "nodata"), str(tmp_path / "out3")
  out = _run("gpu_train_packed.sh", env2)
  assert out.returncode == 2 and "not a dataset directory" in out.stderr
  env["PACKED"], env["DEST"] = str(tmp_path / "none"), str(tmp_path / "out2")
  out = _run("gpu_train_packed.sh", env)
  assert out.returncode == 2 and "no packed dataset" in out.stderr
  assert not (tmp_path / "out2").exists() and not (tmp_path / "out3").exists()
