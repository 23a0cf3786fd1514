"""Every launcher refuses bad flags, missing inputs and existing outputs up front.

A refusal is one line on stderr (``<launcher>: error: <reason>``), exit status 2, no
traceback, nothing on stdout and nothing written: it comes before any simulation,
training or compiling, so it is also quick.

The launchers run as ``__main__`` with the case's argv, each in its own process
forked from one that has imported JAX and the library once (no JAX backend started),
so a case costs the launcher's own checks rather than Python's imports; the cases of
the issue's examples also run as plain subprocesses.
"""

import json
import os
import subprocess
import sys
import time

import pytest

from conftest import ROOT, run_launcher

# Checking flags and inputs takes well under a second; compiling or training first
# would take far longer than this.
REFUSAL_S = 10

_FORK_RUNNER = r"""
import json, os, runpy, sys, time
import jax, matplotlib, mujoco, orbax.checkpoint, tqdm  # the launchers' heavy imports
import emdjax.eval.reports, emdjax.eval.render, emdjax.sim.generate, emdjax.train.trainer
results = []
for case in json.load(sys.stdin):
  out, err = case["stdout"], case["stderr"]
  t0 = time.perf_counter()
  pid = os.fork()
  if pid == 0:
    os.dup2(os.open(out, os.O_WRONLY | os.O_CREAT), 1)
    os.dup2(os.open(err, os.O_WRONLY | os.O_CREAT), 2)
    sys.argv = [case["script"], *case["args"]]
    code = 0
    try:
      runpy.run_path(case["script"], run_name="__main__")
    except SystemExit as e:
      code = e.code if isinstance(e.code, int) else 1
    except BaseException:
      import traceback
      traceback.print_exc()
      code = 1
    sys.stdout.flush(); sys.stderr.flush()
    os._exit(code)
  _, status = os.waitpid(pid, 0)
  results.append({"returncode": os.waitstatus_to_exitcode(status),
                  "seconds": time.perf_counter() - t0})
json.dump(results, sys.stdout)
"""

MISSING = "/nonexistent/emdjax"


# (launcher, flags, words of the one-line reason); {data} is a complete dataset,
# {run} a trained run, {out} a directory holding the launcher's outputs already,
# {new} a path that does not exist yet.
CASES = [
    ("train.py", ["--data={missing}", "--workdir={new}"], "no dataset at"),
    ("train.py", ["--config=C9", "--data={data}", "--workdir={new}"],
     "unknown configuration 'C9'"),
    ("train.py", ["--features=4,x", "--data={data}", "--workdir={new}"],
     "--features must be comma-separated integers"),
    ("train.py", ["--batch_size=0", "--data={data}", "--workdir={new}"],
     "AugmentConfig.batch_size must be an integer >= 1"),
    ("train.py", ["--num_steps=0", "--data={data}", "--workdir={new}"],
     "TrainConfig.num_steps must be an integer >= 1"),
    ("train.py", ["--data={data}"], "Flag --workdir must have a value"),
    ("train.py", ["--data={data}", "--workdir={last}"], "is of another configuration"),
    ("generate_data.py", ["--out={new}", "--grid=2"], "SimConfig.grid must be an integer >= 3"),
    ("generate_data.py", ["--out={new}", "--batch_size=0"], "--batch_size must be >= 1"),
    ("generate_data.py", ["--out={data}", "--grid=5"], "holds a different dataset"),
    ("view_plan.py", ["--data={missing}", "--run={missing}", "--kind=9-9"],
     "--kind must be one of Table 4's types"),
    ("view_plan.py", ["--data={data}", "--run={run}", "--video=x.avi"],
     "--video must end in .gif or .mp4"),
    ("view_plan.py", ["--data={data}", "--run={missing}"], "no training run at"),
    ("view_plan.py", ["--data={data}", "--run={run}", "--split=dev"], "split must be one of"),
    ("evaluate_prediction.py", ["--data={data}", "--runs={run}", "--out={out}"],
     "refusing to overwrite"),
    ("evaluate_prediction.py", ["--data={data}", "--runs={missing}", "--out={new}"],
     "no training run at"),
    ("evaluate_prediction.py", ["--data={missing}", "--runs={run}", "--out={new}"],
     "no dataset at"),
    ("evaluate_planning.py", ["--data={data}", "--runs={run}", "--plan_budget=3by4",
                              "--out={new}"], "got '3by4'"),
    ("evaluate_planning.py", ["--data={data}", "--runs={run}", "--planners=greedy",
                              "--out={new}"], "--planners: ['greedy']"),
    ("evaluate_planning.py", ["--data={data}", "--runs={run}", "--out={out}"],
     "refusing to overwrite"),
    ("evaluate_planning.py", ["--data={data}", "--runs={missing}", "--out={new}"],
     "no training run at"),
    ("ablation.py", ["--data={data}", "--configs=C4,C9", "--out={new}", "--workdir={new}"],
     "unknown configuration 'C9'"),
    ("ablation.py", ["--data={data}", "--num_steps=0", "--out={new}", "--workdir={new}"],
     "TrainConfig.num_steps must be an integer >= 1"),
    ("ablation.py", ["--data={data}", "--out={out}", "--workdir={new}"], "refusing to overwrite"),
    ("ablation.py", ["--data={missing}", "--out={new}", "--workdir={new}"], "no dataset at"),
    ("compare_planners.py", ["--data={data}", "--runs={run}", "--kinds=4-0", "--out={new}"],
     "are not Table 4 types"),
    ("compare_planners.py", ["--data={data}", "--runs={run}", "--planners=greedy",
                             "--out={new}"], "--planners: ['greedy']"),
    ("compare_planners.py", ["--data={data}", "--runs={run}", "--out={out}"],
     "refusing to overwrite"),
    ("compare_planners.py", ["--data={data}", "--runs={missing}", "--out={new}"],
     "no training run at"),
    ("region_goal.py", ["--data={data}", "--runs={run}", "--regions=middle", "--out={new}"],
     "--regions: ['middle']"),
    ("region_goal.py", ["--data={data}", "--runs={run}", "--out={out}"],
     "refusing to overwrite"),
    ("region_goal.py", ["--data={data}", "--runs={missing}", "--out={new}"],
     "no training run at"),
    ("search_budget.py", ["--data={data}", "--run={run}", "--budgets=10x6,ten", "--out={new}"],
     "got 'ten'"),
    ("search_budget.py", ["--data={data}", "--run={run}", "--out={out}"],
     "refusing to overwrite"),
    ("search_budget.py", ["--data={data}", "--run={missing}", "--out={new}"],
     "no training run at"),
    ("solver_fidelity.py", ["--data={data}", "--budgets=20", "--out={new}"], "CG:line-search"),
    ("solver_fidelity.py", ["--data={data}", "--num=1000", "--out={new}"], "num must be in"),
    ("solver_fidelity.py", ["--data={data}", "--out={out}"], "refusing to overwrite"),
    ("solver_fidelity.py", ["--data={missing}", "--out={new}"], "no dataset at"),
    ("benchmark.py", ["--task=fly"], "--task must be one of"),
    ("benchmark.py", ["--task=plan", "--features=a"], "--features must be comma-separated"),
    ("benchmark.py", ["--task=sim", "--out={out}/bench.json"], "refusing to overwrite"),
    ("benchmark.py", ["--task=sim", "--start_data={missing}"], "no dataset at"),
    ("benchmark.py", ["--task=plan", "--workdir={missing}"], "no training run at"),
    ("scaling.py", ["--counts=0"], "--counts values must be >= 1"),
    ("scaling.py", ["--out={out}/bench.json"], "refusing to overwrite"),
    ("compare_rows.py", ["--a={missing}", "--a_row=C4", "--b_row=C4", "--out={new}"],
     "cannot read a Table 4 JSON"),
    ("pack_dataset.py", ["--src={missing}", "--dst={new}"], "no dataset at"),
    ("pack_dataset.py", ["--src={data}", "--dst={out}"], "refusing to overwrite"),
    ("pack_dataset.py", ["--src={data}", "--dst={new}", "--max_file_mb=0"],
     "--max_file_mb must be > 0"),
    ("cloth_study.py", ["--setting=dampng=0.1", "--out={new}"],
     "a setting is 'default' or field=value pairs"),
    ("cloth_study.py", ["--out={out}"], "refusing to overwrite"),
    ("common_folds.py", ["--run={run}", "--data={data}", "--folds=half_z", "--out={new}"],
     "unknown folds ['half_z']; known folds: half_x"),
    ("common_folds.py", ["--run={missing}", "--data={data}", "--out={new}"],
     "no validation-best checkpoint"),
    ("common_folds.py", ["--run={run}", "--data={data}", "--planners=irprop", "--out={new}"],
     "known planners: latent, voxel"),
    ("common_folds.py", ["--pretrained=C4-small", "--models_dir={missing}", "--out={new}"],
     "C4-small/meta.json"),
    ("common_folds.py", ["--run={run}", "--out={new}"], "--run needs --data"),
    ("common_folds.py", ["--run={run}", "--data={data}", "--out={out}"],
     "refusing to overwrite"),
    ("export_pretrained.py", ["--run={missing}", "--data={data}", "--train_command=x",
                              "--train_device=cpu", "--out={new}"],
     "no validation-best checkpoint"),
    ("export_pretrained.py", ["--run={run}", "--data={data}", "--train_command=x",
                              "--train_device=cpu", "--folds=half_z", "--out={new}"],
     "unknown folds ['half_z']"),
    ("quickstart.py", ["--grid=2", "--out={new}"], "SimConfig.grid must be an integer >= 3"),
    ("quickstart.py", ["--sequences=4,4", "--out={new}"], "--sequences must be three counts"),
]

OUTPUTS = {
    "evaluate_prediction.py": ["table3.md"], "evaluate_planning.py": ["table4.json"],
    "ablation.py": ["table4_times.csv"], "compare_planners.py": ["compare_planners.csv"],
    "region_goal.py": ["region_goal.png"], "search_budget.py": ["search_budget.md"],
    "solver_fidelity.py": ["solver_fidelity.json"], "benchmark.py": ["bench.json"],
    "scaling.py": ["bench.json"], "pack_dataset.py": ["part.bin"],
    "cloth_study.py": ["cloth_study.md"], "common_folds.py": ["common_folds.md"],
}


def _case_paths(base, script):
  """``(out, new)`` of a case: ``out`` holding empty files named as the launcher's
  outputs (which it must keep), ``new`` a path that must not come to exist."""
  out = base / "out"
  out.mkdir()
  for name in OUTPUTS.get(script, []):
    (out / name).write_text("")
  return out, base / "new"


def _snapshot(out):
  return {p.name: p.stat().st_mtime_ns for p in out.iterdir()}


def _run_with_last_checkpoint(run, root):
  """A workdir whose resumable ("last") checkpoint holds ``run``'s tiny C4: training
  another configuration there must be refused."""
  from emdjax.eval import runs  # pylint: disable=g-import-not-at-top
  from emdjax.train import checkpoint, trainer  # pylint: disable=g-import-not-at-top
  exp, params, _ = runs.load_run(run, "best")
  checkpoint.save(str(root), "last", 0, {"params": params},
                  {"experiment": exp.name, "config": trainer.config_dict(exp), "seed": 0,
                   "step": 0})
  return root


@pytest.fixture(scope="module")
def refusals(flat_data, tiny_run, tmp_path_factory):
  """Every case run once (forked, see the module docstring): its exit status, stdout,
  stderr, seconds, and whether it left its paths as they were."""
  last = str(_run_with_last_checkpoint(tiny_run, tmp_path_factory.mktemp("last")))
  cases, paths = [], []
  for k, (script, flags, _) in enumerate(CASES):
    base = tmp_path_factory.mktemp(f"refusal{k}")
    out, new = _case_paths(base, script)
    paths.append((out, new, _snapshot(out)))
    cases.append({"script": os.path.join(ROOT, "experiments", script),
                  "args": [f.format(data=flat_data, run=tiny_run, out=out, new=new,
                                    missing=MISSING, last=last) for f in flags],
                  "stdout": str(base / "stdout"), "stderr": str(base / "stderr")})
  proc = subprocess.run([sys.executable, "-c", _FORK_RUNNER], input=json.dumps(cases),
                        cwd=ROOT, capture_output=True, text=True, timeout=1800,
                        env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert proc.returncode == 0, proc.stderr[-3000:]
  results = json.loads(proc.stdout)
  for r, case, (out, new, before) in zip(results, cases, paths):
    r["stdout"] = open(case["stdout"]).read()
    r["stderr"] = open(case["stderr"]).read()
    r["untouched"] = not new.exists() and _snapshot(out) == before
  return results


def _check_refusal(proc_returncode, stdout, stderr, script, reason):
  assert proc_returncode == 2, (proc_returncode, stdout[-2000:], stderr[-2000:])
  lines = stderr.strip().splitlines()
  assert len(lines) == 1, stderr
  assert lines[0].startswith(f"{script}: error: ") and reason in lines[0], lines[0]
  assert stdout == ""


@pytest.mark.parametrize("k", range(len(CASES)),
                         ids=[f"{c[0][:-3]}-{k}" for k, c in enumerate(CASES)])
def test_refusal_is_one_line_before_any_work(refusals, k):
  script, _, reason = CASES[k]
  r = refusals[k]
  _check_refusal(r["returncode"], r["stdout"], r["stderr"], script, reason)
  assert r["untouched"]  # no output directory, workdir or dataset was started
  assert r["seconds"] < REFUSAL_S, r["seconds"]


@pytest.mark.parametrize("script,flags,reason", [
    ("train.py", ["--data=/missing", "--workdir={new}"], "no dataset at '/missing'"),
    ("generate_data.py", ["--out={new}", "--grid=2"], "SimConfig.grid must be an integer >= 3"),
    ("view_plan.py", ["--data=/missing", "--run=/missing", "--kind=9-9"],
     "--kind must be one of Table 4's types")])
def test_refusal_as_typed(script, flags, reason, tmp_path):
  _, new = _case_paths(tmp_path, script)
  proc = run_launcher(script, *[f.format(new=new) for f in flags], check=False)
  _check_refusal(proc.returncode, proc.stdout, proc.stderr, script, reason)
  assert not new.exists()
