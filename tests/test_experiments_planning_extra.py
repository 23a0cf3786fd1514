"""End-to-end runs of compare_planners.py, region_goal.py and search_budget.py on the
tiny dataset and tiny run of conftest.py.

The launchers run as subprocesses exactly as a user types them. The run is an
initialised C4 net of tiny width saved as a run's best checkpoint in-process (the
train launcher has its own tests; these launchers only read a checkpoint).
"""

import json

import jax
import numpy as np
import pytest

from conftest import csv_rows as _csv_rows, run_launcher as _run, save_run as _save_run


@pytest.mark.slow
def test_compare_planners_writes_the_table(tiny_data, tiny_run, tmp_path):
  out = tmp_path / "results"
  args = [f"--data={tiny_data}", f"--runs={tiny_run}", "--splits=test", "--per_kind=1",
          "--kinds=1-0,1-2", "--population=8", "--iterations=3", "--num_elites=2",
          f"--out={out}"]
  _run("compare_planners.py", *args)
  md = (out / "compare_planners.md").read_text()
  assert "Command: `python" in md and "compare_planners.py" in md and "Device: cpu" in md
  rows = _csv_rows(out / "compare_planners.csv")
  assert rows[0][:3] == ["split", "planner", "kind"]
  got = {(r[1], r[2]) for r in rows[1:]}
  for name in ("C4 iRprop-", "C4 CEM", "C4 random shooting", "do nothing"):
    assert {(name, "1-0"), (name, "1-2"), (name, "all")} <= got
  by = {(r[1], r[2]): r for r in rows[1:]}
  for name in ("C4 iRprop-", "C4 CEM", "C4 random shooting"):
    for kind in ("1-0", "1-2", "all"):
      r = by[(name, kind)]
      assert 0.0 <= float(r[3]) <= 1.0
      assert float(r[6]) >= 0 and float(r[7]) >= 0  # printed rounded
  # Sampling spends exactly population x rounds forward evaluations per plan.
  assert by[("C4 CEM", "1-0")][8] == "24 fwd"
  evals, kind = by[("C4 iRprop-", "1-0")][8].split()
  assert kind == "fwd+bwd" and 10 <= int(evals) <= 1000 and int(evals) % 10 == 0
  res = json.load(open(out / "compare_planners.json"))["results"]["test"]
  assert len(res["C4 CEM"]["1-2"]["round_seconds"]) == 1  # one timed plan per round
  for name in ("C4 iRprop-", "C4 CEM", "C4 random shooting"):
    for kind in ("1-0", "1-2"):  # timed after compiling: at full precision, non-zero
      assert res[name][kind]["plan_seconds_per_task"] > 0
      assert all(t > 0 for t in res[name][kind]["round_seconds"])
  # Per-task errors are kept, so compare_rows.py can pair two planners task by task.
  for row in ("C4 CEM", "C4 iRprop-", "do nothing"):
    cell = res[row]["1-0"]
    assert len(cell["errors"]) == 1 and cell["errors"][0] == pytest.approx(cell["mean"])
  paired = _run("compare_rows.py", f"--a={out / 'compare_planners.json'}",
                "--a_row=C4 iRprop-", f"--b={out / 'compare_planners.json'}",
                "--b_row=C4 CEM", f"--out={out}", "--stem=paired")
  assert (out / "paired.md").exists(), paired
  # The do-nothing row scores the start state: a planner's error is a real number
  # in [0, 1] beside it, and "all" averages the kinds' tasks.
  nothing = [float(by[("do nothing", k)][3]) for k in ("1-0", "1-2")]
  assert float(by[("do nothing", "all")][3]) == pytest.approx(np.mean(nothing), abs=1e-4)
  with pytest.raises(AssertionError, match="refusing to overwrite"):
    _run("compare_planners.py", *args)
  # The grasp-on-cloth cost goes to every planner; its rows are marked.
  _run("compare_planners.py", *args[:-1], "--planners=irprop,cem", "--kinds=1-0",
       "--grasp_on_cloth=5", "--do_nothing=false", "--stem=grasp", f"--out={out}")
  got = {r[1] for r in _csv_rows(out / "grasp.csv")[1:]}
  assert got == {"C4 iRprop- +grasp", "C4 CEM +grasp"}
  # A radius other than the default half voxel is named in the row.
  _run("compare_planners.py", *args[:-1], "--planners=irprop", "--kinds=1-0",
       "--grasp_on_cloth=5", "--grasp_radius=0.02", "--do_nothing=false",
       "--stem=grasp_r", f"--out={out}")
  assert {r[1] for r in _csv_rows(out / "grasp_r.csv")[1:]} == {"C4 iRprop- +grasp r=2cm"}


@pytest.mark.slow
def test_region_goal_launcher_writes_scores_and_figure(tiny_data, tiny_run, tmp_path):
  out = tmp_path / "region"
  _run("region_goal.py", f"--data={tiny_data}", f"--runs={tiny_run}", "--regions=left",
       "--steps=1", "--num_instances=2", "--max_iterations=3", f"--out={out}")
  md = (out / "region_goal.md").read_text()
  assert "region_goal.py" in md and "Device: cpu" in md
  rows = _csv_rows(out / "region_goal.csv")
  assert rows[0][:2] == ["region", "box lo (m)"]
  assert [r[0] for r in rows[1:]] == ["left", "left (scripted fold)"]
  res = json.load(open(out / "region_goal.json"))["results"][0]
  # The flat 1.4 m cloth spans [-0.7, 0.7]^2: the left half plus one voxel (0.0625 m).
  np.testing.assert_allclose(res["lo"], [-0.7625, -0.7625, 0.0], atol=1e-4)
  np.testing.assert_allclose(res["hi"], [0.0625, 0.7625, 0.25], atol=1e-4)
  # Before planning 11 of the 24 occupied voxel columns per row lie right of the box.
  assert res["before"]["outside"] == pytest.approx(11 / 24, abs=1e-6)
  assert res["before"]["occupancy_ratio"] == 1.0
  for k in ("outside", "outside_fraction", "occupancy_ratio"):
    assert 0.0 <= res["after"][k] <= 2.0
  assert len(res["actions"]) == 1 and len(res["actions"][0]) == 6
  # The reference fold grasps the right edge's corners and moves them across (1.4 m).
  np.testing.assert_allclose(res["scripted"]["action"], [0.7, -0.7, 0.7, 0.7, -1.4, 0.0],
                             atol=1e-5)
  with open(out / "region_goal.png", "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  # The grasp-on-cloth term joins the region costs (named in the provenance), and a bad
  # weight is refused before anything is written.
  out2 = tmp_path / "region_grasp"
  _run("region_goal.py", f"--data={tiny_data}", f"--runs={tiny_run}", "--regions=left",
       "--steps=1", "--num_instances=2", "--max_iterations=3", "--grasp_on_cloth=10",
       "--grasp_radius=0.02", f"--out={out2}")
  assert "grasp on cloth 10.0 (radius 0.02 m)" in (out2 / "region_goal.md").read_text()
  for flags, msg in ((["--grasp_on_cloth=-1"], "grasp_on_cloth must be a finite weight"),
                     (["--grasp_on_cloth=1", "--grasp_radius=-0.01"],
                      "grasp_radius must be a finite number of metres")):
    bad = _run("region_goal.py", f"--data={tiny_data}", f"--runs={tiny_run}", *flags,
               f"--out={tmp_path / 'region_bad'}", check=False)
    assert bad.returncode != 0 and msg in bad.stderr
    assert not (tmp_path / "region_bad").exists()


@pytest.fixture(scope="session")
def lively_run(tmp_path_factory, tiny_run):
  """tiny_run with E's and M's weights scaled up: at the paper's init a tiny net's
  discretized latents are all 0, and so is every plan's loss."""
  from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
  exp, params, _ = runs.load_run(tiny_run)
  params = {**params, "encoder": jax.tree.map(lambda x: 20 * x, params["encoder"]),
            "manipulator": jax.tree.map(lambda x: 20 * x, params["manipulator"])}
  return _save_run(str(tmp_path_factory.mktemp("runs") / "C4_lively"), exp, params)


@pytest.mark.slow
def test_search_budget_launcher_compares_budgets_task_by_task(tiny_data, lively_run, tmp_path):
  out = tmp_path / "budget"
  args = [f"--data={tiny_data}", f"--run={lively_run}", "--splits=test", "--per_kind=1",
          "--kinds=1-0,2-0", "--budgets=10x6,10x2,3x6,10X6p1r0.5", "--time_plans=1", f"--out={out}"]
  _run("search_budget.py", *args)
  md = (out / "search_budget.md").read_text()
  assert "Command: `python" in md and "search_budget.py" in md and "Device: cpu" in md
  rows = _csv_rows(out / "search_budget.csv")
  assert rows[0][:4] == ["split", "kind", "budget", "loss"]
  by = {(r[1], r[2]): r for r in rows[1:]}
  assert set(by) == {(k, b) for k in ("1-0", "2-0", "all")
                     for b in ("10x6", "10x2", "3x6", "10x6p1r0.5")}  # specs canonical
  for k in ("1-0", "2-0", "all"):  # the reference against itself
    assert by[(k, "10x6")][4:7] == ["1.0000", "0.000", "1.00"]
  for k in ("1-0", "2-0"):
    assert float(by[(k, "10x6")][7]) == 6 and float(by[(k, "10x2")][7]) == 2
    assert float(by[(k, "10x6")][9]) >= 0  # printed rounded
  # A FLOP count grows with the iterations (and the plan length).
  assert float(by[("1-0", "10x6")][8]) > float(by[("1-0", "10x2")][8])
  assert float(by[("2-0", "10x6")][8]) > float(by[("1-0", "10x6")][8])
  # 10x2 is the first 2 iterations of 10x6's searches (same keys, same instances): its
  # best loss can only be the same or worse, task by task.
  res = json.load(open(out / "search_budget.json"))["results"]["test"]
  # So is a search stopped early by its stall rule (patience 1, 50 % tolerance).
  for k in ("1-0", "2-0"):
    ref = np.asarray(res[k]["10x6"]["losses"])
    assert np.all(np.isfinite(ref)) and np.all(ref > 0)
    for short in ("10x2", "10x6p1r0.5"):
      assert np.all(np.asarray(res[k][short]["losses"]) >= ref)
      assert res[k][short]["ratio"] >= 1.0
    assert 2 <= res[k]["10x6p1r0.5"]["iterations"] <= 6
    assert res[k]["10x6"]["ms"] > 0  # timed, at full precision
  with pytest.raises(AssertionError, match="refusing to overwrite"):
    _run("search_budget.py", *args)
  bad = _run("search_budget.py", *args[:-2], "--budgets=10x6,ten", f"--out={tmp_path / 'b'}",
             check=False)
  assert bad.returncode != 0 and ("INSTANCESxITERATIONS[pPATIENCE][rSTALL_RTOL], e.g. 10x100 "
                                  "(the paper's) or 10x100p10r0.01, got 'ten'" in bad.stderr)
  bad = _run("search_budget.py", *args[:4], "--kinds=4-0", f"--out={tmp_path / 'b'}",
             check=False)
  assert bad.returncode != 0 and "are not Table 4 types" in bad.stderr
