"""Simulation wing: a finished plan executed in MuJoCo (CPU).

- :mod:`assemblyopt.sim.decompose`: convex pieces of part meshes (CoACD, cached);
- :mod:`assemblyopt.sim.scene`: the MuJoCo model of a plan (arms, parts, fixture, table);
- :mod:`assemblyopt.sim.reference`: the plan sampled at the physics rate;
- :mod:`assemblyopt.sim.controllers`: controllers by name (``open-loop`` tracking);
- :mod:`assemblyopt.sim.run`: trials, per-step outcomes, ``sim.json``.
"""
