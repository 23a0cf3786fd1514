"""emdjax.plan: plan generation (Algorithm 1) and execution (Algorithm 2)."""

from emdjax.plan.config import PlanConfig
from emdjax.plan.execute import Execution, binary_error, closed_loop, open_loop
from emdjax.plan.planner import (AutoPlanResult, PlanResult, initial_plans, plan, plan_auto,
                                 plan_batch, predict)

__all__ = [
    "AutoPlanResult", "Execution", "PlanConfig", "PlanResult", "binary_error",
    "closed_loop", "initial_plans", "open_loop", "plan", "plan_auto", "plan_batch",
    "predict",
]
