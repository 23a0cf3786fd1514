"""The README's "From your own JAX code" block runs as written (full C4, on the CPU)."""

import contextlib
import io
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _block(title: str) -> str:
  with open(os.path.join(ROOT, "README.md")) as f:
    text = f.read()
  section = text.split(f"## {title}", 1)[1].split("\n## ", 1)[0]
  blocks = re.findall(r"```python\n(.*?)```", section, re.S)
  assert len(blocks) == 1, f"README section {title!r} should hold one python block"
  return blocks[0]


@pytest.mark.slow
def test_readme_jax_block_runs_and_prints_a_plan():
  out = io.StringIO()
  with contextlib.redirect_stdout(out):
    exec(compile(_block("From your own JAX code"), "README.md", "exec"), {})  # pylint: disable=exec-used
  first, second = out.getvalue().strip().splitlines()
  shape, loss, iterations = first.split(") ")[0] + ")", *first.split(") ")[1].split()
  assert shape == "(2, 6)"
  assert float(loss) >= 0 and 1 <= int(iterations) <= 100
  error, grad_shape = second.split(" ", 1)
  assert 0 <= float(error) <= 1 and grad_shape == "(2, 6)"
