"""Tests of emdjax.sim: model layout, manipulation schedule, fold fidelity, backends."""

import dataclasses

import numpy as np
import pytest

from emdjax.sim import backends
from emdjax.sim import cloth
from emdjax.sim import manipulation as manip
from emdjax.sim.config import SimConfig

# The default cloth (21 x 21): the coarsest grid measured to keep folds.
CFG = SimConfig()
# A tiny cloth for tests of plumbing rather than fidelity.
TINY = SimConfig(grid=7, settle_frames=4, rest_speed=10.0)


def _area(vertices, grid, cell=0.0625):
  """Covered xy area (m^2) at ``cell`` resolution, mesh sampled 4 x 4 per quad."""
  x = vertices.reshape(grid, grid, 3)
  pts = [x.reshape(-1, 3)]
  for a in np.linspace(0, 1, 4, endpoint=False):
    for b in np.linspace(0, 1, 4, endpoint=False):
      pts.append(((1 - a) * (1 - b) * x[:-1, :-1] + a * (1 - b) * x[1:, :-1] +
                  (1 - a) * b * x[:-1, 1:] + a * b * x[1:, 1:]).reshape(-1, 3))
  cells = np.unique(np.floor(np.concatenate(pts)[:, :2] / cell).astype(int), axis=0)
  return len(cells) * cell**2


@pytest.fixture(scope="module")
def cpu_sim():
  return backends.make_simulator(CFG, "cpu")


@pytest.fixture(scope="module")
def tiny_sim():
  return backends.make_simulator(TINY, "cpu")


def test_vertex_order_matches_model():
  cfg = SimConfig(grid=5)
  model = cloth.build_model(cfg)
  np.testing.assert_allclose(cloth.vertex_rest_positions(model, cfg),
                             cloth.flat_vertices(cfg), atol=1e-12)
  flat = cloth.flat_vertices(cfg)
  n = cfg.grid
  np.testing.assert_allclose(flat[0], [-0.7, -0.7, 0.03])
  np.testing.assert_allclose(flat[n - 1], [-0.7, 0.7, 0.03])
  np.testing.assert_allclose(flat[(n - 1) * n], [0.7, -0.7, 0.03])
  assert "<flexcomp" in cloth.build_mjcf(cfg) and 'selfcollide="auto"' in cloth.build_mjcf(cfg)


def test_grid_below_three_is_refused():
  with pytest.raises(ValueError, match="SimConfig.grid"):
    SimConfig(grid=2)
  with pytest.raises(ValueError, match="SimConfig.solver"):
    SimConfig(solver="PGS")


def test_schedule():
  cfg = SimConfig(timestep=0.005)
  # Lift (7.5 frames) shorter than a 1 m move (50 frames): move time decides.
  assert manip.num_frames(1.0, cfg) == 50 + cfg.settle_frames
  assert manip.num_frames(0.0, cfg) == 8 + cfg.settle_frames
  off = manip.hand_offset(np.array([0.0, 4 * cfg.frame_dt, 100.0]),
                          np.array([[0.3, 0.4]] * 3), cfg)
  np.testing.assert_allclose(off[0], 0)
  np.testing.assert_allclose(off[1], [0.08 * 0.6, 0.08 * 0.8, 0.08])
  np.testing.assert_allclose(off[2], [0.3, 0.4, cfg.lift_height])
  offset, vel = manip.pin_targets(np.array([0]), np.array([[1.0, 0.0]]), cfg)
  speed = 0.02 / cfg.frame_dt  # m/s
  np.testing.assert_allclose(vel[0], [speed, 0, speed], rtol=1e-9)


def test_bad_actions_are_refused(tiny_sim):
  cpu_sim = tiny_sim
  flat = cloth.flat_vertices(TINY)[None]
  with pytest.raises(ValueError, match="actions must have shape"):
    cpu_sim.simulate(flat, np.zeros((1, 5)))
  with pytest.raises(ValueError, match="actions must be finite"):
    cpu_sim.simulate(flat, np.array([[0, 0, 0, 0, np.nan, 0]]))
  with pytest.raises(ValueError, match="actions has 2 rows"):
    cpu_sim.simulate(flat, np.zeros((2, 6)))
  with pytest.raises(ValueError, match="vertices must have shape"):
    cpu_sim.simulate(flat[:, :10], np.zeros((1, 6)))
  with pytest.raises(ValueError, match="backend must be one of"):
    backends.make_simulator(CFG, "gpu")
  step = backends.make_step_fn(cpu_sim)
  with pytest.raises(ValueError, match="action"):
    step(flat[0], np.zeros(7))


def test_grasp_off_cloth_leaves_it_unchanged(cpu_sim):
  flat = cloth.flat_vertices(CFG)
  res = cpu_sim.simulate(flat[None], np.array([[1.0, 1.0, 1.2, -0.9, 0.5, 0.3]]))
  assert not res.grasped[0] and not res.diverged[0]
  np.testing.assert_array_equal(res.vertices[0], flat)
  assert res.world_steps[0] == 0
  nxt = backends.make_step_fn(cpu_sim)(flat, np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.3]))
  np.testing.assert_allclose(nxt, flat, atol=1e-6)  # no frame shift without a grasp


def _flat_points(rng, n, half=0.7):
  return rng.uniform(-half, half, (n, 2))


def test_snap_lets_every_point_on_the_coarse_cloth_grasp():
  flat = cloth.flat_vertices(CFG)
  pts = _flat_points(np.random.default_rng(0), 2000)
  x = np.broadcast_to(flat, (len(pts),) + flat.shape)
  acts = np.concatenate([pts, pts, np.zeros_like(pts)], axis=1)
  plain = manip.grasp_mask(x, acts, CFG.pick_radius).any(axis=1)
  snapped = manip.grasp_mask(x, acts, CFG.pick_radius, CFG.snap_radius)
  assert 0.3 < plain.mean() < 0.5, plain.mean()  # 2.5 cm of a 7 cm cell: ~40 % hit
  assert snapped.any(axis=1).all()
  # Each snapped grasp pins exactly its nearest vertex (the pick radius is below the
  # spacing), and every grasp that hit before still pins what it pinned.
  nearest = np.argmin(np.linalg.norm(flat[None, :, :2] - pts[:, None], axis=-1), axis=1)
  np.testing.assert_array_equal(snapped.sum(axis=1), 1)
  np.testing.assert_array_equal(snapped[np.arange(len(pts)), nearest], True)
  np.testing.assert_array_equal(snapped[plain],
                                manip.grasp_mask(x, acts, CFG.pick_radius)[plain])


def test_snap_keeps_vertex_grasps_and_far_points():
  rng = np.random.default_rng(1)
  flat = cloth.flat_vertices(CFG)
  # A crumpled state: grasps at vertices (the generator's) pin what they pinned before.
  x = np.stack([flat + rng.normal(0, 0.05, flat.shape) for _ in range(64)])
  idx = rng.integers(0, CFG.num_vertices, (64, 2))
  g = np.take_along_axis(x[..., :2], idx[..., None], axis=1).reshape(64, 4)
  acts = np.concatenate([g, np.zeros((64, 2))], axis=1)
  np.testing.assert_array_equal(
      manip.grasp_mask(x, acts, CFG.pick_radius, CFG.snap_radius),
      manip.grasp_mask(x, acts, CFG.pick_radius))
  # Points farther than the snap radius from every vertex still grasp nothing: 5 cm
  # beyond the edge (a failure-to-grasp example's distance) and far off the cloth.
  far = np.array([[0.75, 0.0, 0.75, 0.0, 0.1, 0.0], [0.0, -0.751, 2.0, 2.0, 0.1, 0.0]])
  assert not manip.grasp_mask(flat[None].repeat(2, 0), far, CFG.pick_radius,
                              CFG.snap_radius).any()


def test_unwrap_grasps_reaches_the_cloth_past_the_viewport():
  # The flat cloth shifted by +1.3 m in x spans [0.6, 2.0]: the 2 m viewport shows its
  # part beyond x = 1 wrapped to [-1.0, 0.0), so x = -0.6 is the image of x = 1.4.
  flat = cloth.flat_vertices(CFG) + np.array([1.3, 0.0, 0.0])
  a = np.array([[-0.6, 0.2, 0.8, -0.35, 0.1, 0.0],   # g1 wrapped, g2 on the cloth
                [-0.3, 0.0, -0.3, 0.0, 0.0, 0.0]])   # x = -0.3: the image of 1.7
  x = np.stack([flat, flat])
  out = manip.unwrap_grasps(x, a, 2.0)
  np.testing.assert_allclose(out[0], [1.4, 0.2, 0.8, -0.35, 0.1, 0.0], atol=1e-12)
  np.testing.assert_allclose(out[1], [1.7, 0.0, 1.7, 0.0, 0.0, 0.0], atol=1e-12)
  assert manip.grasp_mask(x, out, CFG.pick_radius, CFG.snap_radius).any(axis=1).all()
  assert not manip.grasp_mask(x[:1], a[:1, [0, 1, 0, 1, 4, 5]], CFG.pick_radius,
                              CFG.snap_radius).any()
  # y wraps too; a grasp already nearest its cloth (every generator grasp) is kept.
  up = cloth.flat_vertices(CFG) + np.array([0.0, -1.5, 0.0])
  out = manip.unwrap_grasps(up[None], np.array([[0.1, 0.6, 0.1, -1.5, 0.0, 0.0]]), 2.0)
  np.testing.assert_allclose(out[0, :4], [0.1, -1.4, 0.1, -1.5], atol=1e-12)
  with pytest.raises(ValueError, match="period must be"):
    manip.unwrap_grasps(x, a, 0.0)


def test_batch_step_grasps_the_wrapped_view(tiny_sim):
  flat = cloth.flat_vertices(TINY) + np.array([1.3, 0.0, 0.0])
  a = np.array([[-0.7, 0.0, -0.7, 0.0, -0.3, 0.0]], np.float32)  # the image of x = 1.3
  plain = backends.make_batch_step_fn(tiny_sim)(flat[None], a)
  np.testing.assert_allclose(plain, flat[None], atol=1e-6)  # grasps nothing
  moved = backends.make_batch_step_fn(tiny_sim, grasp_period=2.0)(flat[None], a)
  assert np.abs(moved - flat[None]).max() > 0.1
  with pytest.raises(ValueError, match="grasp_period must be"):
    backends.make_batch_step_fn(tiny_sim, grasp_period=-1.0)


def test_snap_radius():
  assert CFG.grasp_snap and CFG.snap_radius == pytest.approx(0.07 / np.sqrt(2))
  assert SimConfig(grasp_snap=False).snap_radius == 0.0
  assert SimConfig(grid=7).snap_radius == pytest.approx(2 * CFG.pick_radius)  # capped
  with pytest.raises(ValueError, match="grasp_snap"):
    SimConfig(grasp_snap="yes")


def test_grasp_between_vertices_folds_the_corner(tiny_sim):
  # On the 7 x 7 cloth (23 cm spacing) a point 3 cm inside the corner vertex grasps it.
  flat = cloth.flat_vertices(TINY)
  act = np.array([[-0.67, -0.68, -0.67, -0.68, 0.4, 0.4]])
  res = tiny_sim.simulate(flat[None], act)
  assert res.grasped[0] and not res.diverged[0]
  assert np.linalg.norm(res.vertices[0, 0, :2] - [-0.3, -0.3]) < 0.05
  off = backends.make_simulator(dataclasses.replace(TINY, grasp_snap=False), "cpu")
  assert not off.simulate(flat[None], act).grasped[0]


@pytest.mark.slow
def test_one_corner_fold_reaches_target_and_stays(cpu_sim):
  flat = cloth.flat_vertices(CFG)
  action = np.array([[-0.7, -0.7, -0.7, -0.7, 0.7, 0.7]])  # corner to the centre
  res = cpu_sim.simulate(flat[None], action)
  assert res.grasped[0] and not res.diverged[0], res.max_speed
  v = res.vertices[0]
  assert np.linalg.norm(v[0, :2]) < 0.05  # grasped corner near its target
  assert v[0, 2] < 0.1  # and down on the cloth
  longer = dataclasses.replace(CFG, settle_frames=3 * CFG.settle_frames)
  res2 = backends.make_simulator(longer, "cpu").simulate(flat[None], action)
  assert np.abs(res2.vertices[0] - v).max() < 0.03  # stays folded
  assert np.linalg.norm(res2.vertices[0, 0, :2]) < 0.05
  # Network frame: the next state is shifted by the displacement.
  nxt = backends.make_step_fn(cpu_sim)(flat, action[0])
  np.testing.assert_allclose(nxt, v - [0.7, 0.7, 0], atol=1e-5)


@pytest.mark.slow
def test_two_corner_half_fold_halves_area(cpu_sim):
  flat = cloth.flat_vertices(CFG)
  n = CFG.grid
  res = cpu_sim.simulate(flat[None], np.array([[-0.7, -0.7, 0.7, -0.7, 0.0, 1.4]]))
  assert not res.diverged[0], res.max_speed
  ratio = _area(res.vertices[0], n) / _area(flat, n)
  assert 0.4 < ratio < 0.65, ratio
  np.testing.assert_allclose(res.vertices[0, [0, (n - 1) * n], 1], 0.7, atol=0.06)


def test_batch_equals_single(tiny_sim):
  cpu_sim = tiny_sim
  flat = cloth.flat_vertices(TINY)
  acts = np.array([[-0.7, -0.7, -0.7, -0.7, 0.3, 0.2], [0.7, 0.7, 0.7, 0.7, -0.1, 0.0],
                   [3.0, 3.0, 3.0, 3.0, 0.1, 0.1]])
  both = cpu_sim.simulate(np.stack([flat] * 3), acts)
  for i in range(3):
    one = cpu_sim.simulate(flat[None], acts[i:i + 1])
    np.testing.assert_array_equal(one.vertices[0], both.vertices[i])
  assert list(both.grasped) == [True, True, False]


def test_trajectory_records_the_motion_and_matches_simulate(tiny_sim):
  flat = cloth.flat_vertices(TINY)
  acts = np.array([[-0.7, -0.7, -0.7, -0.7, 0.3, 0.2],   # corner, 18 frames + settle
                   [3.0, 3.0, 3.0, 3.0, 0.1, 0.1]])      # grasps nothing
  start = np.stack([flat, flat])
  plain = tiny_sim.simulate(start, acts)
  result, rec = tiny_sim.trajectory(start, acts, every=5)
  for field in plain._fields:  # the recording run is the simulation, bit for bit
    np.testing.assert_array_equal(getattr(result, field), getattr(plain, field))
  total = int(plain.world_steps[0])
  assert rec.frames.shape == (len(rec.steps), 2, TINY.num_vertices, 3)
  assert list(rec.steps) == list(range(0, total + 1, 5)) + ([total] if total % 5 else [])
  np.testing.assert_array_equal(rec.frames[0], start)
  np.testing.assert_array_equal(rec.frames[-1], plain.vertices)
  np.testing.assert_array_equal(rec.frames[:, 1], np.broadcast_to(flat, rec.frames[:, 1].shape))
  # The held corner follows the hand (within a few mm: it is pinned before each step,
  # and the step's forces move it a little before the next pin): lifted by the lift
  # height at 0.02 m/frame and carried by (0.3, 0.2).
  corner = rec.frames[:, 0, 0]
  move = int(rec.move_steps[0])
  assert rec.move_steps[1] == 0 and move == manip.num_move_steps(np.hypot(0.3, 0.2), TINY)
  during = rec.steps <= move
  np.testing.assert_allclose(corner[during, 2].max(), TINY.rest_height + TINY.lift_height,
                             atol=5e-3)
  assert np.all(np.diff(corner[during, 2]) >= -5e-3)  # rising, then held at the top
  np.testing.assert_allclose(corner[during][-1, :2], [-0.4, -0.5], atol=5e-3)
  held = rec.held()
  assert held.shape == (len(rec.steps), 2, TINY.num_vertices)
  assert held[0, 0, 0] and not held[-1, 0].any() and not held[:, 1].any()
  np.testing.assert_array_equal(held[0, 0], rec.pinned[0])
  # One frame per animation frame by default.
  _, rec1 = tiny_sim.trajectory(start[:1], acts[:1])
  assert rec1.steps[1] == manip.steps_per_frame(TINY)
  with pytest.raises(ValueError, match="every must be an integer >= 1"):
    tiny_sim.trajectory(start, acts, every=0)


def test_recording_simulator_keeps_each_executed_step(tiny_sim):
  flat = cloth.flat_vertices(TINY)
  rec = backends.RecordingSimulator(tiny_sim, every=7)
  step = backends.make_batch_step_fn(rec, grasp_period=2.0)
  a = np.array([[-0.7, -0.7, -0.7, -0.7, 0.3, 0.0]], np.float32)
  nxt = step(flat[None], a)
  np.testing.assert_array_equal(nxt, backends.make_batch_step_fn(tiny_sim)(flat[None], a))
  g = nxt[0, -1, :2]  # the opposite corner, where the first step left it
  step(nxt, np.array([[g[0], g[1], g[0], g[1], -0.2, 0.0]], np.float32))
  assert len(rec.recorded) == 2 and all(r.grasped[0] for r in rec.recorded)
  np.testing.assert_allclose(rec.recorded[1].frames[0, 0], nxt[0], atol=1e-6)
  from emdjax.eval import render
  frames, held, steps = render.executed_trajectory(rec.recorded)
  n0 = len(rec.recorded[0].steps)
  assert frames.shape[0] == n0 + len(rec.recorded[1].steps) and held.shape == frames.shape[:2]
  assert list(np.unique(steps)) == [0, 1]
  # The second step is drawn in the first one's frame of reference: it starts where the
  # first ended.
  np.testing.assert_allclose(frames[n0], frames[n0 - 1], atol=1e-5)
  with pytest.raises(TypeError, match="cannot record"):
    backends.RecordingSimulator(object())


def test_divergence_is_flagged():
  cfg = dataclasses.replace(TINY, rest_speed=1e-6)  # nothing is ever "at rest"
  sim = backends.make_simulator(cfg, "cpu")
  res = sim.simulate(cloth.flat_vertices(cfg)[None],
                     np.array([[-0.7, -0.7, -0.7, -0.7, 0.2, 0.0]]))
  assert res.diverged[0]
  with pytest.raises(RuntimeError, match="diverged"):
    backends.make_step_fn(sim)(cloth.flat_vertices(cfg), np.array([-0.7, -0.7, -0.7, -0.7, 0.2, 0.0]))


@pytest.mark.slow
def test_mjx_warp_cpu_matches_cpu():
  pytest.importorskip("warp")
  cfg = SimConfig(grid=7, settle_frames=4, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  acts = np.array([[-0.7, -0.7, -0.7, -0.7, 0.3, 0.3], [5.0, 5.0, 5.0, 5.0, 0.1, 0.1],
                   [0.7, 0.7, 0.7, 0.7, -0.2, 0.0]])
  x = np.stack([flat] * 3)
  ref = backends.make_simulator(cfg, "cpu").simulate(x, acts)
  sim = backends.make_simulator(cfg, "mjx", batch_size=4)
  got = sim.simulate(x, acts)
  assert not got.overflow.any()
  np.testing.assert_array_equal(got.grasped, ref.grasped)
  np.testing.assert_array_equal(got.world_steps, ref.world_steps)
  # float32 (warp) vs float64 (C MuJoCo): one-handed moves agree to ~1e-7 m here.
  np.testing.assert_allclose(got.vertices, ref.vertices, atol=1e-3)
  # Another manipulation length reuses the compiled program (the step is traced).
  sim.simulate(x[:1], np.array([[-0.7, -0.7, -0.7, -0.7, 0.05, 0.0]]))
  assert sim._advance._cache_size() == 1  # pylint: disable=protected-access


@pytest.mark.slow
def test_mjx_refilled_slots_match_one_batch():
  # 5 manipulations of different lengths (one grasps nothing) through 2 slots: each
  # slot takes the next manipulation when its own is done; results, in input order,
  # match one batch holding all of them, and the program is compiled once.
  pytest.importorskip("warp")
  cfg = SimConfig(grid=7, settle_frames=2, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  acts = np.array([[-0.7, -0.7, -0.7, -0.7, 0.05, 0.0], [0.7, 0.7, 0.7, 0.7, -0.3, -0.1],
                   [5.0, 5.0, 5.0, 5.0, 0.1, 0.1], [-0.7, 0.7, -0.7, 0.7, 0.15, -0.15],
                   [0.7, -0.7, -0.7, -0.7, 0.0, 0.2]])
  x = np.stack([flat] * 5)
  one = backends.make_simulator(cfg, "mjx", batch_size=5).simulate(x, acts)
  two = backends.make_simulator(cfg, "mjx", batch_size=2)
  got = two.simulate(x, acts)
  np.testing.assert_array_equal(got.grasped, [True, True, False, True, True])
  np.testing.assert_array_equal(got.world_steps, one.world_steps)
  assert len(set(got.world_steps[got.grasped].tolist())) == 4  # all lengths differ
  np.testing.assert_allclose(got.vertices, one.vertices, atol=1e-4)
  np.testing.assert_array_equal(got.vertices[2], x[2])  # grasps nothing: unchanged
  assert not got.overflow.any()
  assert two._advance._cache_size() == 1  # pylint: disable=protected-access


@pytest.mark.slow
def test_mjx_overflow_is_flagged():
  pytest.importorskip("warp")
  cfg = SimConfig(grid=7, settle_frames=1, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  acts = np.array([[-0.7, -0.7, -0.7, -0.7, 0.1, 0.0]])
  sim = backends.make_simulator(cfg, "mjx", batch_size=1, naconmax_per_world=2,
                                raise_on_overflow=False, grow_on_overflow=False)
  res = sim.simulate(flat[None], acts)
  assert res.overflow[0] and res.diverged[0]
  assert sim.peak_usage["naconmax"] == 2 and sim.peak_usage["nacon"] >= 2
  strict = backends.make_simulator(cfg, "mjx", batch_size=1, naconmax_per_world=2,
                                   grow_on_overflow=False)
  with pytest.raises(RuntimeError, match="MJX buffer overflow"):
    strict.simulate(flat[None], acts)
  # Growing (the default) reruns the batch with buffers sized from that demand and
  # gives the result of a run whose buffers were large enough from the start.
  grow = backends.make_simulator(cfg, "mjx", batch_size=1, naconmax_per_world=2,
                                 grow_factor=4.0)
  with pytest.warns(RuntimeWarning, match="rerunning the batch"):
    got = grow.simulate(flat[None], acts)
  assert not got.overflow[0]
  assert grow.naconmax_per_world >= 4 and grow.peak_usage["naconmax"] > 2
  big = backends.make_simulator(cfg, "mjx", batch_size=1,
                                naconmax_per_world=grow.naconmax_per_world)
  np.testing.assert_allclose(got.vertices, big.simulate(flat[None], acts).vertices,
                             atol=1e-6)
  with pytest.raises(ValueError, match="batch_size"):
    backends.make_simulator(cfg, "mjx")
  with pytest.raises(ValueError, match="grow_factor"):
    backends.make_simulator(cfg, "mjx", batch_size=1, grow_factor=1.0)


def _oom_once_simulator(monkeypatch, cfg, batch_size, fail_at_or_above):
  """An MJX simulator whose ``_run`` raises Warp's out-of-memory error for batches of
  ``fail_at_or_above`` worlds or more and otherwise returns the start state at rest
  (no Warp step runs), recording the batch size of every call."""
  pytest.importorskip("warp")
  sim = backends.make_simulator(cfg, "mjx", batch_size=batch_size)
  calls = []

  def fake_run(plan, worlds):
    n = sim.batch_size
    calls.append(n)
    if n >= fail_at_or_above:
      raise RuntimeError("Graph creation error: Warp CUDA error 2: out of memory (in "
                         "function wp_cuda_graph_create_exec)")
    # Each batch of n slots runs; the fake records one call per ceil(len / n) batches.
    calls.extend([n] * (-(-len(worlds) // n) - 1))
    qpos = (plan.vertices[worlds] - sim.rest).reshape(len(worlds), -1)
    return qpos, qpos * 0, np.zeros(len(worlds), np.int64), np.zeros(3, np.int64)

  monkeypatch.setattr(sim, "_run", fake_run)
  return sim, calls


def test_mjx_out_of_memory_halves_the_batch(monkeypatch):
  cfg = SimConfig(grid=5, settle_frames=1, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  x = np.stack([flat + [0.01 * k, 0, 0] for k in range(5)])
  acts = np.array([[x[k, 0, 0], x[k, 0, 1]] * 2 + [0.1, 0.0] for k in range(5)])  # corners
  sim, calls = _oom_once_simulator(monkeypatch, cfg, batch_size=8, fail_at_or_above=4)
  with pytest.warns(RuntimeWarning, match=r"batch of 8 worlds ran out of device memory"):
    res = sim.simulate(x, acts)
  assert res.grasped.all()
  # 8 fails, 4 fails, then 2 slots for the 5 worlds.
  assert calls == [8, 4, 2, 2, 2]
  assert sim.batch_size == 2 and sim.shrinks == 2
  np.testing.assert_allclose(res.vertices, x, atol=1e-6)  # every world, in input order
  assert not res.overflow.any() and len(res.diverged) == 5


def test_mjx_out_of_memory_gives_up_after_max_shrink(monkeypatch):
  cfg = SimConfig(grid=5, settle_frames=1, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  acts = np.array([[*flat[0, :2], *flat[0, :2], 0.1, 0.0]])  # grasps a corner
  sim, calls = _oom_once_simulator(monkeypatch, cfg, batch_size=8, fail_at_or_above=1)
  sim.max_shrink = 1
  with pytest.warns(RuntimeWarning, match="ran out of device memory"):
    with pytest.raises(RuntimeError, match="out of memory"):
      sim.simulate(flat[None], acts)
  assert calls == [8, 4]
  # Other errors are never retried.
  sim2, calls2 = _oom_once_simulator(monkeypatch, cfg, batch_size=4, fail_at_or_above=99)
  monkeypatch.setattr(sim2, "_run", lambda *a: (_ for _ in ()).throw(ValueError("bad")))
  with pytest.raises(ValueError, match="bad"):
    sim2.simulate(flat[None], acts)
  assert sim2.batch_size == 4 and sim2.shrinks == 0


def test_mjx_epa_horizon_bit_is_counted_not_rerun(monkeypatch):
  """Bit 8 (EPA_HORIZON: one collision pair got no contact for a step) keeps the
  world and grows nothing; a broadphase overflow (bit 2) reruns only its world with
  grown contacts; a buffer this class does not size (bit 7, islands) flags its world
  without a pointless rerun."""
  pytest.importorskip("warp")
  cfg = SimConfig(grid=5, settle_frames=1, rest_speed=10.0)
  flat = cloth.flat_vertices(cfg)
  x = np.stack([flat + [0.01 * k, 0, 0] for k in range(3)])
  acts = np.array([[x[k, 0, 0], x[k, 0, 1]] * 2 + [0.1, 0.0] for k in range(3)])
  sim = backends.make_simulator(cfg, "mjx", batch_size=4, raise_on_overflow=False)
  first_bits = {0: 1 << 8, 1: 1 << 2, 2: 0}
  calls = []

  def fake_run(plan, worlds):
    calls.append(sorted(worlds.tolist()))
    bits = np.array([first_bits[w] if len(calls) == 1 else 0 for w in worlds], np.int64)
    qpos = (plan.vertices[worlds] - sim.rest).reshape(len(worlds), -1)
    return qpos, qpos * 0, bits, np.array([5000, 10, 0], np.int64)

  monkeypatch.setattr(sim, "_run", fake_run)
  before = sim.naconmax_per_world
  with pytest.warns(RuntimeWarning, match="rerunning the batch"):
    res = sim.simulate(x, acts)
  assert calls == [[0, 1, 2], [1]]  # only the broadphase overflow ran again
  assert not res.overflow.any() and not res.diverged.any()
  assert sim.naconmax_per_world > before
  assert sim.epa_horizon_worlds == 1
  assert sim.last_epa_horizon.tolist() == [True, False, False]

  first_bits = {0: 1 << 7, 1: 0, 2: (1 << 8) | (1 << 9)}
  calls.clear()
  grown = sim.naconmax_per_world
  res = sim.simulate(x, acts)
  assert calls == [[0, 1, 2]]  # nothing to grow for bit 7: no rerun
  assert res.overflow.tolist() == [True, False, False] and res.diverged[0]
  assert sim.naconmax_per_world == grown and sim.epa_horizon_worlds == 2


def test_out_of_memory_errors_are_recognised():
  assert backends.is_out_of_memory(RuntimeError("Warp CUDA error 2: out of memory"))
  assert backends.is_out_of_memory(RuntimeError("RESOURCE_EXHAUSTED: Out of memory "
                                                "while trying to allocate 4.0GiB"))
  assert backends.is_out_of_memory(RuntimeError(
      "UNKNOWN: FFI callback error: RuntimeError: Failed to allocate 4335206400 bytes on "
      "device 'cuda:0' [executable_name='jit__advance_impl']"))
  assert not backends.is_out_of_memory(RuntimeError("MJX buffer overflow (bits 4)"))
  assert not backends.is_out_of_memory(ValueError("room for more"))
  backends.clear_graph_cache()  # no graphs captured: a no-op, never an error


def test_mjx_graph_mode_is_checked():
  pytest.importorskip("warp")
  cfg = SimConfig(grid=5)
  with pytest.raises(ValueError, match="graph_mode must be None or one of"):
    backends.make_simulator(cfg, "mjx", batch_size=1, graph_mode="cuda")
  with pytest.raises(ValueError, match="max_shrink"):
    backends.make_simulator(cfg, "mjx", batch_size=1, max_shrink=-1)
  sim = backends.make_simulator(cfg, "mjx", batch_size=1, graph_mode="none")
  assert sim.graph_mode == "none"


class _FakeSimulator:
  """Moves every world by +1 m in x; world 1 blows up (NaN), world 2 is 'not at rest'."""

  def simulate(self, vertices, actions):
    out = np.asarray(vertices, np.float64) + np.array([1.0, 0.0, 0.0])
    out[1] = np.nan
    b = out.shape[0]
    return backends.SimResult(vertices=out, grasped=np.ones(b, bool),
                              diverged=np.array([False, True, True]), max_speed=np.zeros(b),
                              world_steps=np.ones(b, np.int64), overflow=np.zeros(b, bool),
                              failed=np.zeros(b, bool))


def test_batch_step_strict_and_tolerant():
  x = np.zeros((3, 4, 3), np.float32)
  a = np.zeros((3, 6), np.float32)
  with pytest.raises(RuntimeError, match=r"diverged in worlds \[1 2\]"):
    backends.make_batch_step_fn(_FakeSimulator())(x, a)
  with pytest.warns(RuntimeWarning, match="diverged"):
    out = backends.make_batch_step_fn(_FakeSimulator(), strict=False)(x, a)
  np.testing.assert_allclose(out[0, :, 0], 1.0)  # fine world: simulated
  np.testing.assert_allclose(out[1], 0.0)  # non-finite world: keeps its input
  np.testing.assert_allclose(out[2, :, 0], 1.0)  # finite but not at rest: kept as simulated


def _fake_slot_loop(monkeypatch, sim, bits_of=lambda key, run: 0, oom_at_or_above=None):
  """Replaces the Warp slots of ``sim`` by instant ones: each job ends at its start state
  at rest, with overflow bits ``bits_of(key, run)`` (``run``: 0 for the first loop);
  a loop with ``oom_at_or_above`` slots or more takes its first jobs and then raises
  Warp's out-of-memory error. Returns the list of (slots, keys run) per loop."""
  pytest.importorskip("warp")
  loops = []

  def fake(take, give, inflight):
    n = sim.batch_size
    ran = []
    loops.append((n, ran))
    inflight.clear()
    while True:
      jobs = take(n)
      if not jobs:
        break
      for key, job in jobs:
        inflight[key] = job
      if oom_at_or_above is not None and n >= oom_at_or_above:
        raise RuntimeError("Failed to allocate 4335206400 bytes on device 'cuda:0'")
      keys = [key for key, _ in jobs]
      ran.extend(keys)
      for key in keys:
        del inflight[key]
      qp = np.stack([np.asarray(job[0], np.float64) for _, job in jobs])
      give(keys, qp, qp * 0, np.array([bits_of(k, len(loops) - 1) for k in keys], np.int64))
    return np.array([5000, 10, 0], np.int64)

  monkeypatch.setattr(sim, "_slot_loop", fake)
  return loops


def _chain(cfg, n, length):
  """pull/push for ``n`` items of ``length`` manipulations each: item (i, j + 1) is
  ready once (i, j) is pushed; an odd i's second manipulation grasps nothing."""
  flat = cloth.flat_vertices(cfg)
  corner = [*flat[0, :2], *flat[0, :2], 0.1, 0.0]
  ready = [(i, 0) for i in range(n)]
  got = {}

  def pull(k):
    out = []
    while ready and len(out) < k:
      i, j = ready.pop(0)
      act = [5.0, 5.0, 5.0, 5.0, 0.1, 0.0] if (i % 2 and j == 1) else corner
      out.append(((i, j), flat + [0.004 * i, 0, 0], np.array(act)))  # all within reach
    return out

  def push(keys, res):
    for key, g, d in zip(keys, res.grasped, res.diverged):
      assert key not in got
      got[key] = (bool(g), bool(d))
      if key[1] + 1 < length:
        ready.append((key[0], key[1] + 1))

  return pull, push, got


def test_mjx_stream_chains_items_and_passes_ungrasped_ones_at_once(monkeypatch):
  cfg = SimConfig(grid=5, settle_frames=1, rest_speed=10.0)
  sim = backends.make_simulator(cfg, "mjx", batch_size=2)
  loops = _fake_slot_loop(monkeypatch, sim)
  pull, push, got = _chain(cfg, n=3, length=3)
  sim.stream(pull, push)
  assert sorted(got) == [(i, j) for i in range(3) for j in range(3)]
  assert got[(1, 1)] == (False, False)  # grasps nothing: pushed without a slot
  assert all(g for key, (g, _) in got.items() if key != (1, 1))
  assert len(loops) == 1 and (1, 1) not in loops[0][1] and len(loops[0][1]) == 8


def test_mjx_stream_reruns_overflowed_worlds_with_grown_buffers(monkeypatch):
  cfg = SimConfig(grid=5, settle_frames=1, rest_speed=10.0)
  sim = backends.make_simulator(cfg, "mjx", batch_size=2, raise_on_overflow=False)
  # (0, 1) overflows the broadphase in the first loop, (2, 0) sets the EPA bit.
  loops = _fake_slot_loop(monkeypatch, sim, bits_of=lambda key, run: (
      1 << 2 if key == (0, 1) and run == 0 else 1 << 8 if key == (2, 0) else 0))
  pull, push, got = _chain(cfg, n=3, length=2)
  before = sim.naconmax_per_world
  with pytest.warns(RuntimeWarning, match="rerunning the batch"):
    sim.stream(pull, push)
  assert [ran for _, ran in loops] == [[(0, 0), (1, 0), (2, 0), (0, 1), (2, 1)], [(0, 1)]]
  assert sim.naconmax_per_world > before and sim.epa_horizon_worlds == 1
  assert not any(d for _, d in got.values()) and len(got) == 6
  # A bit with nothing to grow (7, islands) is pushed as overflowed, not rerun.
  sim2 = backends.make_simulator(cfg, "mjx", batch_size=2, raise_on_overflow=False)
  loops2 = _fake_slot_loop(monkeypatch, sim2, bits_of=lambda key, run: (
      1 << 7 if key == (0, 0) else 0))
  pull, push, got = _chain(cfg, n=2, length=1)
  sim2.stream(pull, push)
  assert len(loops2) == 1 and got[(0, 0)] == (True, True) and got[(1, 0)] == (True, False)


def test_mjx_stream_out_of_memory_halves_slots_and_reruns_what_was_running(monkeypatch):
  cfg = SimConfig(grid=5, settle_frames=1, rest_speed=10.0)
  sim = backends.make_simulator(cfg, "mjx", batch_size=4)
  loops = _fake_slot_loop(monkeypatch, sim, oom_at_or_above=4)
  pull, push, got = _chain(cfg, n=5, length=2)
  with pytest.warns(RuntimeWarning, match="batch of 4 worlds ran out of device memory"):
    sim.stream(pull, push)
  assert [n for n, _ in loops] == [4, 2] and sim.batch_size == 2
  assert sorted(got) == [(i, j) for i in range(5) for j in range(2)]
  assert loops[1][1][:4] == [(0, 0), (1, 0), (2, 0), (3, 0)]  # the interrupted ones first
