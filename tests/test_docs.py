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


# ---------------------------------------------------------------------------- README and docs/
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [ROOT / "README.md", *DOCS]


def _code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


@pytest.mark.parametrize("page", DOCS, ids=lambda p: p.name)
def test_docs_python_examples_run(page):
    blocks = _code_blocks(page.read_text(), "python")
    for i, code in enumerate(blocks):  # each block is a whole program; its asserts say what it shows
        exec(compile(code, f"{page.name}, python block {i + 1}", "exec"), {"__name__": "docs_example"})


def test_readme_is_short_and_gives_the_two_fresh_machine_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 15000
    bash = "\n".join(_code_blocks(text, "bash"))
    assert "pip install -e . && python train.py +experiment=siglona\n" in bash
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]  # the command CI runs
    assert ci == "pip install torch==2.13.0 && pip install -e '.[test]' && python -m pytest -q"
    assert ci + "\n" in bash


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_pages_hold_no_history(page):
    hits = [line for line in page.read_text().splitlines() if re.search(r"session|since commit", line, re.I)]
    assert not hits, hits


def _anchor(heading: str) -> str:  # GitHub's heading anchors
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page):
    text = page.read_text()
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.is_file(), f"{page.name}: {target}"
        if anchor:
            headings = re.findall(r"^#+ (.+)$", dest.read_text(), flags=re.M)
            assert anchor in {_anchor(h) for h in headings}, f"{page.name}: {target}"


def test_every_docs_page_is_linked_from_the_readme():
    text = (ROOT / "README.md").read_text()
    assert DOCS
    for page in DOCS:
        assert f"](docs/{page.name})" in text, page.name


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_config_choices_named_in_the_pages_exist(page):
    text = page.read_text()
    groups = {"+experiment": "experiment", "perception": "perception", "task": "task", "policy": "policy",
              "algo": "algo", "hydra/launcher": "hydra/launcher"}
    named = 0
    for key, group in groups.items():
        for value in re.findall(rf"(?<![\w.]){re.escape(key)}=([\w,]+)", text):
            for name in value.split(","):
                named += 1
                assert (ROOT / "conf" / group / f"{name}.yaml").is_file(), f"{page.name}: {key}={name}"
    if page.name in ("README.md", "configuration.md"):
        assert named > 0
