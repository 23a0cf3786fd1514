"""The MuJoCo model of the cloth: a flexcomp grid on a plane.

The cloth is a ``flexcomp type="grid" dim="2"`` of ``grid x grid`` vertices spanning
``[-size/2, size/2]^2`` at ``z = rest_height`` above a plane at ``z = 0`` (paper, Data
Generation). MuJoCo makes one body per vertex with three world-axis slide joints, so
vertex ``i`` owns ``qpos[3 i : 3 i + 3]`` (an offset from its body's rest position)
and the flat state is ``qpos = 0``.

Vertex order: ``i = ix * grid + iy`` where ``x = -size/2 + ix * spacing`` and
``y = -size/2 + iy * spacing`` (checked against the compiled model in
``tests/test_sim.py``). Corners: ``0`` at ``(-, -)``, ``grid - 1`` at ``(-, +)``,
``(grid - 1) * grid`` at ``(+, -)``, ``grid**2 - 1`` at ``(+, +)``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from emdjax.sim.config import SimConfig


def build_mjcf(config: SimConfig) -> str:
  """The MJCF text of the cloth scene.

  Args:
    config: the simulation parameters.

  Returns:
    An MJCF document (string) with one plane and one flexcomp cloth named ``cloth``.
  """
  c = config
  n = c.grid
  s = c.spacing
  edge = f'<edge equality="{"true" if c.edge_equality else "false"}"/>'
  selfcollide = "auto" if c.selfcollide else "none"
  return f"""<mujoco model="emdjax_cloth">
  <compiler autolimits="true"/>
  <option timestep="{c.timestep!r}" solver="{c.solver}" integrator="{c.integrator}" cone="{c.cone}"
          iterations="{c.solver_iterations}" ls_iterations="{c.ls_iterations}"
          tolerance="{c.tolerance!r}" gravity="0 0 -9.81">
    <!-- A diverged world must stay diverged for the checks to see it. -->
    <flag autoreset="disable"/>
  </option>
  <worldbody>
    <geom name="table" type="plane" size="4 4 0.1" friction="{c.friction!r} 0.005 0.0001"/>
    <flexcomp name="cloth" type="grid" dim="2" count="{n} {n} 1"
              spacing="{s!r} {s!r} {s!r}" pos="0 0 {c.rest_height!r}"
              radius="{c.radius!r}" mass="{c.mass!r}">
      <contact selfcollide="{selfcollide}" condim="3"
               friction="{c.friction!r} 0.005 0.0001" margin="{c.margin!r}"
               solref="{c.contact_timeconst!r} 1"/>
      {edge}
      <elasticity young="{c.young!r}" poisson="{c.poisson!r}" thickness="{c.thickness!r}"
                  damping="{c.damping!r}" elastic2d="{c.elastic2d}"/>
    </flexcomp>
  </worldbody>
</mujoco>
"""


def build_model(config: SimConfig) -> mujoco.MjModel:
  """The compiled MuJoCo model of ``build_mjcf(config)``.

  Raises:
    ValueError: if the model's layout is not one free vertex body per grid point
      (three slide joints each), which every backend relies on.
  """
  model = mujoco.MjModel.from_xml_string(build_mjcf(config))
  v = config.num_vertices
  if model.nq != 3 * v or model.nv != 3 * v:
    raise ValueError(f"cloth model has nq={model.nq}, nv={model.nv}; expected 3 * "
                     f"{v} (one body with three slide joints per vertex)")
  # flexcomp has no attribute for its vertex joints' damping; set it on the model.
  model.dof_damping[:] = config.velocity_damping * config.mass / v
  return model


def vertex_body_ids(model: mujoco.MjModel, config: SimConfig) -> np.ndarray:
  """Body id of each vertex, ``[V]`` int, in vertex order ``ix * grid + iy``."""
  return np.array([model.body(f"cloth_{i}").id for i in range(config.num_vertices)])


def vertex_rest_positions(model: mujoco.MjModel, config: SimConfig) -> np.ndarray:
  """``[V, 3]`` float64: world position of each vertex at ``qpos = 0``."""
  return np.array(model.body_pos[vertex_body_ids(model, config)], dtype=np.float64)


def flat_vertices(config: SimConfig) -> np.ndarray:
  """The flat spread cloth, ``[V, 3]`` float64 metres, world frame.

  Vertex ``i = ix * grid + iy`` lies at ``(-size/2 + ix * spacing,
  -size/2 + iy * spacing, rest_height)``.
  """
  n = config.grid
  coords = -config.size / 2 + config.spacing * np.arange(n)
  ix, iy = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
  out = np.stack([coords[ix.ravel()], coords[iy.ravel()],
                  np.full(n * n, config.rest_height)], axis=-1)
  return out
