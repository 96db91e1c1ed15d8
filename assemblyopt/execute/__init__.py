"""Execution wing: a plan run on a robot backend (simulated today, real tomorrow).

- :mod:`assemblyopt.execute.backend`: the robot interface; the MuJoCo backend, the
  recording backend and replay;
- :mod:`assemblyopt.execute.control`: path-frame impedance, the leaky action integrator,
  failure detection;
- :mod:`assemblyopt.execute.advisor`: alignment advisors (oracle, image, HTTP);
- :mod:`assemblyopt.execute.run`: the executor, randomised runs, ``execution.json``.
"""
