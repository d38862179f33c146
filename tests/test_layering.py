"""Dependencies point one way (STYLE.md): cli -> stages -> (numerics | artifacts | config | models | report).

numerics never touches files, configs or click; only artifacts imports h5py. Checked on the
source with ast, so a wrong-way import fails here before it spreads.
"""

import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "soc_cli"

# For each layer, the soc_cli layers it must not import.
FORBIDDEN = {
    "numerics": {"cli", "stages", "artifacts", "config", "models", "report", "progress"},
    "models": {"cli", "stages", "artifacts", "config", "report"},
    "artifacts": {"cli", "stages", "numerics", "models", "config", "report"},
    # config reads the numerics' registries (optimizers, controllers) to validate choices
    "config": {"cli", "stages", "models", "artifacts", "report"},
    "report": {"cli", "stages"},
    # the run directory's lock, temporaries and publications: files only, below everything
    "rundir": {"cli", "stages", "numerics", "models", "config", "report", "artifacts"},
    "stages": {"cli"},
}


def layer_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0].removesuffix(".py") if len(rel.parts) > 1 else rel.stem


def soc_imports(path: Path) -> set[tuple[str, str]]:
    """``(layer imported, external module)`` pairs of one file."""
    tree = ast.parse(path.read_text())
    depth_pkg = path.relative_to(PACKAGE).parts[:-1]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(depth_pkg[: len(depth_pkg) - (node.level - 1)]) if node.level > 1 else list(depth_pkg)
                parts = base + (node.module.split(".") if node.module else [])
                if not parts:  # "from . import x" at the top: x is the layer
                    parts = [alias.name for alias in node.names]
                found.add(("soc_cli", parts[0]))
            elif node.module and node.module.split(".")[0] == "soc_cli":
                parts = node.module.split(".")[1:] or [alias.name for alias in node.names]
                found.add(("soc_cli", parts[0]))
            elif node.module:
                found.add(("ext", node.module.split(".")[0]))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                found.add(("soc_cli", parts[1]) if parts[0] == "soc_cli" and len(parts) > 1 else ("ext", parts[0]))
    return found


FILES = sorted(p for p in PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_one_way(path):
    layer = layer_of(path)
    imports = soc_imports(path)
    wrong = {name for kind, name in imports if kind == "soc_cli" and name in FORBIDDEN.get(layer, set())}
    assert not wrong, f"{path.name} ({layer}) imports {sorted(wrong)}"
    if layer != "artifacts":
        assert ("ext", "h5py") not in imports, f"{path.name}: only artifacts.py may import h5py"
    if layer == "numerics":
        external = {name for kind, name in imports if kind == "ext"}
        assert not external & {"click", "yaml", "pydantic", "h5py", "matplotlib"}, external
    if layer != "cli":
        assert ("ext", "click") not in imports, f"{path.name}: only cli.py may import click"


def test_the_checker_sees_relative_imports():
    """The check must be able to fail: stages/evaluate.py imports numerics and artifacts."""
    imports = soc_imports(PACKAGE / "stages" / "evaluate.py")
    assert ("soc_cli", "numerics") in imports and ("soc_cli", "artifacts") in imports


def test_the_checker_sees_absolute_imports(tmp_path, monkeypatch):
    """``from soc_cli.config import x`` and ``import soc_cli.stages`` count as layer imports."""
    (tmp_path / "numerics").mkdir()
    probe = tmp_path / "numerics" / "probe.py"
    probe.write_text("from soc_cli.config import Config\nimport soc_cli.stages.optimize\nfrom soc_cli import errors\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", tmp_path)
    imports = soc_imports(probe)
    assert {("soc_cli", "config"), ("soc_cli", "stages"), ("soc_cli", "errors")} <= imports
