"""emdjax.bench.hlo: launch counts read from compiled HLO text."""

import jax
import jax.numpy as jnp
import pytest

from emdjax.bench import hlo

# A hand-written scheduled module: an entry with one fusion and a while loop of known
# trip count, whose body has a fusion, a custom call, a copy, tuple plumbing, a call
# into a computation with one fusion, and a nested loop of unknown trip count.
_TEXT = """HloModule test, is_scheduled=true

%fused_computation (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %neg = f32[4]{0} negate(%p)
}

%inner_body (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %f1 = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation, metadata={op_name="jit(f)/while/body/Inner/neg"}
  %f2 = f32[4]{0} fusion(%f1), kind=kLoop, calls=%fused_computation, metadata={op_name="jit(f)/while/body/Inner/neg"}
  ROOT %r = (s32[], f32[4]{0}) tuple(%i, %f2)
}

%inner_cond (t: (s32[], f32[4])) -> pred[] {
  %t = (s32[], f32[4]{0}) parameter(0)
  ROOT %c = pred[] fusion(%t), kind=kLoop, calls=%fused_computation
}

%callee (a: f32[4]) -> f32[4] {
  %a = f32[4]{0} parameter(0)
  ROOT %g = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_computation, metadata={op_name="jit(f)/Called_3/neg"}
}

%body (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %m = f32[4]{0} custom-call(%x), custom_call_target="__cublas$gemm"
  %cp = f32[4]{0} copy(%m)
  %cl = f32[4]{0} call(%cp), to_apply=%callee
  %w = (s32[], f32[4]{0}) while((s32[], f32[4]{0}) %t), condition=%inner_cond, body=%inner_body
  %bc = f32[2,2]{1,0} bitcast(%cl)
  ROOT %r = (s32[], f32[4]{0}) tuple(%i, %cl)
}

%cond (t: (s32[], f32[4])) -> pred[] {
  %t = (s32[], f32[4]{0}) parameter(0)
  ROOT %c = pred[] fusion(%t), kind=kLoop, calls=%fused_computation
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %k = f32[] constant(1)
  %e = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation
  %z = s32[] constant(0)
  %t = (s32[], f32[4]{0}) tuple(%z, %e)
  %w = (s32[], f32[4]{0}) while(%t), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"5"}}
  ROOT %o = f32[4]{0} get-tuple-element(%w), index=1
}
"""


def test_counts_of_a_hand_written_module():
  c = hlo.count(_TEXT)
  assert c.name == "main"
  assert c.launches == 1 and c.by_opcode == {"fusion": 1}
  (loop,) = c.loops
  assert loop.trip_count == 5
  # body: custom-call, copy, and the callee's fusion; plumbing and bitcast launch nothing
  assert loop.body.by_opcode == {"custom-call": 1, "copy": 1, "fusion": 1}
  assert loop.condition.launches == 1
  (inner,) = loop.body.loops
  assert inner.trip_count is None and inner.body.launches == 2
  assert inner.body.by_scope == {"Inner/neg": 2}
  assert loop.body.by_scope["Called_#/neg"] == 1
  # one iteration: 3 + inner loop once (2 + 1) + condition 1 = 7
  assert loop.per_iteration() == 7
  assert c.total() == 1 + 5 * 7
  assert c.total(unknown_trips=4) == 1 + 5 * (3 + 4 * 3 + 1)
  assert c.largest_loop() is loop
  d = c.as_dict()
  assert d["total"] == 36 and d["loops"][0]["per_iteration"] == 7


def test_a_scan_compiled_here_counts_its_trips():
  def f(x, w):
    def step(c, _):
      return jnp.tanh(c @ w) + 1.0, c.sum()
    return jax.lax.scan(step, x, None, length=7)

  def g(x, w):
    return f(jnp.sin(x), w)

  text = jax.jit(f).lower(jnp.ones((4, 8)), jnp.ones((8, 8))).compile().as_text()
  c = hlo.count(text)
  loop = c.largest_loop()
  assert loop is not None and loop.trip_count == 7
  assert loop.body.launches >= 1
  assert c.total() == c.launches + 7 * loop.per_iteration()
  # A longer scan of the same step launches the same per iteration, 7 -> 11 trips.
  def f11(x, w):
    def step(c, _):
      return jnp.tanh(c @ w) + 1.0, c.sum()
    return jax.lax.scan(step, x, None, length=11)
  c11 = hlo.count(jax.jit(f11).lower(jnp.ones((4, 8)), jnp.ones((8, 8))).compile().as_text())
  assert c11.largest_loop().trip_count == 11
  assert c11.largest_loop().per_iteration() == loop.per_iteration()
  # Work added outside the loop shows up outside it.
  cg = hlo.count(jax.jit(g).lower(jnp.ones((4, 8)), jnp.ones((8, 8))).compile().as_text())
  assert cg.largest_loop().per_iteration() == loop.per_iteration()
  assert cg.total() - cg.largest_loop().trip_count * cg.largest_loop().per_iteration() >= 1


def test_bad_text_names_the_problem():
  with pytest.raises(ValueError, match="no ENTRY computation"):
    hlo.count("HloModule m\n")
  broken = _TEXT.replace("%inner_cond (t:", "%renamed (t:")
  with pytest.raises(ValueError, match="inner_cond"):
    hlo.count(broken)


def test_scope_key_drops_wrappers_and_folds_digits():
  assert hlo.scope_key("jit(f)/jit(_plan_impl)/while/body/vmap(jvp(Manipulator))/dot_general"
                       ) == "vmap(jvp(Manipulator))/dot_general"
  assert hlo.scope_key("jit(f)/while/body/closed_call/state_12/add", depth=2) == "state_#/add"
  assert hlo.scope_key("") == "(none)"


def test_specs_keep_shapes_and_dtypes():
  tree = {"a": jnp.zeros((2, 3), jnp.int32), "b": jax.ShapeDtypeStruct((4,), jnp.float32)}
  s = hlo.specs(tree)
  assert s["a"].shape == (2, 3) and s["a"].dtype == jnp.int32
  assert isinstance(s["b"], jax.ShapeDtypeStruct) and s["b"].shape == (4,)
