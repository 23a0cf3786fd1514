"""End-to-end runs of the experiment launchers on a tiny dataset and a tiny model.

Each launcher runs as a subprocess exactly as a user types it; the checks are on
the structure of what it writes and on the numbers being finite and in range.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from emdjax.data import dataset
from emdjax.sim import cloth
from emdjax.sim.config import SimConfig

from conftest import ROOT, TINY_FEATURES_FLAG, csv_rows as _csv_rows, run_launcher as _run

TINY_MODEL = [TINY_FEATURES_FLAG]

def test_generate_launcher_wrote_a_complete_dataset(tiny_data):
  meta = json.load(open(os.path.join(tiny_data, "meta.json")))
  assert meta["complete"] is True
  v = np.load(os.path.join(tiny_data, "vertices.npy"), mmap_mode="r")
  assert v.shape == (14, 4, 25, 3) and np.all(np.isfinite(v))


@pytest.mark.slow
def test_ablation_writes_every_table(tiny_data, tmp_path):
  out = tmp_path / "results"
  _run("ablation.py", f"--data={tiny_data}", f"--workdir={tmp_path / 'runs'}",
       "--configs=C4,C5", "--num_steps=6", "--eval_every=3", *TINY_MODEL, f"--out={out}",
       "--splits=test", "--per_kind=1", "--time_plans=2")
  for stem in ("table3", "table4", "table4_times"):
    md = (out / f"{stem}.md").read_text()
    assert "Command: `python" in md and "ablation.py" in md and "Device: cpu" in md
  t3 = _csv_rows(out / "table3.csv")
  assert t3[0][:3] == ["split", "config", "measure"]
  assert {r[1] for r in t3[1:]} == {"C4", "C5"}
  for r in t3[1:]:
    mean = float(r[3].split()[0])
    assert 0.0 <= mean <= 1.0
    assert r[4] != "-"  # the paper's number sits beside ours
  t4 = _csv_rows(out / "table4.csv")
  names = {r[1] for r in t4[1:]}
  assert {"C4", "C5", "C5*", "do nothing", "random plan", "dataset actions"} <= names
  for r in t4[1:]:
    for cell in r[3:-1:2]:
      if cell != "-":
        assert 0.0 <= float(cell) <= 1.0
  t5 = _csv_rows(out / "table4_times.csv")
  assert {r[0] for r in t5[1:]} == {"C4", "C5", "C5*"}
  assert all(float(r[1].split()[0]) > 0 for r in t5[1:])
  assert any(f.startswith("plans_") for f in os.listdir(out / "figures"))
  # A rerun refuses to overwrite the tables before it trains or evaluates anything.
  before = {str(p): p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("*")}
  proc = _run("ablation.py", f"--data={tiny_data}", f"--workdir={tmp_path / 'runs'}",
              "--configs=C4", "--num_steps=6", "--eval_every=3", *TINY_MODEL, f"--out={out}",
              "--splits=test", "--per_kind=1", "--time_plans=0", check=False)
  assert proc.returncode != 0 and "refusing to overwrite" in proc.stderr
  assert proc.stdout == ""  # no "== C4 ..." training line
  assert {str(p): p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("*")} == before


@pytest.mark.slow
def test_train_then_evaluate_launchers(tiny_data, tmp_path):
  run = tmp_path / "run"
  _run("train.py", "--config=C4", f"--data={tiny_data}", f"--workdir={run}", "--num_steps=4",
       "--eval_every=2", "--checkpoint_every=2", *TINY_MODEL, "--progress=false")
  assert (run / "metrics.jsonl").exists() and (run / "curves.png").exists()
  # The voxel subdivision follows the dataset's grid (5 x 5: 0.35 m spacing).
  from emdjax.data import config as data_config, voxel
  from emdjax.eval import runs
  exp, _, _ = runs.load_run(str(run))
  assert exp.voxel.subdivide == voxel.subdivision_for(0.35, data_config.VoxelConfig()) > 5
  out = tmp_path / "results"
  _run("evaluate_prediction.py", f"--data={tiny_data}", f"--runs={run}", "--splits=test",
       f"--out={out}")
  res = json.load(open(out / "table3.json"))["results"]["C4"]["test"]
  for measure in ("mse", "binary"):
    for pathway in ("rec_before", "rec_after", "pred"):
      s = res[measure][pathway]
      assert 0.0 <= s["mean"] <= 1.0 and s["n"] == 18
  _run("evaluate_planning.py", f"--data={tiny_data}", f"--runs={run}", "--planners=latent",
       "--splits=test", "--per_kind=1", "--baselines=nothing", "--figures=0",
       "--time_plans=0", f"--out={out}")
  plan = json.load(open(out / "table4.json"))["results"]["test"]
  assert set(plan) == {"C4", "do nothing"}
  assert set(plan["C4"]) == {"1-0", "1-1", "1-2", "2-0", "2-1", "3-0"}
  assert all(0.0 <= s["mean"] <= 1.0 for s in plan["C4"].values())
  # The grasp-on-cloth cost and a search budget get their own rows; a negative weight
  # or a bad budget is refused up front.
  _run("evaluate_planning.py", f"--data={tiny_data}", f"--runs={run}", "--planners=latent",
       "--splits=test", "--per_kind=1", "--baselines=", "--figures=0", "--time_plans=0",
       "--grasp_on_cloth=5", "--plan_budget=3x4", "--warm_start", "--stem=table4g",
       f"--out={out}")
  plan = json.load(open(out / "table4g.json"))["results"]["test"]
  assert set(plan) == {"C4 +grasp +warm @3x4"}
  assert all(0.0 <= s["mean"] <= 1.0 for s in plan["C4 +grasp +warm @3x4"].values())
  for flag, msg in (("--grasp_on_cloth=-1", "grasp_on_cloth must be a finite weight"),
                    ("--grasp_radius=nan", "grasp_radius must be a finite number"),
                    ("--plan_budget=3by4", "INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL], e.g. 10x100 (the paper's) or "
                     "10x100p10r0.01, got '3by4'")):
    proc = _run("evaluate_planning.py", f"--data={tiny_data}", f"--runs={run}", flag,
                "--stem=table4bad", f"--out={out}", check=False)
    assert proc.returncode != 0 and msg in proc.stderr
    assert not (out / "table4bad.md").exists()
  # The two tables score the same tasks: their rows compare task by task.
  _run("compare_rows.py", f"--a={out / 'table4.json'}", "--a_row=C4",
       f"--b={out / 'table4g.json'}", "--b_row=C4 +grasp +warm @3x4", f"--out={out}")
  rows = _csv_rows(out / "paired.csv")
  assert rows[0][:3] == ["split", "kind", "tasks"]
  assert [r[1] for r in rows[1:]] == ["1-0", "1-1", "1-2", "2-0", "2-1", "3-0", "all"]
  assert rows[-1][2] == "6" and abs(float(rows[-1][5])) <= 1.0
  proc = _run("compare_rows.py", f"--a={out / 'table4.json'}", "--a_row=C9", "--b_row=C4",
              f"--out={out}", "--stem=paired_bad", check=False)
  assert proc.returncode != 0 and "no row 'C9'" in proc.stderr


@pytest.mark.slow
def test_view_plan_renders_headless(tiny_data, tmp_path):
  run = tmp_path / "run"
  _run("train.py", "--config=C4", f"--data={tiny_data}", f"--workdir={run}", "--num_steps=2",
       "--eval_every=2", "--checkpoint_every=2", *TINY_MODEL, "--progress=false")
  png = tmp_path / "plan.png"
  out = _run("view_plan.py", f"--data={tiny_data}", f"--run={run}", "--kind=1-0",
             f"--out={png}")
  assert "binary error to the goal" in out
  with open(png, "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  gif = tmp_path / "plan.gif"
  out = _run("view_plan.py", f"--data={tiny_data}", f"--run={run}", "--kind=1-0",
             f"--out={png}", f"--video={gif}", "--video_every=40")
  frames = int(out.split(f"wrote {gif} (")[1].split(" frames")[0])
  from PIL import Image
  with Image.open(gif) as im:
    assert im.format == "GIF" and im.n_frames == frames >= 1
  bad = _run("view_plan.py", f"--data={tiny_data}", f"--run={run}", "--video=x.avi",
             check=False)
  assert bad.returncode != 0 and "--video must end in .gif or .mp4" in bad.stderr


def test_mesh_triangles_cover_grid():
  from emdjax.eval import render
  tris = render.mesh_triangles(3)
  assert tris.shape == (8, 3) and tris.min() == 0 and tris.max() == 8
  # Every quad's two triangles share its diagonal and together use its four corners.
  assert set(tris[0]) | set(tris[4]) == {0, 1, 3, 4}


def test_cloth_video_writes_every_frame_and_refuses_bad_input(tmp_path):
  from PIL import Image
  from emdjax.eval import render
  flat = cloth.flat_vertices(SimConfig(grid=3))
  frames = np.stack([flat + [0.0, 0.0, 0.05 * k] for k in range(4)])
  held = np.zeros(frames.shape[:2], bool)
  held[:2, 0] = True
  path = render.cloth_video(str(tmp_path / "v.gif"), frames, [f"f{k}" for k in range(4)],
                            held, fps=10)
  with Image.open(path) as im:
    assert im.format == "GIF" and im.n_frames == 4
  with pytest.raises(ValueError, match="must end in .gif or .mp4"):
    render.cloth_video(str(tmp_path / "v.avi"), frames)
  with pytest.raises(ValueError, match="frames must be"):
    render.cloth_video(str(tmp_path / "w.gif"), frames[0])
  with pytest.raises(ValueError, match="3 titles for 4 frames"):
    render.cloth_video(str(tmp_path / "w.gif"), frames, ["a", "b", "c"])
  with pytest.raises(ValueError, match="pinned must be"):
    render.cloth_video(str(tmp_path / "w.gif"), frames, pinned=held[:2])
  assert not (tmp_path / "w.gif").exists()


def test_train_choice_picks_the_fastest_whole_step(tmp_path):
  log = tmp_path / "parts.log"
  step = "train step (sampling + grads + update)"
  rows = [{"task": "train_parts", "part": "sample_batch", "ms": 0.1},
          {"task": "train_parts", "part": step, "ms": 9.0, "sample_ahead": 0},
          {"task": "train_parts", "part": step, "ms": 4.0, "sample_ahead": 200},
          # faster, but bfloat16 changes the numbers: never chosen
          {"task": "train_parts", "part": step, "ms": 2.0, "sample_ahead": 0,
           "compute_dtype": "bfloat16"},
          # faster, but a scan unroll or convolution the training step does not run:
          # skipped (rows of older benchmarks name them)
          {"task": "train_parts", "part": step, "ms": 1.0, "scan_unroll": 4},
          {"task": "train_parts", "part": step, "ms": 1.0, "conv_impl": "xla"},
          {"task": "train_parts", "part": "encoder fwd", "ms": 0.01}]
  log.write_text("W1212 a warning line\n" + "\n".join(map(json.dumps, rows)) + "\n| table |\n")
  script = os.path.join(ROOT, "scripts", "train_choice.py")
  run = lambda p: subprocess.run([sys.executable, script, str(p)], capture_output=True,
                                 text=True, check=True).stdout.strip()
  assert run(log) == "--sample_ahead=200"
  out = tmp_path / "parts.json"
  out.write_text(json.dumps({"task": "train_parts", "rows": rows}))
  assert run(out) == "--sample_ahead=200"
  (tmp_path / "none.log").write_text("no rows yet\n")
  assert run(tmp_path / "none.log") == ""
  # The fastest step samples inside each step (the default): no flag.
  inside = rows + [{"task": "train_parts", "part": step, "ms": 3.0, "sample_ahead": 0,
                    "conv_impl": "gemm"}]
  (tmp_path / "inside.json").write_text(json.dumps({"rows": inside}))
  assert run(tmp_path / "inside.json") == ""


@pytest.mark.slow
def test_benchmark_sim_task_writes_its_rows(tmp_path):
  # The benchmark's CPU-cheap settings: a 5 x 5 cloth for two steps' worth of drag.
  out = tmp_path / "sim.json"
  _run("benchmark.py", "--task=sim", "--backend=cpu", "--grid=5", "--worlds=2",
       "--steps=20", "--repeats=0", "--rest_speed=0.5", f"--out={out}")
  rows = json.load(open(out))["rows"]
  assert len(rows) == 1 and rows[0]["world_steps"] >= 2 * 20 and rows[0]["slots"] == 2
  assert rows[0]["world_steps_per_s"] > 0 and rows[0]["graph_mode"] == "default"
  assert rows[0]["start"] == "flat"
  # No settling in the fixed-step mode: a dragged cloth is still moving at the end.
  assert rows[0]["diverged"] == 2 and rows[0]["diverged_reasons"] == {"not_at_rest": 2}
  speeds = rows[0]["end_speed_m_s"]
  assert 0.5 < speeds["p50"] <= speeds["p90"] <= speeds["max"]  # above rest_speed
  assert "epa_worlds" not in rows[0]  # C MuJoCo: no EPA count
  # An existing --out is refused before any work and left as it was.
  before = out.read_bytes()
  again = _run("benchmark.py", "--task=sim", "--backend=cpu", "--grid=5", "--worlds=2",
               "--steps=20", "--repeats=0", f"--out={out}", check=False)
  assert again.returncode != 0 and "refusing to overwrite" in again.stderr
  assert out.read_bytes() == before
  # From stored (here: flat-start, i.e. dragged) states of a dataset, even an unfinished one.
  data = tmp_path / "data"
  w = dataset.DatasetWriter(str(data), {"a": 1}, 4, 2, 25, 2,
                            {"train": (0, 2), "test": (2, 3), "validation": (3, 4)})
  flat = cloth.flat_vertices(SimConfig(grid=5))
  w.write_chunk(0, np.broadcast_to(flat + [0.1, 0.0, 0.0], (2, 3, 25, 3)),
                np.zeros((2, 2, 6)), np.ones((2, 2)), 0)
  out = tmp_path / "sim_from_data.json"
  _run("benchmark.py", "--task=sim", "--backend=cpu", "--grid=5", "--worlds=2",
       "--steps=20", "--repeats=0", f"--start_data={data}", "--start_state=2", f"--out={out}")
  row = json.load(open(out))["rows"][0]
  assert row["start"] == f"state 2 of {data}" and row["world_steps"] >= 2 * 20
  bad = _run("benchmark.py", "--task=sim", "--backend=cpu", "--grid=7", "--worlds=1",
             "--steps=20", "--repeats=0", f"--start_data={data}", check=False)
  assert bad.returncode != 0 and "holds 25 vertices per state" in bad.stderr


@pytest.mark.slow
def test_benchmark_plan_task_writes_its_rows(tmp_path):
  # C4 (tiny widths) plans that stop after one stagnant iteration, in both gradient modes.
  out = tmp_path / "plan.json"
  _run("benchmark.py", "--task=plan", "--plan_lengths=1", "--plan_batch=2", "--repeats=1",
       "--plan_patience=1", "--grad_mode=reverse,forward", "--plan_check_every=1,3",
       *TINY_MODEL, f"--out={out}")
  rows = json.load(open(out))["rows"]
  assert [(r["task"], r["check_every"], r["grad_mode"]) for r in rows] == [
      ("plan", 1, "reverse"), ("plan_batch", 1, "reverse"), ("plan", 1, "forward"),
      ("plan_batch", 1, "forward"), ("plan", 3, "reverse"), ("plan_batch", 3, "reverse"),
      ("plan", 3, "forward"), ("plan_batch", 3, "forward")]
  single = [r for r in rows if r["task"] == "plan"]
  assert all(r["latency_ms"] > 0 and 1 <= r["iterations"] <= 100 for r in single)
  # Every combination plans the same task with the same key, and check_every does not
  # change a search: the iteration counts of check_every 1 and 3 agree per gradient mode.
  iters = {(r["grad_mode"], r["check_every"]): r["iterations"] for r in single}
  assert all(iters[(g, 1)] == iters[(g, 3)] for g in ("reverse", "forward")), iters
  # The config's (the paper's) budget, with the patience of --plan_patience.
  assert {r["budget"] for r in rows} == {"10x100p1"}
  # Forward mode counts (1 + 6 n) / 2 times reverse mode's FLOPs through M (n = 1:
  # 3.5x); the start's and goal's encodings cost the same in both (tiny widths: 2.7x
  # in all, measured). A benchmark that ignored the mode would report 1x.
  assert single[1]["gflop_per_plan_max"] > 2.5 * single[0]["gflop_per_plan_max"]


@pytest.mark.slow
def test_benchmark_train_task_times_each_sample_ahead(tmp_path):
  out = tmp_path / "train.json"
  _run("benchmark.py", "--task=train", "--grid=5", "--steps_per_call=2", "--repeats=1",
       "--sample_ahead=0,2", "--candidate_search=all", *TINY_MODEL,
       f"--out={out}")
  rows = json.load(open(out))["rows"]
  assert [(r["task"], r["sample_ahead"], r["steps_per_call"]) for r in rows] == [
      ("train", 0, 2), ("train", 2, 2)]
  assert {r["candidate_search"] for r in rows} == {"all"}
  assert {r["flat_params"] for r in rows} == {False}  # "auto", as this CPU resolves it
  assert {r["config"] for r in rows} == {"C4 features=2,2,2,2,2,4"}  # the sizes named
  for r in rows:
    assert r["steps_per_s"] > 0 and r["sample_batch_ms"] > 0
    np.testing.assert_allclose(r["paper_schedule_min"], 1_250_000 / r["steps_per_s"] / 60)


@pytest.mark.slow
def test_benchmark_kernels_task_counts_launches_per_step_and_iteration(tmp_path):
  out = tmp_path / "kernels.json"
  _run("benchmark.py", "--task=kernels", "--target=local", "--grid=5", "--steps_per_call=2",
       "--sample_ahead=0", "--flat_params=1,0", "--fold_biases=1,0",
       "--plan_lengths=1", "--grad_mode=reverse", "--plan_check_every=1,3", "--prepare=1,0",
       *TINY_MODEL, f"--out={out}")
  rows = json.load(open(out))["rows"]
  # fold_biases acts only with flat_params: no second tree row.
  assert [(r["program"], r.get("check_every"), r.get("prepare"), r.get("flat_params"),
           r.get("fold_biases")) for r in rows] == [
      ("train_steps", None, None, True, True), ("train_steps", None, None, True, False),
      ("train_steps", None, None, False, False),
      ("plan", 1, True, None, None), ("plan", 1, False, None, None),
      ("plan", 3, True, None, None), ("plan", 3, False, None, None)]
  train, folded_not, _, plan1, _, plan3, _ = rows
  # Each of M's bias gradients comes out of its weight-gradient GEMM.
  assert train["launches_per_step"] < folded_not["launches_per_step"]
  assert train["launches_per_step"] > 10 and train["steps_per_call"] == 2
  assert train["candidate_search"] == "loop"  # "auto", as this CPU backend resolves it
  assert sum(train["by_opcode"].values()) > 0 and train["top_scopes"]
  # check_every = 3 unrolls three iterations per loop trip: per iteration it launches
  # no more than one iteration per trip does (the stop test is shared).
  assert 0 < plan3["launches_per_iteration"] <= plan1["launches_per_iteration"]
  assert plan1["n"] == 1 and plan1["target"] == "local"
  # Without JAX's CUDA plugin a deviceless H100 compile is a usage error that says so.
  bad = _run("benchmark.py", "--task=kernels", "--target=h100", "--grid=5",
             "--steps_per_call=2", check=False)
  assert bad.returncode != 0 and "CUDA plugin" in bad.stderr


@pytest.mark.slow
def test_solver_fidelity_writes_its_table_and_refuses_to_overwrite(tiny_data, tmp_path):
  out = tmp_path / "fid"
  _run("solver_fidelity.py", f"--data={tiny_data}", "--num=4", "--budgets=20:10,4:2",
       f"--out={out}")
  rows = _csv_rows(out / "solver_fidelity.csv")
  assert rows[0][:2] == ["CG : line search", "binary error mean"]
  assert [r[0] for r in rows[1:]] == ["20 : 10 (dataset)", "4 : 2"]
  for r in rows[1:]:
    mean, median, worst = (float(x) for x in r[1:4])
    assert 0.0 <= median <= worst <= 1.0 and 0.0 <= mean <= worst
    assert float(r[4]) >= 0 and int(r[5]) >= 0 and float(r[6]) > 0
  md = (out / "solver_fidelity.md").read_text()
  assert "Command: `python" in md and "solver_fidelity.py" in md
  result = json.load(open(out / "solver_fidelity.json"))["results"]
  assert set(result) == {"20:10", "4:2"} and result["4:2"]["transitions"] == 4
  before = md
  proc = _run("solver_fidelity.py", f"--data={tiny_data}", "--num=4", f"--out={out}",
              check=False)
  assert proc.returncode != 0 and "refusing to overwrite" in proc.stderr
  assert (out / "solver_fidelity.md").read_text() == before
  proc = _run("solver_fidelity.py", f"--data={tiny_data}", "--budgets=20", f"--out={out}_b",
              check=False)
  assert proc.returncode != 0 and "CG:line-search" in proc.stderr


def test_fidelity_transitions_take_every_step_of_the_first_sequences(tiny_data):
  from emdjax.eval import fidelity  # pylint: disable=g-import-not-at-top
  t = fidelity.transitions(tiny_data, "test", 4)
  s = dataset.load(tiny_data, "test")
  assert t.before.shape == (4, 25, 3) and t.actions.shape == (4, 6) and t.sequences == 2
  np.testing.assert_array_equal(t.before[3], s.vertices[1, 0])
  np.testing.assert_array_equal(t.after[2], s.vertices[0, 3])
  np.testing.assert_array_equal(t.actions[1], s.actions[0, 1])
  with pytest.raises(ValueError, match="num must be in"):
    fidelity.transitions(tiny_data, "test", 19)
