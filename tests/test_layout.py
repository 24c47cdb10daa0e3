"""The package's imports point one way: the envs never pull in the trainer, and no subpackage
reaches into another's private modules."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "siglona"


def test_importing_the_envs_imports_no_training_code():
    code = ("import sys, siglona.envs, siglona.envs.pipeline, siglona.transforms, siglona.modules; "
            "print(sorted(m for m in sys.modules if m.startswith(('siglona.rl', 'siglona.eval', 'siglona.deploy'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PACKAGE.parent,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def _imports(path: Path) -> list[str]:
    """The absolute module names ``path`` imports (relative imports resolved)."""
    module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            names += [mod] + [f"{mod}.{a.name}" for a in node.names]
    return names


def test_no_subpackage_imports_another_ones_private_module():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        own = path.relative_to(PACKAGE).parts[0] if len(path.relative_to(PACKAGE).parts) > 1 else None
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] != "siglona" or len(parts) < 3:
                continue
            sub, private = parts[1], [p for p in parts[2:] if p.startswith("_") and not p.startswith("__")]
            if private and sub != own and (PACKAGE / sub).is_dir():
                offenders.append(f"{path.relative_to(PACKAGE.parent)} imports {name}")
    assert not offenders, offenders


def test_the_envs_import_nothing_from_the_trainer():
    offenders = [f"{p.relative_to(PACKAGE.parent)} imports {n}" for p in (PACKAGE / "envs").rglob("*.py")
                 for n in _imports(p) if n.startswith(("siglona.rl", "siglona.eval", "siglona.deploy"))]
    assert not offenders, offenders
