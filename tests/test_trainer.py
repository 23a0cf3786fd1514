"""Tests of emdjax.train.trainer: learning, resume, plateau halving, bad input."""

import dataclasses
import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emdjax import configs
from emdjax import perf
from emdjax.eval import runs
from emdjax.model import emd
from emdjax.train import checkpoint, trainer
from emdjax.train import config as train_config
from emdjax.train import losses as losses_lib

from conftest import TINY_MODEL as TINY


class Batch(NamedTuple):
  s_before: jax.Array
  action: jax.Array
  s_after: jax.Array


def sheet_sample(sheet, key, batch=16):
  """A 3x3 sheet at a random place, moved by one voxel in x/y (periodic)."""
  k_pos, k_move = jax.random.split(key)
  pos = jax.random.randint(k_pos, (batch, 2), 0, 8)
  move = jax.random.randint(k_move, (batch, 2), -1, 2)
  roll = jax.vmap(lambda s, d: jnp.roll(s, (d[0], d[1]), axis=(0, 1)), in_axes=(None, 0))
  before = roll(sheet, pos)
  after = jax.vmap(lambda s, d: jnp.roll(s, (d[0], d[1]), axis=(0, 1)))(before, move)
  action = jnp.concatenate([pos / 8.0, pos / 8.0, move.astype(jnp.float32)], axis=1)
  return Batch(before, action, after)


def moved_sheet_sample(sheet, key, batch=16):
  """The sheet at its place, moved by one voxel: a task a tiny model learns quickly."""
  move = jax.random.randint(key, (batch, 2), -1, 2)
  after = jax.vmap(lambda d: jnp.roll(sheet, (d[0], d[1]), axis=(0, 1)))(move)
  action = jnp.concatenate([jnp.zeros((batch, 4)), move.astype(jnp.float32)], axis=1)
  return Batch(jnp.broadcast_to(sheet, after.shape), action, after)


SHEET = jnp.zeros((8, 8, 4)).at[:3, :3, 0].set(1.0)
VAL = sheet_sample(SHEET, jax.random.key(123), 40)


def _experiment(name="C4", **train):
  e = configs.experiment(name)
  base = dict(num_steps=20, eval_every=10, log_every=10, checkpoint_every=10,
              learning_rate=1e-3, patience=2)
  return dataclasses.replace(e, model=TINY, train=dataclasses.replace(e.train, **{**base, **train}))


@pytest.mark.slow
def test_tiny_model_learns(tmp_path):
  e = _experiment(num_steps=200, eval_every=100, log_every=50, checkpoint_every=200,
                  learning_rate=3e-3)
  val = moved_sheet_sample(SHEET, jax.random.key(5), 40)
  start = float(trainer.make_evaluate(TINY, 20)(trainer.init_state(TINY, e.train).params, val))
  summary = trainer.train(e, moved_sheet_sample, SHEET, val, str(tmp_path), progress=False)
  assert summary["step"] == 200
  # Measured: 0.0352 -> 0.0186 (the all-zero output scores 0.0352).
  assert summary["best_val_loss_s"] < 0.7 * start, (start, summary)
  records = [json.loads(l) for l in open(tmp_path / "metrics.jsonl")]
  assert [r["step"] for r in records if "val_loss_s" in r] == [100, 200]
  assert os.path.getsize(tmp_path / "curves.png") > 1000
  params, meta = checkpoint.load_params(str(tmp_path))
  emd.check_params(params, TINY)
  assert meta["step"] == summary["best_step"] and meta["experiment"] == "C4"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["C4", "C6"])
def test_resume_equals_uninterrupted(tmp_path, name):
  full = _experiment(name, num_steps=20)
  trainer.train(full, sheet_sample, SHEET, VAL, str(tmp_path / "a"), progress=False)
  half = _experiment(name, num_steps=10)
  trainer.train(half, sheet_sample, SHEET, VAL, str(tmp_path / "b"), progress=False)
  # Resumed with another grouping of steps into calls: the numbers must not change.
  resumed = _experiment(name, num_steps=20)
  trainer.train(resumed, sheet_sample, SHEET, VAL, str(tmp_path / "b"), progress=False,
                perf=perf.resolve(steps_per_call=5))
  pa, ma = checkpoint.load_params(str(tmp_path / "a"), "last")
  pb, mb = checkpoint.load_params(str(tmp_path / "b"), "last")
  jax.tree.map(np.testing.assert_array_equal, pa, pb)
  for key in ("step", "learning_rate", "plateau", "best_val_loss_s", "best_step"):
    assert ma[key] == mb[key], key
  strip = lambda p: [{k: v for k, v in json.loads(l).items() if k != "steps_per_s"}
                     for l in open(p / "metrics.jsonl")]
  assert strip(tmp_path / "a") == strip(tmp_path / "b")


def test_plateau_halves_learning_rate(tmp_path):
  # A validation set the model cannot fit keeps val loss from improving... not
  # reliably; instead a huge learning rate makes every evaluation worse than the first.
  e = _experiment("C5", num_steps=40, eval_every=5, log_every=5, checkpoint_every=40,
                  learning_rate=0.3, patience=2)
  trainer.train(e, sheet_sample, SHEET, VAL, str(tmp_path), progress=False)
  evals = [json.loads(l) for l in open(tmp_path / "metrics.jsonl")]
  evals = [r for r in evals if "val_loss_s" in r]
  lrs = [r["learning_rate"] for r in evals]
  # Whenever two evaluations in a row fail to improve on the best so far (the running
  # minimum of the logged validation losses), the rate halves.
  streak, lr, best = 0, 0.3, np.inf
  for r in evals:
    if r["val_loss_s"] < best:
      best, streak = r["val_loss_s"], 0
    else:
      streak += 1
      if streak == 2:
        lr, streak = lr / 2, 0
    assert r["best_val_loss_s"] == best
    np.testing.assert_allclose(r["learning_rate"], lr, rtol=1e-6)
  assert min(lrs) < 0.3


@pytest.mark.slow
def test_other_configuration_in_workdir_is_an_error(tmp_path):
  trainer.train(_experiment(num_steps=10), sheet_sample, SHEET, VAL, str(tmp_path),
                progress=False)
  other = dataclasses.replace(_experiment(num_steps=20),
                              model=dataclasses.replace(TINY, m_layers=4))
  with pytest.raises(ValueError, match="model.m_layers"):
    trainer.train(other, sheet_sample, SHEET, VAL, str(tmp_path), progress=False)
  with pytest.raises(ValueError, match="train.losses"):
    trainer.train(_experiment("C5", num_steps=20), sheet_sample, SHEET, VAL, str(tmp_path),
                  progress=False)


def test_nan_stops_cleanly_keeping_last_checkpoint(tmp_path):
  trainer.train(_experiment(num_steps=10), sheet_sample, SHEET, VAL, str(tmp_path),
                progress=False)
  with pytest.raises(trainer.TrainingDiverged, match="non-finite at step 11"):
    trainer.train(_experiment(num_steps=20), sheet_sample, SHEET * jnp.nan, VAL,
                  str(tmp_path), progress=False)
  assert checkpoint.steps(str(tmp_path), "last") == [10]


def test_train_step_jit_compiles_once_and_lr_change_does_not_retrace():
  e = _experiment()
  step = trainer.make_train_step(TINY, e.train)
  state = trainer.init_state(TINY, e.train)
  state, losses = step(state, sheet_sample(SHEET, jax.random.key(0)))
  state = trainer.set_learning_rate(state, 5e-4)
  state, losses = step(state, sheet_sample(SHEET, jax.random.key(1)))
  assert step._cache_size() == 1
  assert int(state.step) == 2 and trainer.learning_rate(state) == pytest.approx(5e-4)
  assert set(losses) == {"loss_s", "loss_c"}


def test_sgd_optimizer_for_c7():
  e = _experiment("C7")
  state = trainer.init_state(TINY, e.train)
  assert trainer.learning_rate(state) == pytest.approx(1e-3)
  params = jax.tree.map(np.asarray, state.params)  # the step donates its input
  batch = sheet_sample(SHEET, jax.random.key(0))
  step = trainer.make_train_step(TINY, e.train)
  new, _ = step(state, batch)
  assert int(new.step) == 1

  # SGD on the batch-mean losses: E and D descend loss_s, M descends loss_s + loss_c.
  def mean_loss(fn):
    return lambda p: jnp.mean(jax.vmap(lambda s, a, t: fn(p, s, a, t, TINY))(
        batch.s_before, batch.action, batch.s_after))
  g_s = jax.jit(jax.grad(mean_loss(losses_lib.loss_s)))(params)
  g_c = jax.jit(jax.grad(mean_loss(losses_lib.loss_c)))(params)
  for module in ("encoder", "manipulator", "decoder"):
    grad = g_s[module]
    if module == "manipulator":
      grad = jax.tree.map(jnp.add, grad, g_c[module])
    want = jax.tree.map(lambda p, g: p - 1e-3 * g, params[module], grad)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8),
                 new.params[module], want)
  # The step moved the parameters by more than float rounding, and not by signs
  # (the Manhattan rule moves every leaf by exactly the learning rate).
  moved = np.concatenate([np.abs(np.ravel(a) - np.ravel(b)) for a, b in zip(
      jax.tree.leaves(new.params), jax.tree.leaves(params))])
  assert moved.max() > 1e-6 and not np.allclose(moved[moved > 0], 1e-3)


@pytest.mark.slow
def test_time_limit_stops_cleanly_and_resumes(tmp_path):
  # A zero time limit stops after the first call: validated, checkpointed, resumable.
  e = _experiment(num_steps=20, eval_every=20, checkpoint_every=20)
  summary = trainer.train(e, sheet_sample, SHEET, VAL, str(tmp_path), progress=False,
                          time_limit_s=0.0)
  assert summary["stopped_early"] and summary["step"] == 10
  _, meta = checkpoint.load_params(str(tmp_path), "last")
  assert meta["step"] == 10 and meta["best_step"] == 10
  summary = trainer.train(e, sheet_sample, SHEET, VAL, str(tmp_path), progress=False)
  assert summary["step"] == 20 and not summary["stopped_early"]


@pytest.mark.slow
def test_sample_ahead_draws_the_same_batches_and_numbers():
  # 7 steps in blocks of 3 (two blocks and a remainder of one) against sampling
  # inside each step: the same keys, so the same batches, losses and parameters.
  e = _experiment(num_steps=7)
  state0 = trainer.init_state(e.model, e.train)
  out = {}
  for ahead in (0, 3):
    run = trainer.make_train_steps(e.model, e.train, sheet_sample, 7,
                                   perf=perf.resolve(sample_ahead=ahead))
    state = jax.tree.map(jnp.copy, state0)
    out[ahead] = run(state, SHEET)
  (s0, l0), (s3, l3) = out[0], out[3]
  assert int(s3.step) == 7 and l3["loss_s"].shape == (7,)
  np.testing.assert_allclose(l3["loss_s"], l0["loss_s"], rtol=1e-6, atol=1e-7)
  jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=0, atol=1e-6),
               s0.params, s3.params)
  keys = jax.vmap(trainer.rng.step_key, in_axes=(None, 0))(
      trainer.rng.stream(e.train.seed, "augment"), jnp.arange(7))
  ahead = jax.vmap(sheet_sample, in_axes=(None, 0))(SHEET, keys)
  for t in range(7):
    one = sheet_sample(SHEET, trainer.rng.step_key(
        trainer.rng.stream(e.train.seed, "augment"), t))
    jax.tree.map(lambda a, b, t=t: np.testing.assert_array_equal(a[t], b), ahead, one)
  with pytest.raises(ValueError, match="PerfConfig.sample_ahead"):
    perf.resolve(sample_ahead=-1)


def _seven_steps(e, state0, *variants):
  """``(state, losses)`` after 7 steps of sheet batches from ``state0`` (copied), once
  per variant (``perf.resolve`` overrides)."""
  out = []
  for fields in variants:
    run = trainer.make_train_steps(e.model, e.train, sheet_sample, 7,
                                   perf=perf.resolve(**fields))
    out.append(run(jax.tree.map(jnp.copy, state0), SHEET))
  return out


@pytest.mark.parametrize("name,ahead", [
    ("C4", 0), pytest.param("C4", 3, marks=pytest.mark.slow),
    pytest.param("C6", 0, marks=pytest.mark.slow), pytest.param("C7", 3, marks=pytest.mark.slow)])
def test_flat_params_give_the_same_numbers(name, ahead):
  # The steps carry one flat parameter vector: the same losses and parameters,
  # returned as the usual tree; bit for bit with the Manhattan rules (sign updates),
  # to the last bit with C7's SGD (p - lr g may round differently when fused). M's
  # biases kept apart (fold_biases False; folded: the next test).
  e = _experiment(name, num_steps=7)
  state0 = trainer.init_state(e.model, e.train)
  (s0, l0), (s1, l1) = _seven_steps(
      e, state0, dict(flat_params=False, fold_biases=False, sample_ahead=ahead),
      dict(flat_params=True, fold_biases=False, sample_ahead=ahead))
  assert jax.tree.structure(s1) == jax.tree.structure(s0) and int(s1.step) == 7
  same = (np.testing.assert_array_equal if e.train.optimizer == "manhattan" else
          lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9))
  jax.tree.map(same, l1, l0)
  jax.tree.map(same, s1.params, s0.params)
  assert not np.array_equal(s1.params["manipulator"]["state_1"]["kernel"],
                            state0.params["manipulator"]["state_1"]["kernel"])
  momentum = trainer.TrainState(state0.step, state0.params,
                                (jax.tree.map(jnp.zeros_like, state0.params),))
  run = trainer.make_train_steps(e.model, e.train, sheet_sample, 7,
                                 perf=perf.resolve(flat_params=True))
  with pytest.raises(ValueError, match="flat_params"):
    run(momentum, SHEET)
  with pytest.raises(ValueError, match="PerfConfig.flat_params"):
    perf.resolve(flat_params="yes")


@pytest.mark.parametrize("every,fold", [(True, False), (False, False), (True, True),
                                        (False, True)])
def test_flat_params_carry_m_stacked_padded_out_by_in_and_view_it_back(every, fold):
  # flatten_params: M's transition k is carried as one [out, K] block, [state_k |
  # action_k | zeros] with K a multiple of emd.K_ALIGN (as the GEMMs read it), beside
  # one vector of everything else (E and D as ravel_pytree lays them, then M's
  # biases). With fold_biases the bias is the row after action_k and the vector
  # holds no M bias. The views give the step's stacked form and the parameter tree
  # back exactly. Without action_every_layer (C0) M reads the action only at its
  # first transition.
  e = _experiment(num_steps=1)
  e = dataclasses.replace(e, model=dataclasses.replace(e.model, action_every_layer=every))
  params = trainer.init_state(e.model, e.train).params
  m = params["manipulator"]
  # Nonzero biases (init gives zeros), so a misplaced row would show.
  m = {name: {**layer, **({"bias": jnp.linspace(0.1, 0.2, layer["bias"].size)}
                          if "bias" in layer else {})} for name, layer in m.items()}
  params = {**params, "manipulator": m}
  flat = trainer.flatten_params(params, fold_biases=fold)
  transitions = []
  for k in range(e.model.m_layers - 1):
    rows = [m[f"state_{k}"]["kernel"]]
    if f"action_{k}" in m:
      rows.append(m[f"action_{k}"]["kernel"])
    if fold:
      rows.append(m[f"state_{k}"]["bias"][None])
    kernel = np.concatenate(rows)
    assert (k == 0 or every) == (f"action_{k}" in m)
    size = e.model.latent_size
    assert kernel.shape[0] == (size if k == 0 else 2 * size) + (
        e.model.action_size if f"action_{k}" in m else 0) + fold
    pad = -kernel.shape[0] % emd.K_ALIGN
    kernel = np.concatenate([kernel, np.zeros((pad, kernel.shape[1]), np.float32)])
    transitions.append((kernel, None if fold else m[f"state_{k}"]["bias"]))
  pieces = [np.ravel(x) for x in jax.tree.leaves(params["decoder"])]
  pieces += [np.ravel(x) for x in jax.tree.leaves(params["encoder"])]
  pieces += [np.ravel(b) for _, b in transitions if b is not None]
  vector, kernels = flat.carry
  np.testing.assert_array_equal(vector, np.concatenate(pieces))
  assert len(kernels) == len(transitions)
  for got, (kernel, _) in zip(kernels, transitions):
    np.testing.assert_array_equal(got, kernel.T)
  step = flat.to_step(flat.carry)
  assert jax.tree.structure(step) == jax.tree.structure(
      {**params, "manipulator": {emd.PREPARED: tuple(transitions)}})
  jax.tree.map(np.testing.assert_array_equal, step["manipulator"][emd.PREPARED],
               tuple(transitions))
  jax.tree.map(np.testing.assert_array_equal, flat.from_step(step), flat.carry)
  back = flat.to_params(flat.carry)
  assert jax.tree.structure(back) == jax.tree.structure(params)
  jax.tree.map(np.testing.assert_array_equal, back, params)
  # The stacked form is a model parameter form: M computes the same function from it.
  latent = jnp.linspace(-1, 1, e.model.latent_size)
  action = jnp.linspace(-0.5, 0.5, e.model.action_size)
  np.testing.assert_allclose(emd.manipulate(step, latent, action, e.model),
                             emd.manipulate(params, latent, action, e.model), atol=1e-6)


@pytest.mark.slow
def test_fold_biases_gives_the_same_gradients_and_close_training():
  # M's biases folded into its stacked kernels: each bias gradient is that row of
  # the kernel's gradient, the same numbers up to float summation order; 7 steps of
  # C4 on the folded flat carry stay next to the tree's.
  e = _experiment("C4", num_steps=7)
  state0 = trainer.init_state(e.model, e.train)
  params = state0.params
  m = {name: {**layer, **({"bias": 0.01 * jnp.cos(jnp.arange(layer["bias"].size))}
                          if "bias" in layer else {})}
       for name, layer in params["manipulator"].items()}
  params = {**params, "manipulator": m}
  batch = sheet_sample(SHEET, jax.random.key(5))
  names = losses_lib.loss_names(e.train)
  want_l, want_g = losses_lib.loss_grads(params, batch, e.model, names)
  flat = trainer.flatten_params(params, fold_biases=True)
  got_l, got_g = losses_lib.loss_grads(flat.to_step(flat.carry), batch, e.model, names)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5), got_l, want_l)
  for got, want in zip(got_g, want_g):
    got = flat.to_params(flat.from_step(got))
    scale = max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(want))
    assert float(jnp.max(jnp.abs(want["manipulator"]["state_1"]["bias"]))) > 0
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * scale),
                 got, want)
  (s0, l0), (s1, l1) = _seven_steps(e, state0, dict(flat_params=False),
                                    dict(flat_params=True, fold_biases=True))
  np.testing.assert_allclose(l1["loss_s"], l0["loss_s"], rtol=1e-4)
  # A Manhattan step moves each number by 0 or +-lr: ties broken otherwise by rounding
  # may differ by a step or two; most numbers are equal.
  lr = e.train.learning_rate
  for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s0.params)):
    np.testing.assert_allclose(a, b, rtol=0, atol=2 * 7 * lr)
  m1, m0 = s1.params["manipulator"], s0.params["manipulator"]
  assert not np.array_equal(m0["state_1"]["bias"], state0.params["manipulator"]["state_1"]["bias"])
  assert np.mean(np.asarray(m1["state_1"]["bias"]) == np.asarray(m0["state_1"]["bias"])) > 0.9


def test_resume_check_reads_fields_missing_from_a_stored_config_as_defaults():
  # A checkpoint written before ModelConfig.compute_dtype existed was made with the
  # default (float32): resuming it with the default is fine, with bfloat16 it is not.
  e = configs.experiment("C4")
  current = trainer.config_dict(e)
  stored = trainer.config_dict(e)
  del stored["model"]["compute_dtype"]
  trainer.check_resumable(stored, current, "wd")
  bf16 = trainer.config_dict(dataclasses.replace(
      e, model=dataclasses.replace(e.model, compute_dtype="bfloat16")))
  with pytest.raises(ValueError, match="model.compute_dtype: checkpoint 'float32'"):
    trainer.check_resumable(stored, bf16, "wd")


# Stored speed-only fields at two settings each (what older runs and the shipped
# model's meta.json name): dropped on read, whatever their value.
STORED_SPEED_FIELDS = [
    dict(model=dict(conv_impl="xla"),
         train=dict(merge_pullbacks=True, scan_unroll=1, steps_per_call=100,
                    eval_batch_size=64, sample_ahead=0, flat_params="auto", fold_biases=True),
         plan=dict(check_every=1, grad_mode="reverse")),
    dict(model=dict(conv_impl="gemm"),
         train=dict(merge_pullbacks=False, scan_unroll=4, steps_per_call=7,
                    eval_batch_size=3, sample_ahead=200, flat_params=False,
                    fold_biases=False),
         plan=dict(check_every=10, grad_mode="forward")),
]


@pytest.mark.parametrize("old", STORED_SPEED_FIELDS)
def test_stored_speed_only_fields_are_read(old):
  # A stored section may name fields its config class lacks (speed switches): dropped
  # on read, for resuming and for loading; a field that changes the numbers still
  # refuses the resume.
  e = configs.experiment("C4")
  stored = trainer.config_dict(e)
  for section, fields in old.items():
    stored[section].update(fields)
  for section in ("model", "train", "plan"):
    assert set(train_config.SPEED_ONLY_STORED_FIELDS[section]) <= set(stored[section])
  trainer.check_resumable(stored, trainer.config_dict(e), "wd")
  assert runs.experiment_from_dict(stored) == e
  assert checkpoint.model_config_from_dict(stored["model"]) == e.model
  lr = dataclasses.replace(e, train=dataclasses.replace(e.train, learning_rate=1e-4))
  with pytest.raises(ValueError, match="train.learning_rate") as err:
    trainer.check_resumable(stored, trainer.config_dict(lr), "wd")
  assert not any(f in str(err.value) for fields in old.values() for f in fields)
  assert train_config.drop_speed_only("augment", {"candidate_search": "all", "x": 1}) == {
      "x": 1}


def test_perf_resolve_per_platform_and_bad_values():
  defaults = dict(fold_biases=True, steps_per_call=100, eval_batch_size=64, sample_ahead=0,
                  check_every=1, grad_mode="reverse")
  assert perf.resolve("cpu") == perf.PerfConfig(flat_params=False, candidate_search="loop",
                                                **defaults)
  for platform in ("gpu", "cuda", "rocm", "tpu"):
    assert perf.resolve(platform) == perf.PerfConfig(flat_params=True,
                                                     candidate_search="all", **defaults)
  assert perf.resolve() == perf.resolve(jax.default_backend())
  assert perf.resolve("cpu", check_every=4, flat_params=True).check_every == 4
  with pytest.raises(ValueError, match="unknown PerfConfig fields \\['conv_impl'\\]"):
    perf.resolve(conv_impl="gemm")
  for field, bad in (("flat_params", "auto"), ("fold_biases", None), ("steps_per_call", 0),
                     ("eval_batch_size", 1.5), ("sample_ahead", -1),
                     ("candidate_search", "auto"), ("check_every", 0),
                     ("grad_mode", "backward")):
    with pytest.raises(ValueError, match=f"PerfConfig.{field}"):
      perf.resolve(**{field: bad})
  with pytest.raises(ValueError, match="perf must be a PerfConfig"):
    perf.or_resolve({"flat_params": True})

