"""Failure recovery: a missed grasp is noticed and replanned with one more step."""

import jax
import numpy as np
import pytest

from emdjax.plan import execute
from emdjax.plan import recovery
from test_execute import CFG, MODEL, PARAMS, _cloth, _goal, _observe, _step


def _failing(times):
  """The toy simulator, except that its first ``times`` calls miss the cloth."""
  calls = []

  def step(vertices, action):
    calls.append(np.asarray(action))
    if len(calls) <= times:
      return np.array(vertices)  # failed grasp: nothing moved
    return _step(vertices, action)
  return step, calls


def test_recovery_triggers_on_a_failed_grasp():
  goal = _goal((0.5, -0.3), (-0.2, 0.45))
  step, calls = _failing(1)
  out = recovery.closed_loop_with_recovery(MODEL, PARAMS, _cloth(), goal, 2,
                                           jax.random.key(0), CFG, step, _observe,
                                           threshold=0.01, max_extra=2)
  ex = out.execution
  assert len(calls) == 3 and ex.actions.shape == (3, 6)
  assert out.recoveries == 1
  np.testing.assert_array_equal(out.failed, [True, False, False])
  # The failed step was predicted to move the cloth (~120 voxels differ, 0.7%); the
  # others match the exact toy model to within a voxel column.
  assert out.discrepancies[0] > 0.005 and np.all(out.discrepancies[1:] < 0.003)
  # After the failure the plan kept its length (2), then the schedule went on (1).
  np.testing.assert_array_equal(out.plan_lengths, [2, 2, 1])
  np.testing.assert_array_equal(ex.vertices[1], ex.vertices[0])
  assert ex.error < 0.002 and ex.errors[0] > 0.005


def test_no_failure_is_plain_closed_loop_and_the_limit_holds():
  goal = _goal((0.2, 0.2), (0.1, -0.3))
  plain = execute.closed_loop(MODEL, PARAMS, _cloth(), goal, 2, jax.random.key(3), CFG,
                              _step, _observe)
  out = recovery.closed_loop_with_recovery(MODEL, PARAMS, _cloth(), goal, 2,
                                           jax.random.key(3), CFG, _step, _observe,
                                           threshold=0.01)
  assert out.recoveries == 0 and not out.failed.any()
  np.testing.assert_array_equal(out.execution.actions, plain.actions)
  # A simulator that always misses: at most max_extra extra steps, then it gives up.
  step, calls = _failing(100)
  out = recovery.closed_loop_with_recovery(MODEL, PARAMS, _cloth(), goal, 2,
                                           jax.random.key(3), CFG, step, _observe,
                                           threshold=0.01, max_extra=1)
  assert len(calls) == 3 and out.recoveries == 1
  np.testing.assert_array_equal(out.plan_lengths, [2, 2, 1])
  assert out.failed[0]
  # The monitor's discrepancy is the binary error of each one-step prediction against
  # the state observed after the step (a step planned to move little cannot fail).
  ex = out.execution
  want = [float(execute.binary_error(p, a)) for p, a in zip(ex.predicted, ex.achieved[1:])]
  np.testing.assert_allclose(out.discrepancies, want)
  np.testing.assert_array_equal(out.failed, np.asarray(want) > 0.01)
  with pytest.raises(ValueError, match="max_extra must be an integer"):
    recovery.closed_loop_with_recovery(MODEL, PARAMS, _cloth(), goal, 1, jax.random.key(0),
                                       CFG, _step, _observe, max_extra=-1)
  with pytest.raises(ValueError, match="threshold must be"):
    recovery.closed_loop_with_recovery(MODEL, PARAMS, _cloth(), goal, 1, jax.random.key(0),
                                       CFG, _step, _observe, threshold=float("nan"))
