"""The README's transforms example and the transforms' docstring examples run and print what they say."""

import doctest
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = ["transforms.sigma_points", "transforms.blind_spot", "transforms.history", "transforms.kalman",
           "transforms.noise", "hostsync"]


@pytest.mark.parametrize("name", MODULES)
def test_transform_docstring_examples(name):
    mod = importlib.import_module(f"siglona.{name}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0


def test_readme_transforms_example_runs(capsys):
    text = (ROOT / "README.md").read_text()
    section = text.split("## The transforms in your own project", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    exec(compile(code, "README.md", "exec"), {"__name__": "readme_example"})
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "torch.Size([4, 20, 5, 21]) torch.Size([4, 20, 10, 21])"
    mu = [float(v) for v in re.findall(r"-?\d+\.\d+(?:e[-+]\d+)?", out[1])]
    # the ball (radius 5 cm) is 0.3-2 m straight ahead: mu lies on its near side, on the axis
    assert len(mu) == 3 and abs(mu[0]) < 0.02 and abs(mu[1]) < 0.02 and 0.25 < mu[2] < 2.0
