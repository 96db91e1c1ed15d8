"""Solvers: algorithms that solve the formulations (search, DP, CP-SAT, NLPs, planning)."""
