"""emdjax.sim: the MuJoCo flexcomp cloth, batched manipulation, dataset generation.

Modules (imported explicitly, so that ``import emdjax`` needs no MuJoCo):

* ``config``: ``SimConfig``, ``GenerateConfig``.
* ``cloth``: ``build_mjcf``, ``build_model``, ``flat_vertices`` (vertex ``ix * grid + iy``).
* ``manipulation``: action format ``(g1x, g1y, g2x, g2y, dx, dy)``, grasping, schedule.
* ``backends``: ``make_simulator(config, "cpu" | "mjx", batch_size)``, ``SimResult``,
  ``make_step_fn``, ``make_batch_step_fn``, ``shift_to_next_frame``.
* ``generate``: ``generate(path, sim_config, gen_config, ...)``.
"""
