"""Tests of the configuration dataclasses and the paper's named configurations."""

import dataclasses

import pytest

from emdjax import configs


def test_defaults_are_the_papers():
  e = configs.experiment("C4")
  assert e.model.features == (32, 32, 64, 128, 256, 512)
  assert e.model.m_layers == 10 and e.model.resolution == 16
  assert e.train.learning_rate == 5e-5 and e.train.num_steps == 1_250_000
  assert e.train.eval_every == 10_000 and e.train.patience == 5
  assert (e.plan.num_instances, e.plan.max_iterations, e.plan.patience) == (10, 100, 25)
  assert (e.plan.eta_plus, e.plan.eta_minus, e.plan.step_init) == (1.5, 0.33, 0.1)
  assert (e.plan.step_min, e.plan.step_max) == (1e-10, 0.1)
  g = configs.GenerateConfig()
  assert (g.num_train, g.num_test, g.num_val, g.length) == (2000, 600, 300, 3)
  a = configs.AugmentConfig()
  assert a.batch_size == 16 and a.failures_per_batch == 2
  s = configs.SimConfig()
  assert (s.size, s.rest_height, s.lift_height, s.speed, s.settle_frames) == (
      1.4, 0.03, 0.15, 0.02, 16)


def test_ablation_differences():
  e = configs.EXPERIMENTS
  assert not e["C0"].model.action_every_layer
  assert not e["C1"].model.residual
  assert e["C2"].model.m_layers == 5
  assert not e["C3"].model.discretize
  assert e["C5"].train.losses == "s" and e["C5"].plan.mode == "voxel"
  assert e["C6"].train.losses == "s+r"
  assert e["C7"].train.optimizer == "sgd" and e["C7"].train.learning_rate == 5e-3
  assert e["C4-occ"].voxel.occlusion
  assert set(e) == {"C0", "C1", "C2", "C3", "C4", "C5", "C6", "C7", "C4-occ", "C4-small"}


def test_configs_hashable_and_frozen():
  e = configs.experiment("C4")
  assert hash(e) == hash(configs.experiment("C4"))
  with pytest.raises(dataclasses.FrozenInstanceError):
    e.model.m_layers = 3  # type: ignore[misc]


def test_unknown_configuration_names_known_ones():
  with pytest.raises(ValueError, match="unknown configuration 'C9'.*C4"):
    configs.experiment("C9")


@pytest.mark.parametrize("cls, field, value", [
    (configs.SimConfig, "grid", 2),
    (configs.SimConfig, "timestep", -0.1),
    (configs.SimConfig, "speed", float("nan")),
    (configs.GenerateConfig, "two_hand_prob", 1.5),
    (configs.GenerateConfig, "grasp_mode", "edges"),
    (configs.ModelConfig, "m_layers", 1),
    (configs.TrainConfig, "losses", "c"),
    (configs.TrainConfig, "learning_rate", 0.0),
    (configs.PlanConfig, "mode", "pixel"),
    (configs.PlanConfig, "num_instances", 0),
    (configs.AugmentConfig, "failures_per_batch", -1),
    (configs.VoxelConfig, "height", 0.0),
])
def test_bad_value_names_field(cls, field, value):
  with pytest.raises(ValueError, match=f"{cls.__name__}.{field}"):
    cls(**{field: value})


def test_cross_field_checks():
  with pytest.raises(ValueError, match="timestep"):
    configs.SimConfig(timestep=0.1, frame_dt=0.04)
  with pytest.raises(ValueError, match="edge_equality=True needs young=0"):
    configs.SimConfig(edge_equality=True)
  with pytest.raises(ValueError, match="young must be > 0"):
    configs.SimConfig(young=0.0)
  with pytest.raises(ValueError, match="failures_per_batch"):
    configs.AugmentConfig(batch_size=4, failures_per_batch=5)
  with pytest.raises(ValueError, match="step_init"):
    configs.PlanConfig(step_init=0.5)
  with pytest.raises(ValueError, match="step_probs"):
    configs.AugmentConfig(step_probs=(0.5, 0.6))
