"""Solvers (installed as ``assemblyopt.solvers``): the algorithms that solve the
formulations — disassembly search, grasp planning, sequence DP and CP-SAT, IK and
trajectory NLPs, fixture packing, motion planning.

This layer may import the domain (``assemblyopt``'s own modules) and
:mod:`assemblyopt.formulations`; never the pipeline or the report.
"""
