"""emdjax.plan: plan generation (Algorithm 1) and execution (Algorithm 2)."""

from emdjax.plan.config import PlanConfig
from emdjax.plan.execute import Execution, binary_error, closed_loop, open_loop
from emdjax.plan.planner import (AutoPlanResult, PlanFlops, PlanResult, conv_flops,
                                 initial_plans, manipulator_sizes, plan, plan_auto,
                                 plan_batch, plan_flops, predict)

__all__ = [
    "AutoPlanResult", "Execution", "PlanConfig", "PlanFlops", "PlanResult",
    "binary_error", "closed_loop", "conv_flops", "initial_plans", "manipulator_sizes",
    "open_loop", "plan", "plan_auto", "plan_batch", "plan_flops", "predict",
]
