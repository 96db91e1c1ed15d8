"""Formulations: the assembly planning problem as objects (terms, constraints, objectives)."""
