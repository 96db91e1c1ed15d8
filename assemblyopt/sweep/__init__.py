"""Sweeps over assemblies × workcells × seeds: a spec, one task per cell, a local pool or
Ray, a summary (``assemblyopt sweep``)."""

from assemblyopt.sweep.run import run_sweep
from assemblyopt.sweep.spec import Cell, SweepSpec, load_spec, spec_from_dict

__all__ = ["Cell", "SweepSpec", "load_spec", "run_sweep", "spec_from_dict"]
