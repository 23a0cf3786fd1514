"""The cloth study: its measurements on a tiny cloth, its choice rule, its launcher."""

import copy
import dataclasses
import pathlib
import subprocess
import sys
import time

import numpy as np
import pytest

from emdjax.eval import cloth_study
from emdjax.sim import backends, cloth
from emdjax.sim.config import SimConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _result(spread, fold_cols=290, top=5, fall=0.144, corner=(-0.7, -0.7, 0.005), wall=10.0,
            lowest=0.003, corner_error=0.01, corner_fold=0.004, shortfall=0.004):
  return {"spread": {"binary": {"mean": spread}, "wall_s": wall, "tasks": 10,
                     "lowest_m": 0.004},
          "folds": {"flat": {"columns": 576, "top_layer": 1},
                    "half_fold": {"columns": fold_cols, "top_layer": top, "lowest_m": 0.004,
                                  "corner_shortfall_m": shortfall},
                    "corner_fold": {"corner_error_m": corner_fold, "corner_z_m": 0.008,
                                    "drift_m": 0.018, "lowest_m": 0.003},
                    "half_fold_settled": {"columns": fold_cols, "top_layer": top,
                                          "lowest_m": lowest, "corner_error_m": corner_error},
                    "drop": {"fall_s": fall, "corner_m": list(corner), "lowest_m": 0.004}}}


def test_choose_takes_the_most_repeatable_admissible_setting():
  results = {"ref": _result(0.02), "calm": _result(0.001), "calmer_but_hump": _result(
      0.0005, fold_cols=400), "honey": _result(0.0004, fall=0.3), "slow": _result(
          0.0003, wall=20.0), "lands_elsewhere": _result(0.0002, corner=(-0.6, -0.7, 0.005)),
      "in_the_table": _result(0.0001, lowest=-0.003),
      "creeps_back": _result(0.00005, corner_error=0.041),
      "corner_misses": _result(0.00004, corner_fold=0.0502),
      "half_fold_short": _result(0.00003, shortfall=0.09)}
  assert cloth_study.choose(results, "ref") == "calm"
  ok = cloth_study.admissible(results["calmer_but_hump"], results["ref"])
  assert ok == {"folds_flat": False, "fold_tests": True, "falls": True, "on_table": True,
                "cost": True}
  assert cloth_study.admissible(results["in_the_table"], results["ref"]) == {
      "folds_flat": True, "fold_tests": True, "falls": True, "on_table": False, "cost": True}
  # tests/test_sim.py's bounds: a corner fold 5.02 cm off, a half fold 9 cm short.
  for name in ("corner_misses", "half_fold_short"):
    assert not cloth_study.admissible(results[name], results["ref"])["fold_tests"], name
  no_corner_fold = copy.deepcopy(results["ref"])
  del no_corner_fold["folds"]["corner_fold"]
  assert not cloth_study.passes_fold_tests(no_corner_fold["folds"])
  assert cloth_study.lowest(results["in_the_table"]) == -0.003
  assert not cloth_study.admissible(results["creeps_back"], results["ref"])["folds_flat"]
  # Within one collision radius below the reference's lowest vertex is on the table.
  assert cloth_study.admissible(_result(0.0001, lowest=-0.0019), results["ref"])["on_table"]
  unmeasured = copy.deepcopy(results["ref"])
  del unmeasured["folds"]["drop"]["lowest_m"]
  with pytest.raises(ValueError, match="no lowest_m"):
    cloth_study.lowest(unmeasured)
  assert not cloth_study.admissible(results["honey"], results["ref"])["falls"]
  assert not cloth_study.admissible(results["slow"], results["ref"])["cost"]
  assert not cloth_study.admissible(results["lands_elsewhere"], results["ref"])["falls"]


def test_choose_falls_back_to_the_reference():
  results = {"ref": _result(0.02), "hump": _result(0.001, fold_cols=400)}
  assert cloth_study.choose(results, "ref") == "ref"
  with pytest.raises(ValueError, match="reference 'missing'"):
    cloth_study.choose(results, "missing")


def test_choose_does_not_modify_results():
  results = {"ref": _result(0.02), "calm": _result(0.001)}
  before = copy.deepcopy(results)
  cloth_study.choose(results, "ref")
  assert results == before


def test_finalists_are_the_reference_then_the_calmest_admissible():
  results = {"ref": _result(0.02), "calm": _result(0.004), "calmer": _result(0.002),
             "calmest_but_hump": _result(0.0005, fold_cols=400), "mild": _result(0.01)}
  assert cloth_study.finalists(results, "ref", 2) == ["ref", "calmer", "calm"]
  assert cloth_study.finalists(results, "ref", 9) == ["ref", "calmer", "calm", "mild"]
  assert cloth_study.finalists(results, "ref", 0) == ["ref"]
  with pytest.raises(ValueError, match="count must be"):
    cloth_study.finalists(results, "ref", -1)
  with pytest.raises(ValueError, match="reference 'missing'"):
    cloth_study.finalists(results, "missing", 1)


def test_launcher_refuses_a_screen_as_large_as_the_study(tmp_path):
  proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "cloth_study.py"),
                         "--tasks=10", "--screen_tasks=10", f"--out={tmp_path}"],
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode != 0
  assert "--screen_tasks (10) must be below --tasks (10)" in proc.stderr
  assert not list(tmp_path.iterdir())


def test_spread_grows_with_the_perturbation():
  # A 7 x 7 cloth: a 1 mm perturbation moves the outcome more than a 1e-12 m one.
  config = SimConfig(grid=7)
  sim = backends.make_simulator(config, "cpu")
  small = cloth_study.perturbation_spread(sim, 3, seed=1, eps=1e-12)
  large = cloth_study.perturbation_spread(sim, 3, seed=1, eps=1e-3)
  assert small["tasks"] == 3 and small["diverged"] == 0
  assert small["first_step_change"] > 0.01  # the manipulations move the cloth
  assert large["vertex_rms_m"] > small["vertex_rms_m"]
  assert large["vertex_rms_m"] > 1e-4
  assert small["world_steps"] > 0 and small["world_steps_per_s"] > 0
  assert 0.0 < small["lowest_m"] < config.radius  # resting on the table
  with pytest.raises(ValueError, match="eps"):
    cloth_study.perturbation_spread(sim, 3, eps=0.0)
  with pytest.raises(ValueError, match="num"):
    cloth_study.perturbation_spread(sim, 0)


def test_fold_checks_half_fold_halves_the_tiny_cloth():
  out = cloth_study.fold_checks(SimConfig(grid=7), extra_settle_s=0.2)
  flat = out["flat"]["columns"]
  for key in ("half_fold", "half_fold_settled"):
    assert 0.4 * flat < out[key]["columns"] < 0.7 * flat, out
    assert 0.0 <= out[key]["corner_error_m"] < SimConfig().size, out
  assert out["drop"]["fall_s"] is not None and 0.05 < out["drop"]["fall_s"] < 0.5
  # The dropped corner lands near where it was lifted (it was not moved).
  assert np.linalg.norm(np.subtract(out["drop"]["corner_m"][:2], [-0.7, -0.7])) < 0.05
  for key in ("half_fold", "half_fold_settled", "drop"):  # on the table, not in it
    assert 0.0 < out[key]["lowest_m"] < 0.05, out
  # The coarse 7 x 7 cloth is too stiff for the corner fold (the default cloth's is
  # the slow test below); its numbers are recorded.
  assert all(np.isfinite(x) for x in out["corner_fold"].values()), out["corner_fold"]


@pytest.mark.slow
def test_fold_test_bounds_agree_with_the_simulator_tests():
  # tests/test_sim.py's fold checks pass for the undamped default cloth and fail for
  # damping 0.01 (corner fold 5.02 cm off, half fold 12 cm short); the study agrees.
  ok = cloth_study.fold_checks(SimConfig(), extra_settle_s=0.0)
  assert cloth_study.passes_fold_tests(ok), ok
  damped = cloth_study.fold_checks(SimConfig(damping=0.01), extra_settle_s=0.0)
  assert not cloth_study.passes_fold_tests(damped), damped
  assert damped["corner_fold"]["corner_error_m"] > cloth_study.MAX_CORNER_FOLD_M


def test_velocity_damping_sets_the_vertex_joints():
  from emdjax.sim import cloth
  config = SimConfig(grid=5, velocity_damping=3.0)
  model = cloth.build_model(config)
  np.testing.assert_allclose(model.dof_damping, 3.0 * config.mass / 25)
  assert np.all(cloth.build_model(SimConfig(grid=5)).dof_damping == 0)
  with pytest.raises(ValueError, match="velocity_damping"):
    SimConfig(velocity_damping=-1.0)


def test_cone_sets_the_model_option_and_absent_means_pyramidal():
  import dataclasses
  import mujoco
  from emdjax.sim import cloth
  assert cloth.build_model(SimConfig(grid=5)).opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
  model = cloth.build_model(SimConfig(grid=5, cone="elliptic"))
  assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
  d = dataclasses.asdict(SimConfig(cone="elliptic"))
  del d["cone"]
  assert SimConfig.from_dict(d).cone == "pyramidal"
  with pytest.raises(ValueError, match="cone"):
    SimConfig(cone="round")


def test_a_record_without_velocity_damping_means_none():
  import dataclasses
  d = dataclasses.asdict(SimConfig(velocity_damping=2.0))
  del d["velocity_damping"]
  assert SimConfig.from_dict(d).velocity_damping == 0.0


def test_parse_setting():
  launcher = cloth_study
  assert launcher.parse_setting("default") == SimConfig()
  c = launcher.parse_setting("damping=0.02,solver_iterations=100,selfcollide=false")
  assert (c.damping, c.solver_iterations, c.selfcollide) == (0.02, 100, False)
  assert launcher.label(c) == "damping=0.02, solver_iterations=100, selfcollide=False"
  with pytest.raises(ValueError, match="field=value pairs"):
    launcher.parse_setting("dampng=0.1")
  with pytest.raises(ValueError, match="not a int"):
    launcher.parse_setting("solver_iterations=many")
  with pytest.raises(ValueError, match="damping"):
    launcher.parse_setting("damping=-1")
  # MuJoCo refuses edge constraints beside elasticity: refused here, before any work.
  with pytest.raises(ValueError, match="needs young=0"):
    launcher.parse_setting("edge_equality=true")
  c = launcher.parse_setting("edge_equality=true,young=0")
  assert cloth.build_model(c).neq == 1  # one flex edge constraint, and MuJoCo accepts it


def test_launcher_refuses_a_bad_setting_at_once(tmp_path):
  t = time.perf_counter()
  proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "cloth_study.py"),
                         "--setting=dampng=0.1", f"--out={tmp_path}"],
                        capture_output=True, text=True, cwd=ROOT)
  assert proc.returncode != 0
  assert "dampng" in proc.stderr and "Traceback" not in proc.stderr
  assert time.perf_counter() - t < 60
  assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_elasticity_damping_keeps_a_small_cloth_repeatable():
  # 12 random two-step tasks on an 11 x 11 cloth (C MuJoCo, bit-deterministic): with
  # elasticity damping 0.01 the outcome spread under a 1e-7 m start perturbation is
  # 0.0123 and nothing diverges; undamped it is 0.0301 and 3 of 36 simulations blow up
  # (experiments/results/cpu/cloth_study.md has the full-size study).
  damped = SimConfig(grid=11, damping=0.01)
  calm = cloth_study.perturbation_spread(backends.make_simulator(damped, "cpu"), 12)
  assert calm["binary"]["mean"] < 0.02 and calm["diverged"] == 0, calm
  undamped = dataclasses.replace(damped, damping=0.0)
  wild = cloth_study.perturbation_spread(backends.make_simulator(undamped, "cpu"), 12)
  assert wild["binary"]["mean"] > 0.02, wild
