"""Tests of metrics, provenance tables, paper numbers and figures."""

import csv
import os
import re

import numpy as np
import pytest

from emdjax.eval import figures, metrics, paper, tables


def test_binary_error_matches_numpy():
  r = np.random.default_rng(0)
  pred = r.uniform(-0.2, 1.2, (32, 32, 16)).astype(np.float32)
  target = (r.uniform(size=(32, 32, 16)) > 0.9).astype(np.float32)
  ref = np.mean(np.abs(np.round(np.clip(pred, 0, 1)) - target))
  np.testing.assert_allclose(float(metrics.binary_error(pred, target)), ref, rtol=1e-6)
  # For binary states the binary error equals the MSE (paper, Results-Planning).
  other = (r.uniform(size=(32, 32, 16)) > 0.8).astype(np.float32)
  np.testing.assert_allclose(float(metrics.binary_error(other, target)),
                             float(np.mean((other - target) ** 2)), rtol=1e-6)


def test_summarize():
  s = metrics.summarize([1.0, 2.0, 3.0, 10.0])
  assert s == {"mean": 4.0, "std": pytest.approx(np.std([1, 2, 3, 10])), "median": 2.5, "n": 4}
  with pytest.raises(ValueError, match="at least one"):
    metrics.summarize([])
  with pytest.raises(ValueError, match="non-finite"):
    metrics.summarize([1.0, float("nan")])


def _paper_tables() -> dict[str, list[list[str]]]:
  """Tables 3-6 as printed in the paper's text (tests/paper_tables.md): per table, its
  rows as tab-separated cells, markup and the brackets around numbers removed."""
  with open(os.path.join(os.path.dirname(__file__), "paper_tables.md")) as f:
    text = f.read()
  tables, name = {}, None
  for line in text.splitlines():
    m = re.match(r"\*\*TABLE (\d)", line)
    if m:
      name = m.group(1)
      tables[name] = []
    elif name and line.strip():
      cells = [re.sub(r"</?b>|\$|\\", "", c).strip() for c in line.split("\t")]
      tables[name].append([re.sub(r"^\((.*)\)$", r"\1", c) for c in cells])
  return tables


def _numbers(cells):
  """The numbers of a row's cells: 'x (y)' -> x, y; '1.85s (0.039)' -> 1.85, 0.039."""
  return [float(x) for c in cells for x in re.findall(r"\d+\.\d+", c)]


def test_paper_numbers_match_the_papers_text():
  tables = _paper_tables()
  # Table 3: per configuration an MSE row then a binary row of (mean, std) x 3 pathways.
  split, seen = None, 0
  for row in tables["3"]:
    if row[0] in ("TEST SET", "TRAINING SET"):
      split = {"TEST SET": "test", "TRAINING SET": "train"}[row[0]]
      continue
    if row[0].startswith("C"):
      config = row[0]
    if row[2] not in ("MSE", "binary"):
      continue
    measure = row[2].lower()
    got = [x for p in paper.PATHWAYS for x in paper.TABLE3[split][config][measure][p]]
    assert got == _numbers(row[3:]), (split, config, measure)
    seen += 1
  assert seen == 2 * 2 * 8
  # Table 4 (and Table 6 as C4-occ): mu, sigma, M rows per configuration, 6 kinds each.
  split, seen = None, 0
  stat = {"\\mu": "mean", "mu": "mean", "\\sigma": "std", "sigma": "std", "M": "median"}
  for table in ("4", "6"):
    for row in tables[table]:
      head = " ".join(row[:2])
      if "Test set" in head or "Training set" in head:
        split = "test" if "Test set" in head else "train"
      if table == "4" and row[0].startswith("C"):
        config = row[0]
      elif table == "6":
        config = "C4-occ"
      names = [c for c in row[:3] if c in stat]
      if not names:
        continue
      got = [paper.TABLE4[split][config][k][stat[names[0]]] for k in paper.KINDS]
      assert got == _numbers(row[-6:]), (table, split, config, names[0])
      seen += 1
  assert seen == 3 * 2 * 6 + 3 * 2
  # Table 5: (mean, std) per plan length.
  rows = [r for r in tables["5"] if r[0] in paper.TABLE5]
  assert [r[0] for r in rows] == list(paper.TABLE5)
  for r in rows:
    assert [x for n in (1, 2, 3) for x in paper.TABLE5[r[0]][n]] == _numbers(r[2:]), r[0]
  for split in ("test", "train"):
    assert set(paper.TABLE3[split]) == {f"C{i}" for i in range(8)}
    for row in paper.TABLE4[split].values():
      assert set(row) == set(paper.KINDS)


def test_table_written_with_provenance_and_no_overwrite(tmp_path):
  prov = tables.provenance([3], extra={"dataset": "x"}, argv=["experiments/foo.py", "--a=1"])
  paths = tables.write(tmp_path, "t", "Title", ["a", "b"], [[1, 0.5], ["x", 2.0]], prov)
  md = paths[0].read_text()
  assert md.startswith("# Title\n\nCommand: `python experiments/foo.py --a=1`")
  assert "| 1 | 0.5 |" in md and "Seeds: 3" in md and "jax" in md
  with open(paths[1]) as f:
    rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
  assert rows == [["a", "b"], ["1", "0.5"], ["x", "2.0"]]
  before = paths[0].read_text()
  with pytest.raises(FileExistsError, match="refusing to overwrite"):
    tables.write(tmp_path, "t", "Other", ["a"], [[1]], prov)
  assert paths[0].read_text() == before
  tables.write(tmp_path, "t", "Other", ["a"], [[1]], prov, overwrite=True)
  assert paths[0].read_text().startswith("# Other")
  with pytest.raises(ValueError, match="cells"):
    tables.write(tmp_path, "u", "T", ["a", "b"], [[1]], prov)
  assert not os.path.exists(tmp_path / "u.md")


def test_figures_write_pngs(tmp_path):
  r = np.random.default_rng(1)
  vox = [(r.uniform(size=(32, 32, 16)) > 0.9).astype(np.float32) for _ in range(2)]
  acts = [np.array([0.1, 0.2, -0.3, 0.4, 0.5, -0.5], np.float32)] * 2
  p1 = figures.prediction_rows(tmp_path / "pred.png", vox, vox, vox, vox, acts, [0.1, 0.2])
  p2 = figures.plan_rows(tmp_path / "plan.png", vox, vox, [np.stack(acts)] * 2,
                         [np.stack(vox)] * 2, vox, [0.01, 0.02])
  losses = np.abs(r.normal(size=(10, 100)))
  losses[:, 60:] = np.nan
  p3 = figures.search_progress(tmp_path / "search.png", losses)
  recs = [{"kind": "train", "step": s, "loss_s": 1.0 / s, "loss_c": 0.5 / s} for s in range(1, 9)]
  recs += [{"kind": "eval", "step": 4, "val_loss_s": 0.3}]
  p4 = figures.training_curves(tmp_path / "curves.png", recs)
  for p in (p1, p2, p3, p4):
    with open(p, "rb") as f:
      assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  with pytest.raises(ValueError, match="topdown"):
    figures.topdown(np.zeros((4, 4)))
  np.testing.assert_allclose(figures.topdown(vox[0]), vox[0].mean(2).T)


def test_grasp_rate_counts_actions_that_moved_the_cloth():
  import toys  # pylint: disable=g-import-not-at-top
  from emdjax.data import config as data_config  # pylint: disable=g-import-not-at-top
  from emdjax.data import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  from emdjax.eval import planning  # pylint: disable=g-import-not-at-top

  def batch_step(vertices, actions):
    # A stand-in simulator: a grasp with g1x < 0 lifts the cloth by 1 cm, any other
    # grasps nothing and returns the state as it was (what both backends do).
    out = np.array(vertices, copy=True)
    out[actions[:, 0] < 0, :, 2] += 0.01
    return out

  flat = toys.flat_cloth()
  k = 4
  tasks = tasks_lib.Tasks(start_vertices=np.stack([flat] * k),
                          goal_vertices=np.stack([flat] * k),
                          actions=np.zeros((k, 2, 6), np.float32),
                          seq_index=np.arange(k, dtype=np.int32))
  acts = np.zeros((k, 2, 6), np.float32)
  acts[:, :, 0] = [[-0.1, -0.1], [-0.1, 0.1], [0.1, 0.1], [0.1, -0.1]]
  res = planning.execute_actions(tasks, acts, batch_step, data_config.VoxelConfig())
  np.testing.assert_array_equal(res.moved, acts[:, :, 0] < 0)
  s = planning.summarize(res)
  assert s["grasp_rate"] == pytest.approx(0.5) and s["n"] == k
  assert "grasp_rate" not in planning.summarize(
      planning.do_nothing(tasks, data_config.VoxelConfig()))


def test_planning_rows_add_the_grasp_rate_where_actions_ran():
  from emdjax.eval import reports  # pylint: disable=g-import-not-at-top
  stat = {"mean": 0.1, "std": 0.01, "median": 0.09, "n": 3}
  results = {"test": {"do nothing": {"1-0": dict(stat)},
                      "C4": {"1-0": dict(stat, grasp_rate=0.25)}}}
  rows = reports.planning_rows(results)
  by = {(r[1], r[2]): r for r in rows}
  assert ("do nothing", "grasp_rate") not in by
  row = by[("C4", "grasp_rate")]
  assert row[3] == "0.2500" and row[4] == "-"  # ours, and no paper number beside it
  assert by[("C4", "mean")][4] == f"{paper.TABLE4['test']['C4']['1-0']['mean']:.4f}"


def _table4(rows: dict, seed=0, dataset="/d") -> dict:
  return {"provenance": {"seeds": [seed], "extra": {"dataset": dataset}},
          "results": {"test": {name: {kind: {"errors": errs} for kind, errs in kinds.items()}
                               for name, kinds in rows.items()}}}


def test_paired_compare_against_hand_computed_values():
  from emdjax.eval import paired
  a = _table4({"C4": {"1-0": [0.1, 0.2, 0.3], "2-0": [0.5]}})
  b = _table4({"C4 +grasp": {"1-0": [0.05, 0.2, 0.4], "2-0": [0.4]}})
  s = paired.compare(a, "C4", b, "C4 +grasp")
  assert [(r["split"], r["kind"], r["n"]) for r in s] == [("test", "1-0", 3), ("test", "2-0", 1),
                                                          ("all", "all", 4)]
  d = np.array([-0.05, 0.0, 0.1])
  assert s[0]["diff_mean"] == pytest.approx(d.mean())
  assert s[0]["diff_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
  assert (s[0]["b_better"], s[0]["ties"]) == (1, 1)
  assert s[0]["a_mean"] == pytest.approx(0.2) and s[0]["b_mean"] == pytest.approx(0.65 / 3)
  assert np.isnan(s[1]["diff_se"]) and s[1]["b_better"] == 1
  assert s[2]["diff_mean"] == pytest.approx((d.sum() - 0.1) / 4)
  # A table's own pooled "all" (compare_planners.py's) is not paired again: the pooled
  # row still counts each task once.
  a["results"]["test"]["C4"]["all"] = {"errors": [0.1, 0.2, 0.3, 0.5]}
  b["results"]["test"]["C4 +grasp"]["all"] = {"errors": [0.05, 0.2, 0.4, 0.4]}
  s2 = paired.compare(a, "C4", b, "C4 +grasp")
  assert [(r["kind"], r["n"]) for r in s2] == [("1-0", 3), ("2-0", 1), ("all", 4)]
  assert s2[-1]["diff_se"] == pytest.approx(s[2]["diff_se"])
  # Two rows of one table need no provenance check.
  both = _table4({"x": {"1-0": [0.1, 0.2]}, "y": {"1-0": [0.2, 0.2]}})
  assert paired.compare(both, "x", both, "y")[0]["diff_mean"] == pytest.approx(0.05)


def test_paired_compare_refuses_unpaired_rows():
  from emdjax.eval import paired
  a = _table4({"C4": {"1-0": [0.1, 0.2]}})
  with pytest.raises(ValueError, match="no row 'C5'.*'C4'"):
    paired.compare(a, "C5", a, "C4")
  with pytest.raises(ValueError, match="different seeds"):
    paired.compare(a, "C4", _table4({"C4": {"1-0": [0.1, 0.2]}}, seed=1), "C4")
  with pytest.raises(ValueError, match="different datasets"):
    paired.compare(a, "C4", _table4({"C4": {"1-0": [0.1, 0.2]}}, dataset="/e"), "C4")
  with pytest.raises(ValueError, match="2 vs 3 tasks"):
    paired.compare(a, "C4", _table4({"C4": {"1-0": [0.1, 0.2, 0.3]}}), "C4")
  old = {"provenance": a["provenance"],
         "results": {"test": {"C4": {"1-0": {"mean": 0.1, "n": 2}}}}}
  with pytest.raises(ValueError, match="no per-task errors"):
    paired.compare(a, "C4", old, "C4")
  with pytest.raises(ValueError, match="share no split and kind"):
    paired.compare(a, "C4", _table4({"C4": {"3-0": [0.1]}}), "C4")


def test_grasp_period_must_match_each_runs_viewport():
  import dataclasses  # pylint: disable=g-import-not-at-top
  from emdjax import configs  # pylint: disable=g-import-not-at-top
  from emdjax.eval import reports  # pylint: disable=g-import-not-at-top
  from emdjax.sim import backends  # pylint: disable=g-import-not-at-top
  exp = configs.experiment("C4")  # half extent 1 m: period 2 m
  step = backends.make_batch_step_fn(None, grasp_period=2.0)  # the simulator is not called
  reports.check_grasp_period(step, exp, "C4")
  narrow = dataclasses.replace(exp, voxel=dataclasses.replace(exp.voxel, half_extent=0.5))
  with pytest.raises(ValueError, match=r"run C4 .* half extent 0.5 m \(period 1.0 m\).*period 2.0 m"):
    reports.check_grasp_period(step, narrow, "C4")
  # Not unwrapping, or a plain callable: nothing to check.
  reports.check_grasp_period(backends.make_batch_step_fn(None, grasp_period=None), narrow, "C4")
  reports.check_grasp_period(lambda v, a: v, narrow, "C4")


def test_planning_costs_carry_the_grasp_radius_and_name_it():
  from emdjax import configs  # pylint: disable=g-import-not-at-top
  from emdjax.eval import reports  # pylint: disable=g-import-not-at-top
  vc = configs.VoxelConfig()  # 32 voxels over 2 m: half a voxel is 0.03125 m
  assert reports.planning_costs("latent", vc, 0.0, 0.02) is None
  by_name = {t.name: t for t in reports.planning_costs("latent", vc, 5.0)}
  assert float(by_name["grasp_on_cloth"].data[2]) == pytest.approx(0.03125)
  by_name = {t.name: t for t in reports.planning_costs("latent", vc, 5.0, 0.02)}
  assert float(by_name["grasp_on_cloth"].data[2]) == pytest.approx(0.02)
  assert float(by_name["grasp_on_cloth"].weight) == 5.0
  assert reports.row_suffix("voxel", 5.0, grasp_radius=0.02) == "* +grasp r=2cm"
  assert reports.row_suffix("latent", 5.0) == " +grasp"
  assert reports.row_suffix("latent", 0.0, grasp_radius=0.02) == ""
  for bad in (-0.01, float("inf")):
    with pytest.raises(ValueError, match="grasp_radius must be a finite number"):
      reports.planning_costs("latent", vc, 5.0, bad)
