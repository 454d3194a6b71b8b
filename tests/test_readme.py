"""The README's API example runs and says what it claims."""

import pathlib
import re

import torch


def test_readme_example_runs():
    text = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, re.S)
    assert code, "README has no python example"
    env: dict = {}
    exec(compile(code[0], "README.md", "exec"), env)
    # the box (0.1 x 0.06 m) at x = -0.2 lies wholly outside the 0.24 m goal square
    torch.testing.assert_close(env["h_goal"][0].detach(), torch.tensor(0.006), rtol=0.02, atol=0)
    assert env["q_box"].grad.abs().sum() > 0
    assert env["posed"].shape == (64, 140, 140)
