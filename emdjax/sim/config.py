"""Configuration of the cloth simulation and of dataset generation."""

from __future__ import annotations

import dataclasses

from emdjax import _validate as v


# SimConfig fields that a recorded config (a dataset's meta.json) may not name, and the
# value such a record stands for: a record without the field describes a cloth with no
# velocity damping and pyramidal friction cones, whatever the defaults are.
_ABSENT_MEANS = {"velocity_damping": 0.0, "cone": "pyramidal"}


@dataclasses.dataclass(frozen=True)
class SimConfig:
  """A square flexcomp cloth on a plane, and the paper's manipulation schedule.

  Geometry and motion follow the paper (Data Generation); the physical parameters are
  ours (MuJoCo differs from Blender) and were tuned by measurement: see BUILD_NOTES.md.
  """

  grid: int = 21  # vertices per side (the paper's mesh has 81); BUILD_NOTES.md, "Cloth physics"
  size: float = 1.4  # cloth side length, metres
  rest_height: float = 0.03  # z of the flat cloth
  # Motion schedule (paper, Data Generation).
  frame_dt: float = 1.0 / 24.0  # seconds per animation frame
  lift_height: float = 0.15  # metres
  speed: float = 0.02  # metres per frame, horizontal and vertical independently
  settle_frames: int = 16
  pick_radius: float = 0.025  # vertices within this xy distance of a grasp point are pinned
  # A grasp point first moves to its nearest vertex within ``snap_radius`` (half the
  # diagonal of a flat grid cell), so every point on the cloth grasps it, as on the
  # paper's 81 x 81 mesh where the pick radius exceeds that half diagonal. Off: on a
  # coarse grid, points between vertices grasp nothing (60 % of the flat 21 x 21 cloth).
  grasp_snap: bool = True
  # Physics.
  timestep: float = 0.004
  mass: float = 1.0  # total cloth mass, kg
  young: float = 1e5
  poisson: float = 0.0
  thickness: float = 1e-3
  # Flex elasticity damping (stiffness-proportional), seconds. 0.01 makes the cloth
  # 1.6x more repeatable (experiments/cloth_study.py, 60 tasks) but fails the fold
  # checks: a released half fold's corners creep back 9-10 cm and a corner fold lands
  # 5 cm off (BUILD_NOTES.md, "Repeatability"), so the default is undamped.
  damping: float = 0.0
  # Linear drag on every vertex, 1/s: each vertex's slide joints get damping
  # ``velocity_damping * mass / V`` (N s/m), so a free vertex's speed decays as
  # ``exp(-velocity_damping * t)`` (Blender's "velocity damping" plays this part).
  velocity_damping: float = 0.0
  radius: float = 0.005  # collision radius of the flex, metres
  friction: float = 1.0
  # MuJoCo's friction cone: "pyramidal" (MuJoCo's default) or "elliptic". With pyramidal
  # cones a large friction softens the contact: at friction 3 and 5 the dropped corner
  # sinks 8 mm and 4 cm into the table (BUILD_NOTES.md, "Repeatability").
  cone: str = "pyramidal"
  solver_iterations: int = 20
  ls_iterations: int = 10
  tolerance: float = 1e-8  # solver tolerance (MuJoCo default)
  solver: str = "CG"  # MuJoCo Warp supports CG and Newton for flex
  integrator: str = "discrete"  # MuJoCo 4.0 rejects flex elasticity under implicit*
  elastic2d: str = "both"  # "none", "bend", "stretch" or "both"
  # Edge-length equality constraints instead of elasticity: MuJoCo allows a flex one or
  # the other, so edge_equality=True needs young=0 (an inextensible cloth, no bending).
  edge_equality: bool = False
  margin: float = 0.0  # contact margin, metres
  contact_timeconst: float = 0.02  # contact solref time constant, seconds
  selfcollide: bool = True
  # Divergence checks.
  max_abs_coord: float = 10.0  # metres; beyond this a state counts as diverged
  # m/s; max vertex speed allowed after settling: a blow-up detector above the end
  # speeds of both backends (BUILD_NOTES.md, "Cloth physics"), not a settling criterion.
  rest_speed: float = 1.0

  def __post_init__(self):
    v.integer_at_least(self, "grid", 3)
    v.positive(self, "size", "frame_dt", "lift_height", "speed", "pick_radius",
               "timestep", "mass", "thickness", "radius", "max_abs_coord",
               "rest_speed")
    v.non_negative(self, "rest_height", "young", "damping", "velocity_damping", "friction",
                   "poisson", "margin")
    v.positive(self, "tolerance", "contact_timeconst")
    v.one_of(self, "solver", ("CG", "Newton"))
    v.one_of(self, "cone", ("pyramidal", "elliptic"))
    v.one_of(self, "integrator", ("discrete", "Euler", "RK4"))
    v.one_of(self, "elastic2d", ("none", "bend", "stretch", "both"))
    v.one_of(self, "edge_equality", (True, False))
    v.one_of(self, "selfcollide", (True, False))
    v.one_of(self, "grasp_snap", (True, False))
    v.integer_at_least(self, "settle_frames", 0)
    v.integer_at_least(self, "solver_iterations", 1)
    v.integer_at_least(self, "ls_iterations", 1)
    if self.timestep > self.frame_dt:
      raise ValueError(
          f"SimConfig.timestep ({self.timestep}) must not exceed SimConfig.frame_dt "
          f"({self.frame_dt})")
    if self.edge_equality and self.young > 0:
      raise ValueError(
          f"SimConfig.edge_equality=True needs young=0 (got young={self.young}): MuJoCo "
          "does not allow flex edge constraints beside flex elasticity")
    if not self.edge_equality and self.young == 0:
      raise ValueError("SimConfig.young must be > 0 (or edge_equality=True holds the "
                       "cloth together instead)")
    if self.poisson >= 0.5:
      raise ValueError(f"SimConfig.poisson must be < 0.5, got {self.poisson}")

  @property
  def spacing(self) -> float:
    """Metres between neighbouring vertices of the flat cloth."""
    return self.size / (self.grid - 1)

  @property
  def snap_radius(self) -> float:
    """How far a grasp point may move to its nearest vertex (0 without snapping).

    Half a flat cell's diagonal (4.95 cm on the default 21 x 21 cloth), at most twice
    the pick radius: the failure-to-grasp examples of training put their grasp points
    that far from any mesh point (``AugmentConfig.off_cloth_radius``, 5 cm), so they
    grasp nothing in the simulator either, on any grid.
    """
    if not self.grasp_snap:
      return 0.0
    return min(self.spacing / 2 ** 0.5, 2 * self.pick_radius)

  @property
  def grasp_reach(self) -> float:
    """The farthest xy distance from a vertex at which a grasp point still grasps it
    (directly or after snapping); a point farther from every vertex grasps nothing."""
    return max(self.pick_radius, self.snap_radius)

  @classmethod
  def from_dict(cls, d: dict) -> "SimConfig":
    """The config of a ``dataclasses.asdict`` dict read back from JSON (lists become
    tuples); raises ValueError naming keys this version does not know."""
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
      raise ValueError(f"unknown SimConfig fields {unknown} (written by another version?)")
    # Fields a dataset's record may lack, with the value that record means.
    d = {**_ABSENT_MEANS, **d}
    return cls(**{k: tuple(x) if isinstance(x, list) else x for k, x in d.items()})

  @property
  def num_vertices(self) -> int:
    return self.grid * self.grid


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
  """Random manipulation sequences (paper, Data Generation)."""

  num_train: int = 2000
  num_test: int = 600
  num_val: int = 300
  length: int = 3  # manipulations per sequence
  two_hand_prob: float = 0.5
  max_displacement: float = 1.4  # displacement uniform in [-d, d]^2
  grasp_mode: str = "any"  # "any" cloth vertex, or "outline": within outline_width of the outline
  outline_width: float = 0.05
  seed: int = 0
  chunk_size: int = 50  # sequences per resumable chunk (and per random stream)
  max_attempts: int = 20  # draws per sequence before a diverging config is an error
  # After a manipulation fails the divergence check: "manipulation" redraws only it
  # (and the later ones) from the state before it, "sequence" redraws the whole
  # sequence from the flat cloth. "manipulation" falls back to a new sequence after
  # ``step_redraws`` failures in a row at one manipulation.
  redraw: str = "sequence"
  step_redraws: int = 3

  def __post_init__(self):
    for f in ("num_train", "num_test", "num_val"):
      v.integer_at_least(self, f, 0)
    if self.num_sequences < 1:
      raise ValueError("GenerateConfig needs at least one sequence "
                       "(num_train + num_test + num_val >= 1)")
    v.integer_at_least(self, "length", 1)
    v.in_range(self, "two_hand_prob", 0.0, 1.0)
    v.positive(self, "max_displacement", "outline_width")
    v.one_of(self, "grasp_mode", ("any", "outline"))
    v.integer_at_least(self, "seed", 0)
    v.integer_at_least(self, "chunk_size", 1)
    v.integer_at_least(self, "max_attempts", 1)
    v.one_of(self, "redraw", ("manipulation", "sequence"))
    v.integer_at_least(self, "step_redraws", 1)

  @property
  def num_sequences(self) -> int:
    return self.num_train + self.num_test + self.num_val
