"""Tests of emdjax.sim.generate: determinism, resume, refusals, grasp modes."""

import dataclasses
import json
import os

import numpy as np
import pytest

from emdjax.data import dataset
from emdjax.sim import backends
from emdjax.sim import cloth
from emdjax.sim import generate
from emdjax.sim.config import GenerateConfig, SimConfig

SIM = SimConfig(grid=7, settle_frames=4, rest_speed=10.0)
GEN = GenerateConfig(num_train=4, num_test=2, num_val=1, chunk_size=2, max_displacement=0.3,
                     seed=3)


def _files(path):
  return {n: np.load(os.path.join(path, f"{n}.npy")) for n in ("vertices", "actions", "hands")}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
  path = str(tmp_path_factory.mktemp("ref") / "ds")
  summary = generate.generate(path, SIM, GEN, batch_size=3, progress=False)
  return path, summary


def test_summary_and_contents(reference):
  path, summary = reference
  assert summary["sequences"] == 7 and summary["generated"] == 7
  assert summary["rejected"] == 0 and summary["world_steps_per_s"] > 0
  meta = dataset.load_meta(path)
  assert meta["complete"] is True and meta["seed"] == 3 and meta["grid"] == 7
  assert meta["sim_config"]["grid"] == 7 and meta["generate_config"]["num_train"] == 4
  assert meta["versions"]["mujoco"]
  f = _files(path)
  assert f["vertices"].shape == (7, 4, 49, 3) and f["vertices"].dtype == np.float32
  assert f["actions"].shape == (7, 3, 6) and f["hands"].shape == (7, 3)
  np.testing.assert_allclose(f["vertices"][:, 0], np.broadcast_to(
      cloth.flat_vertices(SIM), (7, 49, 3)), atol=1e-6)
  one = f["hands"] == 1
  np.testing.assert_array_equal(f["actions"][one][:, 0:2], f["actions"][one][:, 2:4])
  assert np.all(np.abs(f["actions"][..., 4:]) <= GEN.max_displacement)
  # Grasp points lie on vertices of the state they act on (network frame).
  for n in range(7):
    for i in range(3):
      d = np.linalg.norm(f["vertices"][n, i, :, :2] - f["actions"][n, i, 0:2], axis=1)
      assert d.min() < 1e-5


def test_same_seed_same_dataset_and_batching_does_not_matter(reference, tmp_path):
  path, _ = reference
  other = str(tmp_path / "again")
  generate.generate(other, SIM, GEN, batch_size=5, pool_chunks=1, progress=False)
  a, b = _files(path), _files(other)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  third = str(tmp_path / "seed")
  generate.generate(third, SIM, dataclasses.replace(GEN, seed=4), batch_size=3, progress=False)
  assert not np.array_equal(a["actions"], _files(third)["actions"])


def test_split_over_simulators_gives_the_same_dataset(reference, tmp_path):
  # Every call's worlds split over 2 C MuJoCo simulators (the multi-GPU code path).
  other = str(tmp_path / "split")
  generate.generate(other, SIM, GEN, batch_size=3, progress=False, devices=2)
  for name, arr in _files(reference[0]).items():
    np.testing.assert_array_equal(_files(other)[name], arr, err_msg=name)


def test_resume_after_kill_is_identical(reference, tmp_path):
  path, _ = reference
  out = str(tmp_path / "killed")
  with pytest.raises(generate.StopGeneration):
    generate.generate(out, SIM, GEN, batch_size=3, pool_chunks=1, progress=False,
                      stop_after_chunks=2)
  with pytest.raises(dataset.IncompleteDatasetError, match="incomplete"):
    dataset.load(out, "train")
  summary = generate.generate(out, SIM, GEN, batch_size=3, progress=False)
  assert summary["generated"] == 3  # 2 chunks of 2 were already on disk
  a, b = _files(path), _files(out)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  again = generate.generate(out, SIM, GEN, batch_size=3, progress=False)
  assert again["generated"] == 0


def test_different_dataset_at_path_is_refused_and_untouched(reference):
  path, _ = reference
  before = {n: os.path.getmtime(os.path.join(path, n)) for n in os.listdir(path)}
  meta = open(os.path.join(path, "meta.json")).read()
  with pytest.raises(ValueError, match="different dataset.*num_train"):
    generate.generate(path, SIM, dataclasses.replace(GEN, num_train=5), progress=False)
  with pytest.raises(ValueError, match="different dataset.*grid"):
    generate.generate(path, dataclasses.replace(SIM, grid=8), GEN, progress=False)
  assert open(os.path.join(path, "meta.json")).read() == meta
  assert before == {n: os.path.getmtime(os.path.join(path, n)) for n in os.listdir(path)}


def test_non_dataset_directory_is_refused(tmp_path):
  (tmp_path / "x.txt").write_text("mine")
  with pytest.raises(ValueError, match="non-empty directory"):
    generate.generate(str(tmp_path), SIM, GEN, progress=False)
  assert (tmp_path / "x.txt").read_text() == "mine"


def test_bad_arguments(tmp_path):
  with pytest.raises(ValueError, match="backend"):
    generate.generate(str(tmp_path / "a"), SIM, GEN, backend="tpu", progress=False)
  with pytest.raises(ValueError, match="batch_size"):
    generate.generate(str(tmp_path / "b"), SIM, GEN, batch_size=0, progress=False)
  with pytest.raises(ValueError, match="GenerateConfig.grasp_mode"):
    GenerateConfig(grasp_mode="edge")


def test_diverging_config_is_rejected_and_counted(tmp_path):
  # Nothing is ever at rest: every draw is rejected until max_attempts.
  sim = dataclasses.replace(SIM, rest_speed=1e-9)
  gen = dataclasses.replace(GEN, num_train=1, num_test=0, num_val=0, max_attempts=2)
  with pytest.raises(RuntimeError, match=r"diverged 2 times.*by reason: \{.not_at_rest.: [1-9]"):
    generate.generate(str(tmp_path / "d"), sim, gen, progress=False)


def test_outline_mode_picks_outline_vertices(tmp_path):
  flat = cloth.flat_vertices(SimConfig(grid=21))
  mask = generate.outline_mask(flat, 21, 0.05)
  border = np.zeros((21, 21), bool)
  border[[0, -1], :] = border[:, [0, -1]] = True
  np.testing.assert_array_equal(mask, border.ravel())  # spacing 7 cm > width 5 cm
  gen = dataclasses.replace(GEN, grasp_mode="outline", num_train=2, num_test=0, num_val=0)
  path = str(tmp_path / "o")
  generate.generate(path, SIM, gen, progress=False)
  acts = np.load(os.path.join(path, "actions.npy"))
  g = acts[:, 0, 0:2]  # first grasps act on the flat square: on its border
  assert np.all(np.isclose(np.abs(g), 0.7).any(axis=1))


def test_launcher_end_to_end(tmp_path):
  import subprocess, sys  # pylint: disable=g-import-not-at-top,multiple-imports
  out = str(tmp_path / "launch")
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  res = subprocess.run(
      [sys.executable, os.path.join(root, "experiments", "generate_data.py"), f"--out={out}",
       "--grid=7", "--settle_frames=4", "--rest_speed=10", "--num_train=2", "--num_test=1",
       "--num_val=1", "--chunk_size=2", "--max_displacement=0.3", "--batch_size=2"],
      capture_output=True, text=True, timeout=300, cwd=root)
  assert res.returncode == 0, res.stderr[-3000:]
  assert "world-steps/s" in res.stdout
  assert dataset.load(out, "validation").vertices.shape == (1, 4, 49, 3)
  assert json.load(open(os.path.join(out, "meta.json")))["complete"] is True


def test_mjx_buffer_peaks_are_kept_across_batches():
  class _Sim:
    peak_usage = {}

  sim = _Sim()
  generate._record_peaks(sim)  # a backend without a report: nothing kept
  assert not hasattr(sim, "max_peak_usage")
  for usage in ({"nacon": 5, "naconmax": 10}, {"nacon": 3, "naconmax": 20}):
    sim.peak_usage = usage
    generate._record_peaks(sim)
  assert sim.max_peak_usage == {"nacon": 5, "naconmax": 20}


def test_divergence_reasons_name_each_cause():
  cfg = SimConfig(grid=7)
  v = np.zeros((5, 49, 3))
  v[1, 3, 0] = np.nan
  v[2, 0, 2] = 50.0  # beyond max_abs_coord
  speeds = np.array([0.1, 0.1, 0.1, 2.0, 0.1])
  why = backends.divergence_reasons(cfg, v, speeds, failed=np.array([0, 0, 0, 0, 1], bool),
                                    overflow=np.zeros(5, bool))
  assert set(why) == set(backends.DIVERGENCE_REASONS)
  got = {k: np.nonzero(f)[0].tolist() for k, f in why.items()}
  assert got == {"non_finite": [1], "outside": [2], "not_at_rest": [3], "sim_error": [4],
                 "overflow": []}


def _edit_results(monkeypatch, edit):
  """Every simulator the generator makes passes its results through
  ``edit(sim_config, vertices, result) -> result``."""
  real = generate.sharded.make_simulator

  class Edited:
    def __init__(self, sim):
      self.sim, self.config, self.backend = sim, sim.config, sim.backend

    def simulate(self, vertices, actions):
      return edit(self.config, vertices, self.sim.simulate(vertices, actions))

  monkeypatch.setattr(generate.sharded, "make_simulator",
                      lambda *a, **k: Edited(real(*a, **k)))


def _flag_once(monkeypatch, call, world):
  """Makes ``world`` of the ``call``-th simulator call look still moving (redrawn)."""
  calls = []

  def edit(config, vertices, res):
    calls.append(len(vertices))
    if len(calls) == call:
      speed, div = res.max_speed.copy(), res.diverged.copy()
      speed[world], div[world] = 10 * config.rest_speed, True
      res = res._replace(max_speed=speed, diverged=div)
    return res

  _edit_results(monkeypatch, edit)


def test_rejections_are_counted_by_reason_and_step(tmp_path, monkeypatch):
  """A world made to look still moving after manipulation 2 is redrawn; meta.json says
  why and where."""
  _flag_once(monkeypatch, call=2, world=0)  # the first pool's second manipulation
  gen = dataclasses.replace(GEN, num_train=2, num_test=0, num_val=0)
  summary = generate.generate(str(tmp_path / "r"), SIM, gen, progress=False)
  assert summary["rejected"] == 1
  assert summary["rejected_at_step"] == [0, 1, 0]
  assert summary["rejected_reasons"]["not_at_rest"] == 1
  assert sum(summary["rejected_reasons"].values()) == 1
  meta = dataset.load_meta(str(tmp_path / "r"))
  assert meta["generation"]["rejected_at_step"] == [0, 1, 0] and meta["rejected"] == 1


def test_clean_run_reports_no_rejection_reasons(reference):
  meta = dataset.load_meta(reference[0])
  assert meta["generation"]["rejected_at_step"] == [0] * GEN.length
  assert set(meta["generation"]["rejected_reasons"]) == set(backends.DIVERGENCE_REASONS)
  assert not any(meta["generation"]["rejected_reasons"].values())


@pytest.mark.slow
def test_mjx_streamed_generation_equals_rounds(tmp_path, monkeypatch):
  # The GPU path on Warp's CPU device: 5 sequences of a 5 x 5 cloth through 3 slots.
  # Streamed (a sequence's next manipulation starts as soon as its last one is done)
  # and in rounds (every ready manipulation in one ``simulate`` call, the path of
  # simulators without ``stream``) write the same dataset; the streamed run records
  # its slot use.
  pytest.importorskip("warp")
  sim = SimConfig(grid=5, settle_frames=2, rest_speed=10.0)
  gen = GenerateConfig(num_train=2, num_test=2, num_val=1, chunk_size=2,
                       max_displacement=0.1)
  streamed = []
  real = backends.MjxSimulator.stream

  def spy(self, pull, push):
    streamed.append(self.batch_size)
    return real(self, pull, push)

  monkeypatch.setattr(backends.MjxSimulator, "stream", spy)
  path = str(tmp_path / "stream")
  summary = generate.generate(path, sim, gen, backend="mjx", batch_size=3, progress=False)
  assert streamed == [3] and summary["sequences"] == 5
  meta = json.load(open(os.path.join(path, "meta.json")))
  assert meta["complete"] is True
  g = meta["generation"]
  # A flat 5 x 5 cloth dragged 10 cm makes no EPA trouble; the count is recorded.
  assert g["mjx_epa_horizon_worlds"] == 0
  assert g["mjx_slot_steps"] >= g["world_steps"] > 0
  assert 0 < g["mjx_busy_fraction"] <= 1
  train = dataset.load(path, "train")
  assert train.vertices.shape == (2, 4, 25, 3) and np.isfinite(train.vertices).all()

  monkeypatch.delattr(backends.MjxSimulator, "stream")
  rounds = str(tmp_path / "rounds")
  generate.generate(rounds, sim, gen, backend="mjx", batch_size=3, progress=False)
  a, b = _files(path), _files(rounds)
  np.testing.assert_array_equal(a["actions"], b["actions"])
  np.testing.assert_allclose(a["vertices"], b["vertices"], atol=1e-5)


@pytest.mark.parametrize("redraw", ["manipulation", "sequence"])
def test_redraw_keeps_or_drops_the_states_before_the_failure(tmp_path, monkeypatch, redraw):
  # Sequence 0's second manipulation is flagged: "manipulation" keeps its first state
  # and action (those of a clean run) and redraws the second; "sequence" starts over.
  gen = dataclasses.replace(GEN, num_train=2, num_test=0, num_val=0, redraw=redraw)
  clean = str(tmp_path / "clean")
  generate.generate(clean, SIM, dataclasses.replace(gen, redraw="sequence"), progress=False)
  _flag_once(monkeypatch, call=2, world=0)
  path = str(tmp_path / redraw)
  summary = generate.generate(path, SIM, gen, progress=False)
  assert summary["rejected"] == 1 and summary["rejected_at_step"] == [0, 1, 0]
  a, b = _files(clean), _files(path)
  np.testing.assert_array_equal(a["vertices"][1], b["vertices"][1])  # untouched sequence
  np.testing.assert_array_equal(a["actions"][1], b["actions"][1])
  same_first = np.array_equal(a["actions"][0, 0], b["actions"][0, 0])
  assert same_first == (redraw == "manipulation")
  assert not np.array_equal(a["actions"][0, 1], b["actions"][0, 1])
  if redraw == "manipulation":
    np.testing.assert_array_equal(a["vertices"][0, :2], b["vertices"][0, :2])


@pytest.mark.parametrize("redraw,flat_starts", [("manipulation", 3), ("sequence", 6)])
def test_redraw_falls_back_to_a_new_sequence_after_step_redraws(tmp_path, monkeypatch,
                                                                 redraw, flat_starts):
  # Every second manipulation fails. "manipulation" with step_redraws 2 redraws it
  # once from the same state, then starts a new sequence (from flat); "sequence"
  # starts over after every failure. Six failures reach max_attempts.
  flat = cloth.flat_vertices(SIM)
  starts = []

  def fail_after_flat(_, vertices, res):
    is_flat = np.all(np.abs(vertices - flat) < 1e-9, axis=(1, 2))
    starts.append(int(is_flat.sum()))
    return res._replace(diverged=~is_flat)

  _edit_results(monkeypatch, fail_after_flat)
  gen = dataclasses.replace(GEN, num_train=1, num_test=0, num_val=0, max_attempts=6,
                            step_redraws=2, redraw=redraw)
  with pytest.raises(RuntimeError, match=r"diverged 6 times"):
    generate.generate(str(tmp_path / "f"), SIM, gen, progress=False)
  assert sum(starts) == flat_starts


def test_redraw_config_is_validated():
  with pytest.raises(ValueError, match="GenerateConfig.redraw"):
    GenerateConfig(redraw="never")
  with pytest.raises(ValueError, match="GenerateConfig.step_redraws"):
    GenerateConfig(step_redraws=0)
