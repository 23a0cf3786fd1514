"""How repeatable a cloth setting is, and whether it still behaves like cloth.

A forward model can be no better than its simulator is repeatable. For one
``SimConfig`` this module measures:

* ``perturbation_spread``: random two-step tasks drawn like the dataset's (the
  generator's action distribution); the second step runs from the first step's
  outcome as it is and with every vertex moved by ``N(0, eps^2)`` metres; the binary
  voxel error between the two outcomes (the paper's metric) and their vertex RMS. A
  chaotic cloth turns ``eps = 1e-7`` m into centimetres.
* ``rerun_floor``: a small dataset generated with the setting (float32 storage, as
  the generator writes it), each stored transition simulated again from its stored
  start (``emdjax.eval.fidelity.compare``): the floor of Table 4's "dataset actions"
  row for one step.
* ``fold_checks``: a scripted half fold (both corners of the ``-x`` edge moved one
  cloth side in ``+x``) scored by covered voxel columns, top layer and how far the
  grasped corners end from their targets, after the normal settle and after
  ``extra_settle_s`` more; ``tests/test_sim.py``'s corner fold (a corner to the
  centre); and a corner lifted to the lift height and let go, scored by where it
  lands and how long its fall takes. Damping that turns the cloth to honey shows in
  them. ``passes_fold_tests`` applies the simulator tests' bounds, so a setting the
  study admits keeps ``tests/test_sim.py`` green.

Every measurement also records ``lowest_m``, the lowest vertex centre of its outcomes:
the table is the plane ``z = 0`` and a vertex's collision sphere has radius
``SimConfig.radius`` (5 mm), so a centre below the plane is cloth pressed into the
table. With MuJoCo's pyramidal friction cones a large friction softens the normal
contact: in a scripted corner fold the lowest centre is at +2.7 mm with friction 1,
-12 mm with friction 2, -3.3 cm with friction 3 (``scripts/probes/table_penetration.py``),
and a cloth held in the table is calm for the wrong reason.

World-steps per second of each measurement come with it, so the cost of a setting
is read off the same run.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time

import jax
import numpy as np

from emdjax.data import voxel
from emdjax.eval import fidelity
from emdjax.eval import metrics
from emdjax.eval import planning
from emdjax.sim import backends
from emdjax.sim import cloth
from emdjax.sim import generate
from emdjax.sim.config import GenerateConfig, SimConfig


def parse_setting(text: str) -> SimConfig:
  """``"default"`` or ``"damping=0.01,velocity_damping=2"`` -> a validated SimConfig."""
  if text.strip() == "default":
    return SimConfig()
  fields = {f.name: f for f in dataclasses.fields(SimConfig)}
  values = {}
  for part in text.split(","):
    name, sep, value = part.partition("=")
    name = name.strip()
    if not sep or name not in fields:
      raise ValueError(f"a setting is 'default' or field=value pairs of SimConfig "
                       f"({', '.join(fields)}); got {part!r} in {text!r}")
    kind = type(getattr(SimConfig(), name))
    try:
      values[name] = ({"true": True, "false": False}[value.strip().lower()]
                         if kind is bool else kind(value))
    except (KeyError, ValueError) as err:
      raise ValueError(f"{name}={value!r} is not a {kind.__name__}") from err
  return SimConfig(**values)


def label(config: SimConfig) -> str:
  """The fields of ``config`` that differ from the defaults, or 'default'."""
  return ", ".join(f"{k}={v!r}" for k, v in overrides(config).items()) or "default"


def overrides(config: SimConfig) -> dict:
  """The fields of ``config`` that differ from ``SimConfig()``'s, by name."""
  base = SimConfig()
  return {f.name: getattr(config, f.name) for f in dataclasses.fields(SimConfig)
          if getattr(config, f.name) != getattr(base, f.name)}


def _binary_errors(a: np.ndarray, b: np.ndarray, voxel_config) -> np.ndarray:
  got = planning.observe_batch(np.asarray(a, np.float32), voxel_config)
  want = planning.observe_batch(np.asarray(b, np.float32), voxel_config)
  return np.asarray(jax.vmap(metrics.binary_error)(got, want), np.float64)


def random_actions(states: np.ndarray, config: SimConfig, seed: int, step: int,
                   gen_config: GenerateConfig = GenerateConfig()) -> np.ndarray:
  """Actions ``[B, 6]`` for ``states [B, V, 3]`` drawn as the generator draws step
  ``step`` of its sequences (grasp vertices, one or two hands, displacement)."""
  n = len(states)
  draws = generate.Draws(np.random.default_rng(seed), n, gen_config)
  actions, _ = generate.draw_actions(states, draws, np.arange(n), step, config, gen_config)
  return actions


def perturbation_spread(simulator: backends.Simulator, num: int, seed: int = 0,
                        eps: float = 1e-7) -> dict:
  """Outcome spread of the second step of ``num`` random two-step tasks under a
  ``N(0, eps^2)`` m perturbation of its start.

  Returns:
    ``binary`` (mean, max of the binary voxel error between the two outcomes),
    ``vertex_rms_m`` (mean RMS vertex distance), ``first_step_change`` (mean binary
    error of the first step's outcome against the flat cloth: the manipulations still
    move the cloth), ``end_speed`` (median of the fastest vertex after settling, m/s),
    ``lowest_m`` (the lowest vertex z of all outcomes), ``diverged``, ``world_steps``,
    ``wall_s``, ``world_steps_per_s``.
  """
  if not (isinstance(num, int) and num >= 1):
    raise ValueError(f"num must be an integer >= 1, got {num!r}")
  if not eps > 0:
    raise ValueError(f"eps must be > 0 metres, got {eps!r}")
  c = simulator.config
  vc = fidelity.voxel_config_for(c)
  flat = np.broadcast_to(cloth.flat_vertices(c), (num, c.num_vertices, 3)).copy()
  # One draw of the generator's random numbers gives both steps' actions.
  first = random_actions(flat, c, seed, 0)
  t = time.perf_counter()
  r1 = simulator.simulate(flat, first)
  s1 = backends.shift_to_next_frame(r1.vertices, first, r1.grasped)
  second = random_actions(s1, c, seed, 1)
  r2 = simulator.simulate(s1, second)
  noise = np.random.default_rng([seed, 1]).normal(0.0, eps, s1.shape)
  r3 = simulator.simulate(s1 + noise, second)
  wall = time.perf_counter() - t
  o2 = backends.shift_to_next_frame(r2.vertices, second, r2.grasped)
  o3 = backends.shift_to_next_frame(r3.vertices, second, r3.grasped)
  err = _binary_errors(o2, o3, vc)
  rms = np.sqrt(np.mean(np.sum((o2 - o3) ** 2, axis=-1), axis=-1))
  steps = int(sum(r.world_steps.sum() for r in (r1, r2, r3)))
  return {"tasks": num, "eps_m": eps,
          "binary": {"mean": float(err.mean()), "max": float(err.max())},
          "vertex_rms_m": float(rms.mean()),
          "first_step_change": float(_binary_errors(s1, flat, vc).mean()),
          "end_speed": float(np.median(r2.max_speed)),
          "lowest_m": float(min(r.vertices[..., 2].min() for r in (r1, r2, r3))),
          "diverged": int(sum(r.diverged.sum() for r in (r1, r2, r3))),
          "world_steps": steps, "wall_s": wall, "world_steps_per_s": steps / max(wall, 1e-9)}


def rerun_floor(config: SimConfig, sequences: int, seed: int = 0,
                backend: str = "cpu") -> dict:
  """``fidelity.compare`` of a small dataset generated with ``config`` (``sequences``
  test sequences of the default length, seed ``seed``) against itself."""
  if not (isinstance(sequences, int) and sequences >= 1):
    raise ValueError(f"sequences must be an integer >= 1, got {sequences!r}")
  g = GenerateConfig(num_train=0, num_test=sequences, num_val=0, seed=seed,
                     chunk_size=sequences)
  with tempfile.TemporaryDirectory() as tmp:
    generate.generate(tmp, config, g, backend=backend, batch_size=sequences,
                      progress=False)
    data = fidelity.transitions(tmp, "test", sequences * g.length)
  sim = backends.make_simulator(config, backend, batch_size=len(data.actions))
  return fidelity.compare(sim, data, fidelity.voxel_config_for(config))


def coverage(vertices: np.ndarray, voxel_config) -> tuple[int, int]:
  """``(covered xy voxel columns, highest occupied layer)`` of one state ``[V, 3]``."""
  v = np.asarray(voxel.voxelize(np.asarray(vertices, np.float32), voxel_config))
  return int(v.any(-1).sum()), int(np.nonzero(v.any((0, 1)))[0].max())


def _half_fold_action(config: SimConfig) -> np.ndarray:
  h = config.size / 2
  return np.array([[-h, -h, -h, h, config.size, 0.0]])


def fold_checks(config: SimConfig, extra_settle_s: float = 5.0) -> dict:
  """The half fold and the corner drop of the module docstring (C MuJoCo).

  Returns:
    ``half_fold``: ``columns``, ``top_layer``, ``end_speed``, ``lowest_m`` (lowest vertex
    z), ``corner_error_m`` (farther grasped corner from its target, xy) and
    ``corner_shortfall_m`` (the same along the fold direction only) after the normal
    settle; ``half_fold_settled``: the same after
    ``extra_settle_s`` more seconds; ``flat``: the flat cloth's columns and top layer;
    ``corner_fold`` (``tests/test_sim.py``'s: a corner moved to the centre):
    ``corner_error_m`` (its xy distance from the centre), ``corner_z_m``, ``drift_m``
    (largest vertex move between the normal settle and three times it), ``lowest_m``;
    ``drop``: ``fall_s`` (from release until the corner is within 1 cm of the rest
    height, None if it never is), ``corner_m`` (where the corner comes to rest, world
    frame) and ``lowest_m``.
  """
  vc = fidelity.voxel_config_for(config)
  flat = cloth.flat_vertices(config)[None]
  out = {"flat": dict(zip(("columns", "top_layer"), coverage(flat[0], vc)))}
  extra = int(np.ceil(extra_settle_s / config.frame_dt))
  action = _half_fold_action(config)
  # The two grasped corners and where the fold puts them.
  corners = [int(np.argmin(np.linalg.norm(flat[0, :, :2] - g, axis=-1)))
             for g in (action[0, 0:2], action[0, 2:4])]
  targets = flat[0, corners, :2] + action[0, 4:6]
  direction = action[0, 4:6] / np.linalg.norm(action[0, 4:6])
  for name, c in (("half_fold", config),
                  ("half_fold_settled",
                   dataclasses.replace(config, settle_frames=config.settle_frames + extra))):
    r = backends.make_simulator(c, "cpu").simulate(flat, action)
    cols, top = coverage(r.vertices[0], vc)
    out[name] = {"columns": cols, "top_layer": top, "end_speed": float(r.max_speed[0]),
                 "lowest_m": float(r.vertices[0, :, 2].min()),
                 "corner_error_m": float(np.linalg.norm(
                     r.vertices[0, corners, :2] - targets, axis=-1).max()),
                 "corner_shortfall_m": float(np.abs(
                     (r.vertices[0, corners, :2] - targets) @ direction).max())}
  h = config.size / 2
  # tests/test_sim.py's corner fold: a corner to the centre, then three times the settle.
  corner = np.array([[-h, -h, -h, -h, h, h]])
  sim = backends.make_simulator(config, "cpu")  # the corner fold's and the drop's
  r = sim.simulate(flat, corner)
  longer = dataclasses.replace(config, settle_frames=3 * config.settle_frames)
  r3 = backends.make_simulator(longer, "cpu").simulate(flat, corner)
  out["corner_fold"] = {"corner_error_m": float(np.linalg.norm(r.vertices[0, 0, :2])),
                        "corner_z_m": float(r.vertices[0, 0, 2]),
                        "drift_m": float(np.abs(r3.vertices[0] - r.vertices[0]).max()),
                        "lowest_m": float(r.vertices[0, :, 2].min())}
  result, rec = sim.trajectory(flat, np.array([[-h, -h, -h, -h, 0.0, 0.0]]), every=1)
  z = rec.frames[int(rec.move_steps[0]):, 0, 0, 2]
  landed = np.nonzero(z < config.rest_height + 0.01)[0]
  out["drop"] = {"fall_s": float(landed[0] * config.timestep) if landed.size else None,
                 "corner_m": [float(x) for x in result.vertices[0, 0]],
                 "lowest_m": float(result.vertices[0, :, 2].min())}
  return out


def study(config: SimConfig, tasks: int, sequences: int, seed: int = 0,
          eps: float = 1e-7, extra_settle_s: float = 5.0, nthread: int = 0,
          folds: dict | None = None) -> dict:
  """All three measurements of one setting (C MuJoCo on ``nthread`` threads, 0: all
  CPUs), in one dict. ``folds``: a ``fold_checks`` result of the same setting to reuse
  (they are deterministic) instead of simulating them again."""
  sim = backends.make_simulator(config, "cpu", nthread=nthread)
  out = {"spread": perturbation_spread(sim, tasks, seed, eps)}
  if sequences:
    out["rerun"] = rerun_floor(config, sequences, seed)
  out["folds"] = fold_checks(config, extra_settle_s) if folds is None else folds
  return out


# The rule that picks a setting from a study (``choose``): the cloth must fold about
# as flat as the first (reference) setting, its corners about as near their targets,
# fall about as fast and go no deeper into
# the table (at most one collision radius more: random manipulations press the
# default cloth's vertices 6 mm below the plane), at no more than ``MAX_COST`` times
# its physics cost per manipulation; of those, the most repeatable.
MAX_FOLD_COLUMNS = 1.10  # half fold after extra settling, vs half the flat cloth's columns
MAX_EXTRA_TOP_LAYERS = 1  # half fold's top layer, vs the reference's
MAX_FALL = 1.25  # corner drop's fall time, vs the reference's
MAX_LANDING_M = 0.03  # corner drop's landing point, from the reference's
MAX_COST = 1.3  # wall seconds per simulated manipulation, vs the reference's
MAX_SINK_M = 0.005  # lowest vertex centre of all outcomes, below the reference's
# Half fold after extra settling: the grasped corners end at most this much farther
# from their targets than the reference's (undamped 21 x 21 cloth: 9.5 cm; damping
# 0.01: 14.5 cm, and it fails tests/test_sim.py's fold checks).
MAX_EXTRA_CORNER_ERROR_M = 0.03
# tests/test_sim.py's fold checks, which a default must pass: the corner fold's corner
# within 5 cm of the centre and below 10 cm, moving at most 3 cm more in twice the
# settle; the half fold's grasped corners within 6 cm of their targets along the fold.
MAX_CORNER_FOLD_M = 0.05
MAX_CORNER_FOLD_Z_M = 0.1
MAX_CORNER_DRIFT_M = 0.03
MAX_HALF_FOLD_CORNER_M = 0.06


def lowest(result: dict) -> float:
  """The lowest vertex z of all outcomes of a ``study`` result (metres)."""
  f = result["folds"]
  parts = [result["spread"].get("lowest_m")] + [
      f[k].get("lowest_m") for k in ("half_fold", "half_fold_settled", "drop")] + (
      [f["corner_fold"]["lowest_m"]] if "corner_fold" in f else [])
  if any(p is None for p in parts):
    raise ValueError("the study result records no lowest_m (the on-table check needs it)")
  return float(min(parts))


def cost_per_manipulation(result: dict) -> float:
  """Wall seconds per manipulation of a ``study`` result's spread measurement."""
  s = result["spread"]
  return s["wall_s"] / (3 * s["tasks"])


def folds_flat(folds: dict, reference: dict) -> bool:
  """Whether a ``fold_checks`` result's half fold, after the extra settling, is about as
  flat as the reference's and its corners about as near their targets."""
  f, ref = folds["half_fold_settled"], reference["half_fold_settled"]
  return bool(f["columns"] <= MAX_FOLD_COLUMNS * folds["flat"]["columns"] / 2 and
              f["top_layer"] <= ref["top_layer"] + MAX_EXTRA_TOP_LAYERS and
              f["corner_error_m"] <= ref["corner_error_m"] + MAX_EXTRA_CORNER_ERROR_M)


def passes_fold_tests(folds: dict) -> bool:
  """Whether a ``fold_checks`` result meets ``tests/test_sim.py``'s fold bounds (False
  for a result without the corner fold)."""
  c = folds.get("corner_fold")
  return bool(c is not None and c["corner_error_m"] <= MAX_CORNER_FOLD_M and
              c["corner_z_m"] < MAX_CORNER_FOLD_Z_M and c["drift_m"] <= MAX_CORNER_DRIFT_M
              and folds["half_fold"]["corner_shortfall_m"] <= MAX_HALF_FOLD_CORNER_M)


def admissible(result: dict, reference: dict) -> dict[str, bool]:
  """Which of ``choose``'s conditions ``result`` meets against ``reference``."""
  f, ref = result["folds"], reference["folds"]
  fall, ref_fall = f["drop"]["fall_s"], ref["drop"]["fall_s"]
  landing = np.linalg.norm(np.subtract(f["drop"]["corner_m"], ref["drop"]["corner_m"]))
  return {
      "folds_flat": folds_flat(f, ref),
      "fold_tests": passes_fold_tests(f),
      "falls": (fall is not None and ref_fall is not None and fall <= MAX_FALL * ref_fall
                and landing <= MAX_LANDING_M),
      "on_table": lowest(result) >= lowest(reference) - MAX_SINK_M,
      "cost": cost_per_manipulation(result) <= MAX_COST * cost_per_manipulation(reference),
  }


def choose(results: dict[str, dict], reference: str) -> str:
  """The name of the most repeatable admissible setting of ``results`` (``study``
  results by name); ``reference`` names the setting the others are judged against
  and is the fallback when none other is admissible."""
  if reference not in results:
    raise ValueError(f"reference {reference!r} is not among {sorted(results)}")
  ok = [n for n, r in results.items() if all(admissible(r, results[reference]).values())]
  if not ok:
    return reference
  return min(ok, key=lambda n: results[n]["spread"]["binary"]["mean"])


def finalists(results: dict[str, dict], reference: str, count: int) -> list[str]:
  """The names of a screening pass's settings to measure again with more tasks: the
  ``count`` admissible ones (``admissible`` against ``reference``) of smallest spread,
  in that order, after ``reference`` itself (always first)."""
  if reference not in results:
    raise ValueError(f"reference {reference!r} is not among {sorted(results)}")
  if not (isinstance(count, int) and count >= 0):
    raise ValueError(f"count must be an integer >= 0, got {count!r}")
  ok = [n for n, r in results.items()
        if n != reference and all(admissible(r, results[reference]).values())]
  ok.sort(key=lambda n: results[n]["spread"]["binary"]["mean"])
  return [reference] + ok[:count]
