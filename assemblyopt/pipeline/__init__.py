"""The pipeline wing: the stages of a plan, their cache and ``run_plan``.

It sits above the solvers: it may import the domain (``assemblyopt``'s own modules),
:mod:`assemblyopt.formulations`, :mod:`assemblyopt.solvers`, the report wing and the
validator. Only the CLI and experiments import it.
"""

from assemblyopt.pipeline.run import STAGES, run_plan
from assemblyopt.pipeline.stages import PlanConfig, SequenceConfig

__all__ = ["STAGES", "PlanConfig", "SequenceConfig", "run_plan"]
