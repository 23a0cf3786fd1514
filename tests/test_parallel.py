"""Tests of the multi-device paths: emdjax.parallel, plan.sharded, train.multi, sim.sharded.

Sharded runs need several devices. On the CPU, XLA makes fake ones
(``--xla_force_host_platform_device_count``), but only if the flag is set before JAX
starts, and the rest of the suite starts JAX in this process; so those checks run in
a fresh Python subprocess with 4 fake CPU devices and assert there (a failed
assertion fails the test with its message). The C MuJoCo split needs no JAX devices
and runs here.
"""

import dataclasses
import os
import subprocess
import sys
import textwrap
import types
from typing import NamedTuple

import jax
import numpy as np
import pytest
import toys

from emdjax import configs, parallel, perf
from emdjax.plan import planner
from emdjax.plan import sharded as plan_sharded
from emdjax.plan.config import PlanConfig
from emdjax.sim import backends, cloth, generate
from emdjax.sim import sharded as sim_sharded
from emdjax.sim.config import SimConfig
from emdjax.train import multi

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run_with_fake_devices(code: str, count: int = 4, timeout: float = 1800.0) -> str:
  """Runs ``code`` in a fresh interpreter that sees ``count`` CPU devices (``timeout``
  only guards against a hang: on a shared 2-core machine a check can take minutes)."""
  env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={count}",
         "JAX_PLATFORMS": "cpu",
         "PYTHONPATH": os.pathsep.join([ROOT, os.path.join(ROOT, "tests")])}
  proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=timeout)
  assert proc.returncode == 0, (f"subprocess failed:\n{proc.stdout[-3000:]}\n"
                                f"{proc.stderr[-6000:]}")
  return proc.stdout


# ----------------------------------------------------------------------- parallel


class FakeDevice(NamedTuple):
  platform: str
  id: int


POOL = [FakeDevice("gpu", i) for i in range(4)]


@pytest.mark.parametrize("spec, ids", [
    ("all", [0, 1, 2, 3]), (None, [0, 1, 2, 3]), (" ALL ", [0, 1, 2, 3]), (2, [0, 1]),
    ("3", [0, 1, 2]), ("0,2", [0, 2]), ("3, 1", [3, 1]), ("1,", [1]), ([2, 0], [2, 0])])
def test_select_devices(spec, ids):
  assert [d.id for d in parallel.select_devices(spec, POOL)] == ids


@pytest.mark.parametrize("spec, match", [
    (0, "count must be >= 1"), ("5", "exceeds the 4 device"), ("gpu", "'all', a count"),
    ("0,4", r"indices \[4\] are out of range"), ("1,1", "must not repeat"),
    ("0,x", "non-negative integers"), (True, "'all', a count"), ([], "at least one"),
    ([0.5], "must be integers")])
def test_select_devices_refuses(spec, match):
  with pytest.raises(ValueError, match=match):
    parallel.select_devices(spec, POOL)


def test_pad_and_unpad_repeat_the_last_item_of_every_leaf():
  keys = jax.random.split(jax.random.key(0), 3)
  tree = {"x": np.arange(6.0).reshape(3, 2), "keys": keys}
  padded, n = parallel.pad_to_multiple(tree, 4)
  assert n == 3 and padded["x"].shape == (4, 2) and padded["keys"].shape == (4,)
  np.testing.assert_array_equal(padded["x"][3], tree["x"][2])
  np.testing.assert_array_equal(jax.random.key_data(padded["keys"][3]),
                                jax.random.key_data(keys[2]))
  back = parallel.unpad(padded, n)
  np.testing.assert_array_equal(back["x"], tree["x"])
  same, _ = parallel.pad_to_multiple(tree, 3)
  assert same is tree
  assert parallel.padded_size(5, 4) == 8 and parallel.padded_size(8, 4) == 8
  with pytest.raises(ValueError, match="share one leading length"):
    parallel.pad_to_multiple({"a": np.zeros(3), "b": np.zeros(2)}, 2)
  with pytest.raises(ValueError, match="multiple must be an integer >= 1"):
    parallel.padded_size(3, 0)


def test_mesh_and_shard_leading_on_one_device():
  mesh = parallel.make_mesh(jax.devices()[:1])
  assert mesh.axis_names == (parallel.AXIS,) and mesh.size == 1
  x = parallel.shard_leading(np.arange(3.0), mesh)
  assert x.sharding == parallel.batch_sharding(mesh)
  with pytest.raises(ValueError, match="must not repeat a device"):
    parallel.make_mesh(jax.devices()[:1] * 2)
  with pytest.raises(ValueError, match="at least one device"):
    parallel.make_mesh([])


# ------------------------------------------------------------------------ planning

_L = 8
_VOX = (4, 4, 2)


def _manipulate(params, latent, action):
  # The last latent entry gates the action: a task whose gate is 0 cannot improve
  # and stops early (after patience + 1 iterations), the others run on.
  x, gate = latent[:-1], latent[-1:]
  return jax.numpy.concatenate([params["R"] @ x + gate * jax.numpy.tanh(params["A"] @ action),
                                gate])


TOY = toys.latent_in_voxels(_L, _VOX, _manipulate)


def _toy_tasks(b):
  """Params, starts, goals [b, 4, 4, 2] and keys [b]; tasks 1, 2, 4 (mod 6) are gated off."""
  rng = np.random.default_rng(0)
  q = np.linalg.qr(rng.normal(size=(_L - 1, _L - 1)))[0]
  params = {"R": (0.9 * q).astype(np.float32),
            "A": (0.3 * rng.normal(size=(_L - 1, 6))).astype(np.float32)}
  starts = rng.uniform(-0.5, 0.5, (b,) + _VOX).astype(np.float32)
  goals = rng.uniform(-0.5, 0.5, (b,) + _VOX).astype(np.float32)
  gates = np.resize([1.0, 0.0, 0.0, 1.0, 0.0, 1.0], b)
  starts.reshape(b, -1)[:, _L - 1] = gates
  goals.reshape(b, -1)[:, _L - 1] = gates
  return params, starts, goals, jax.random.split(jax.random.key(1), b)


def test_sharded_plan_on_one_device_is_plan_batch():
  params, starts, goals, keys = _toy_tasks(3)
  cfg = PlanConfig(num_instances=3, max_iterations=12, patience=4)
  a = planner.plan_batch(TOY, params, starts, goals, 2, keys, cfg)
  b = plan_sharded.plan_batch(TOY, params, starts, goals, 2, keys, cfg,
                              devices=jax.devices()[:1])
  jax.tree.map(np.testing.assert_array_equal, a, b)
  with pytest.raises(ValueError, match="starts has shape|must be voxels"):
    plan_sharded.plan_batch(TOY, params, starts[0], goals[0], 2, keys, cfg,
                            devices=jax.devices()[:1])


_PLAN_CHECK = r"""
import dataclasses, json
import jax, numpy as np
from jax import monitoring
from tests.test_parallel import TOY, _toy_tasks
from emdjax import parallel
from emdjax.plan import planner, sharded
from emdjax.plan.config import PlanConfig

assert jax.device_count() == 4, jax.devices()
params, starts, goals, keys = _toy_tasks(6)
cfg = PlanConfig(num_instances=3, max_iterations=40, patience=6)
full = planner.plan_batch(TOY, params, starts, goals, 2, keys, cfg)
# 6 tasks over 4 devices: padded to 8, two per device, padding dropped.
out = sharded.plan_batch(TOY, params, starts, goals, 2, keys, cfg)
assert out.plan.shape == (6, 2, 6), out.plan.shape
assert len(out.plan.sharding.device_set) == 4, out.plan.sharding
# Tasks stop at different iterations (gated-off ones early), on every device.
np.testing.assert_array_equal(np.asarray(full.iterations) < cfg.max_iterations,
                              [False, True, True, False, True, False])
for name in full._fields:
  a, b = np.asarray(getattr(full, name)), np.asarray(getattr(out, name))
  # Against one device running all 6: float32 rounding only (XLA vectorises the
  # loss means differently for another batch size).
  np.testing.assert_allclose(b, a, rtol=2e-5, atol=1e-7, err_msg=name)
np.testing.assert_array_equal(out.iterations, full.iterations)
np.testing.assert_array_equal(out.plan, full.plan)
# Task by task it is exactly the one-device program of the per-device batch size.
for lo in range(0, 6, 2):
  local = planner.plan_batch(TOY, params, starts[lo:lo + 2], goals[lo:lo + 2], 2,
                             keys[lo:lo + 2], cfg)
  for name in full._fields:
    np.testing.assert_array_equal(np.asarray(getattr(out, name))[lo:lo + 2],
                                  np.asarray(getattr(local, name)), err_msg=name)
# Two named devices, raw uint32 keys: 3 tasks per device.
raw = jax.random.key_data(keys)
two = sharded.plan_batch(TOY, params, starts, goals, 2, raw, cfg,
                         devices=parallel.select_devices("1,3"))
assert {d.id for d in two.plan.sharding.device_set} == {1, 3}
np.testing.assert_allclose(two.losses, full.losses, rtol=2e-5, atol=1e-7)
# A swept number (eta_plus) is traced: no new compilation.
compiles = []
monitoring.register_event_duration_secs_listener(
    lambda event, secs, **kw: compiles.append(event) if "backend_compile" in event else None)
again = sharded.plan_batch(TOY, params, starts, goals, 2, keys,
                           dataclasses.replace(cfg, eta_plus=1.3))
jax.block_until_ready(again)
assert not compiles, compiles
assert not np.array_equal(np.asarray(again.losses), np.asarray(out.losses), equal_nan=True)
print("plan ok")
"""


@pytest.mark.slow
def test_plan_batch_sharded_over_four_devices_equals_one_device():
  assert "plan ok" in _run_with_fake_devices(_PLAN_CHECK)


# ------------------------------------------------------------------------ training

_TRAIN_CHECK = r"""
import dataclasses, json, os, tempfile
from typing import NamedTuple
import jax, jax.numpy as jnp, numpy as np
from absl import logging
from emdjax import configs, parallel
from emdjax.model.config import ModelConfig
from emdjax.train import checkpoint, multi, trainer

logging.set_verbosity(logging.ERROR)
TINY = ModelConfig(features=(2, 2, 4, 4, 4, 8), voxel_shape=(8, 8, 4), m_layers=2)
SHEET = jnp.zeros((8, 8, 4)).at[:3, :3, 0].set(1.0)

class Batch(NamedTuple):
  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array

def sample(sheet, key, batch=8):
  # A 3x3 sheet at a random place, moved by one voxel (as tests/test_trainer.py).
  k_pos, k_move = jax.random.split(key)
  # Places drawn in a while loop from a constant start, as the paper's sampler draws
  # off-cloth points (shard_map's replication check refuses such loops).
  redraw = lambda c: (jax.random.split(c[0])[0],
                      jax.random.randint(jax.random.split(c[0])[1], (batch, 2), 0, 8))
  _, pos = jax.lax.while_loop(lambda c: jnp.all(c[1] == 0), redraw,
                              (k_pos, jnp.zeros((batch, 2), jnp.int32)))
  move = jax.random.randint(k_move, (batch, 2), -1, 2)
  roll = lambda s, d: jnp.roll(s, (d[0], d[1]), axis=(0, 1))
  before = jax.vmap(roll, in_axes=(None, 0))(sheet, pos)
  after = jax.vmap(roll)(before, move)
  action = jnp.concatenate([pos / 8.0, pos / 8.0, move.astype(jnp.float32)], axis=1)
  return Batch(before, action, after)

VAL = sample(SHEET, jax.random.key(123), 24)
e = configs.experiment("C4")
# lr 0.3 and patience 1: the learning rate halves within the run (plateau logic).
base = dict(num_steps=10, eval_every=5, log_every=5, checkpoint_every=5, learning_rate=0.3,
            patience=1)
e = dataclasses.replace(e, model=TINY, train=dataclasses.replace(e.train, **base))
seeds = [0, 1, 2]
root = tempfile.mkdtemp()
# References: seed 0 shares device 0 with seed 1, seed 2 has device 1 with a padded copy.
checked = [0, 2]
for s in checked:
  trainer.train(dataclasses.replace(e, train=dataclasses.replace(e.train, seed=s)),
                sample, SHEET, VAL, f"{root}/single{s}", progress=False)
# 3 seeds on 2 devices (2 per device, one padded copy), killed at step 5 and resumed.
devices = parallel.select_devices("0,1")
dirs = [f"{root}/multi{s}" for s in seeds]
half = dataclasses.replace(e, train=dataclasses.replace(e.train, num_steps=5))
multi.train_seeds(half, seeds, sample, SHEET, VAL, dirs, devices=devices, progress=False)
assert all(checkpoint.steps(d, "last") == [5] for d in dirs)
out = multi.train_seeds(e, seeds, sample, SHEET, VAL, dirs, devices=devices, progress=False)
assert [o["step"] for o in out] == [10, 10, 10], out

strip = lambda p: [{k: v for k, v in json.loads(l).items() if k != "steps_per_s"}
                   for l in open(p)]
halved = []
for s in checked:
  d = dirs[s]
  for kind in ("best", "last"):
    pa, ma = checkpoint.load_params(f"{root}/single{s}", kind)
    pb, mb = checkpoint.load_params(d, kind)
    # Bit for bit (measured on this CPU): the same step program, vmapped.
    jax.tree.map(np.testing.assert_array_equal, pa, pb)
    # Stored from the first device, as a one-device run stores it, so
    # trainer.train can resume it.
    assert {dev.id for x in jax.tree.leaves(pb) for dev in x.devices()} == {0}
    for key in ("step", "seed", "learning_rate", "plateau", "best_val_loss_s", "best_step"):
      assert ma[key] == mb[key], (s, kind, key, ma[key], mb[key])
    # The same configuration but for num_steps (the killed call's best of step 5).
    drop = lambda c: {**c, "train": {**c["train"], "num_steps": None}}
    assert drop(ma["config"]) == drop(mb["config"]), (s, kind)
  halved.append(mb["learning_rate"] == np.float32(0.15))
  a, b = strip(f"{root}/single{s}/metrics.jsonl"), strip(f"{d}/metrics.jsonl")
  assert [r.keys() for r in a] == [r.keys() for r in b]
  for ra, rb in zip(a, b):
    for key in ra:
      # A batch-mean loss may differ in the last float32 bit under vmap.
      np.testing.assert_allclose(rb[key], ra[key], rtol=1e-6, err_msg=f"{s} {key}")
  assert os.path.getsize(f"{d}/curves.png") > 1000
# lr 0.3, patience 1: some run's validation at step 10 is worse, and its rate halved.
assert any(halved), halved
print("halved", halved)
print("train ok")
"""


@pytest.mark.slow
def test_seeds_trained_side_by_side_equal_separate_runs():
  assert "train ok" in _run_with_fake_devices(_TRAIN_CHECK)


def test_train_seeds_refuses_bad_seeds_and_workdirs(tmp_path):
  e = configs.experiment("C4")
  args = (lambda d, k: d, None, None)
  with pytest.raises(ValueError, match="seeds must not repeat"):
    multi.train_seeds(e, [1, 1], *args, [str(tmp_path / "a"), str(tmp_path / "b")])
  with pytest.raises(ValueError, match="one directory per seed"):
    multi.train_seeds(e, [0, 1], *args, [str(tmp_path / "a")])
  with pytest.raises(ValueError, match="workdirs must be distinct"):
    multi.train_seeds(e, [0, 1], *args, [str(tmp_path / "a"), str(tmp_path / "a")])
  with pytest.raises(ValueError, match="integers >= 0"):
    multi.train_seeds(e, [-1], *args, [str(tmp_path / "a")])


class _Batch(NamedTuple):
  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


def _tiny_sheet_sampler(tiny):
  """A sheet and a sampler of it moved by one voxel (as tests/test_trainer.py)."""
  sheet = jax.numpy.zeros(tiny.voxel_shape).at[:3, :3, 0].set(1.0)

  def sample(sheet, key, batch=4):
    move = jax.random.randint(key, (batch, 2), -1, 2)
    after = jax.vmap(lambda d: jax.numpy.roll(sheet, (d[0], d[1]), axis=(0, 1)))(move)
    action = jax.numpy.concatenate([jax.numpy.zeros((batch, 4)), move.astype(np.float32)], 1)
    return _Batch(jax.numpy.broadcast_to(sheet, after.shape), action, after)

  return sheet, sample


@pytest.mark.slow
def test_train_seeds_time_limit_and_divergence_as_one_run(tmp_path):
  # Two seeds stacked on one device, batches sampled ahead: a zero time limit stops
  # every run after the first call (validated, checkpointed); rerunning resumes to the
  # end with each seed's numbers alone (trainer.train: the unstacked program). A
  # non-finite loss in every run ends the loop and names each run.
  from emdjax.train import checkpoint, trainer  # pylint: disable=g-import-not-at-top
  from conftest import TINY_MODEL as tiny  # pylint: disable=g-import-not-at-top
  sheet, sample = _tiny_sheet_sampler(tiny)
  val = sample(sheet, jax.random.key(7), 12)
  e = configs.experiment("C4")
  e = dataclasses.replace(e, model=tiny, train=dataclasses.replace(
      e.train, num_steps=20, eval_every=20, log_every=10, checkpoint_every=20,
      learning_rate=1e-3))
  ahead = perf.resolve(sample_ahead=3)
  dirs = [str(tmp_path / "s0"), str(tmp_path / "s1")]
  one = jax.devices()[:1]
  out = multi.train_seeds(e, [0, 1], sample, sheet, val, dirs, devices=one, progress=False,
                          time_limit_s=0.0, perf=ahead)
  assert [(o["step"], o["stopped_early"]) for o in out] == [(10, True), (10, True)]
  assert all(checkpoint.load_params(d, "best")[1]["best_step"] == 10 for d in dirs)
  out = multi.train_seeds(e, [0, 1], sample, sheet, val, dirs, devices=one, progress=False,
                          perf=ahead)
  assert [(o["step"], o["stopped_early"]) for o in out] == [(20, False), (20, False)]
  alone = dataclasses.replace(e, train=dataclasses.replace(e.train, seed=1))
  trainer.train(alone, sample, sheet, val, str(tmp_path / "alone"), progress=False,
                time_limit_s=0.0, perf=ahead)
  trainer.train(alone, sample, sheet, val, str(tmp_path / "alone"), progress=False,
                perf=ahead)
  for kind in ("best", "last"):
    pa, ma = checkpoint.load_params(str(tmp_path / "alone"), kind)
    pb, mb = checkpoint.load_params(dirs[1], kind)
    jax.tree.map(np.testing.assert_array_equal, pa, pb)
    for key in ("step", "seed", "learning_rate", "plateau", "best_val_loss_s", "best_step"):
      assert ma[key] == mb[key], (kind, key)
  longer = dataclasses.replace(e, train=dataclasses.replace(e.train, num_steps=40))
  with pytest.raises(trainer.TrainingDiverged,
                     match=r"step 21 \(seed 0\).*step 21 \(seed 1\)"):
    multi.train_seeds(longer, [0, 1], sample, sheet * np.nan, val, dirs, devices=one,
                      progress=False, perf=ahead)
  assert all(checkpoint.steps(d, "last") == [10, 20] for d in dirs)


@pytest.mark.slow
def test_multi_seed_steps_with_flat_params_equal_the_tree():
  # Each seed's parameters raveled inside the vmapped steps (what GPUs run by default)
  # give the same numbers as the tree (the CPU's default).
  from emdjax.train import trainer  # pylint: disable=g-import-not-at-top
  from conftest import TINY_MODEL as tiny  # pylint: disable=g-import-not-at-top
  e = configs.experiment("C4")
  sheet, sample = _tiny_sheet_sampler(tiny)
  mesh = parallel.make_mesh(jax.devices()[:1])
  out = {}
  tc = dataclasses.replace(e.train, learning_rate=1e-3)
  for flat in (False, True):
    one = trainer.init_state(tiny, tc)
    states, keys = parallel.shard_leading(
        (jax.tree.map(lambda x: jax.numpy.stack([x, x]), one),
         jax.numpy.stack([jax.random.key(0), jax.random.key(1)])), mesh)
    run = multi.make_multi_train_steps(tiny, tc, sample, 3, mesh,
                                       perf=perf.resolve(flat_params=flat, fold_biases=False))
    out[flat] = run(states, keys, jax.device_put(sheet, parallel.replicated(mesh)))
  (s0, l0), (s1, l1) = out[False], out[True]
  assert l1["loss_s"].shape == (2, 3) and not np.array_equal(l1["loss_s"][0], l1["loss_s"][1])
  jax.tree.map(np.testing.assert_array_equal, l1, l0)
  jax.tree.map(np.testing.assert_array_equal, s1.params, s0.params)


# ---------------------------------------------------------------------- simulation

SIM = SimConfig(grid=5, settle_frames=4, rest_speed=10.0)


def _sim_inputs(b, seed):
  rng = np.random.default_rng(seed)
  flat = cloth.flat_vertices(SIM)
  g = flat[rng.integers(0, SIM.num_vertices, size=b), :2]
  actions = np.concatenate([g, g, rng.uniform(-0.3, 0.3, (b, 2))], axis=1)
  actions[1, :4] = 5.0  # grasps nothing: returned unchanged
  return np.broadcast_to(flat, (b,) + flat.shape).copy(), actions


def _assert_same_bytes(a: backends.SimResult, b: backends.SimResult):
  for name in backends.SimResult._fields:
    x, y = getattr(a, name), getattr(b, name)
    assert x.dtype == y.dtype and x.shape == y.shape, name
    assert x.tobytes() == y.tobytes(), name


def test_split_simulation_gives_the_same_bytes_as_one_simulator():
  vertices, actions = _sim_inputs(7, 0)
  one = sim_sharded.make_simulator(SIM, "cpu")  # devices=None: the plain simulator
  assert isinstance(one, backends.CpuSimulator)
  split = sim_sharded.make_simulator(SIM, "cpu", devices="3", nthread=2)
  assert [s.stop - s.start for s in split.shares(7)] == [3, 2, 2]
  first = one.simulate(vertices, actions)
  assert first.grasped.sum() == 6 and first.world_steps.max() > 0
  _assert_same_bytes(first, split.simulate(vertices, actions))
  # A second manipulation round as the generator runs it (sorted by duration, cut
  # into batches of 4 worlds, each batch split 2 + 1 + 1), from the settled states.
  nxt = backends.shift_to_next_frame(first.vertices, actions, first.grasped)
  rng = np.random.default_rng(1)
  g = nxt[np.arange(7), rng.integers(0, SIM.num_vertices, 7), :2]
  again = np.concatenate([g, g, rng.uniform(-0.3, 0.3, (7, 2))], axis=1)
  _assert_same_bytes(generate.simulate_grouped(one, nxt, again, 4),
                     generate.simulate_grouped(split, nxt, again, 4))
  # More parts than worlds: empty shares are skipped.
  _assert_same_bytes(one.simulate(vertices[:2], actions[:2]),
                     sim_sharded.make_simulator(SIM, "cpu", devices=4).simulate(
                         vertices[:2], actions[:2]))


def test_sharded_simulator_refusals():
  part = backends.CpuSimulator(SIM, batch_size=2, nthread=1)
  with pytest.raises(ValueError, match="share one SimConfig"):
    sim_sharded.ShardedSimulator([part, backends.CpuSimulator(
        dataclasses.replace(SIM, grid=6), nthread=1)])
  split = sim_sharded.ShardedSimulator([part, part])
  assert split.batch_size == 4
  # C MuJoCo parts count no EPA overflows: the generator then records none.
  assert not hasattr(split, "epa_horizon_worlds")
  counting = types.SimpleNamespace(config=SIM, backend="cpu", batch_size=2,
                                   epa_horizon_worlds=3)
  assert sim_sharded.ShardedSimulator([counting, part, counting]).epa_horizon_worlds == 6
  with pytest.raises(ValueError, match="more than this simulator's batch_size 4"):
    split.simulate(*_sim_inputs(5, 0))
  with pytest.raises(ValueError, match="count >= 1 of C MuJoCo simulators"):
    sim_sharded.make_simulator(SIM, "cpu", devices="all")
  with pytest.raises(ValueError, match="batch_size >= 1"):
    sim_sharded.make_simulator(SIM, "mjx", devices="all")
