"""Formulations (installed as ``assemblyopt.formulations``): the planning problem as
objects — decision candidates, constraints, objectives and Problem, which composes them.

Every term evaluates a candidate numerically. This layer may import the domain
(``assemblyopt``'s own modules), never a solver, the pipeline or the report.
"""
