"""Dependencies point one way (CONTRIBUTING.md, "Layering"): cli -> stages -> (numerics | artifacts | config | models | report).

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
    # the one YAML parser (configs and the config_yaml of artifacts): below everything but errors
    "yamlio": {"cli", "stages", "numerics", "models", "artifacts", "config", "report", "executors", "progress", "facts"},
    # executors run a model's steps where the config says; they know models and errors only
    "executors": {"cli", "stages", "report", "artifacts", "config", "numerics", "progress"},
    # the package's version, read by the provenance and the CLI without importing the package
    "_version": {"cli", "stages", "report", "artifacts", "config", "numerics", "progress", "models", "executors",
                 "errors", "facts"},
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


# --- signatures: values travel as typed objects, not as loose arrays -----------------------------

MAX_PARAMETERS = 10
# The linear stages' entry points take the values of soc_cli.numerics.linear (docs/design.md):
# their own, tighter limits.
LIMITS = {("numerics/control/replan.py", "ReplanController.__init__"): 10,
          ("numerics/simulation/montecarlo.py", "simulate"): 9,
          ("numerics/control/mpc.py", "MPCController.__init__"): 8}


def _is_dataclass(node: ast.ClassDef) -> bool:
    return any((isinstance(d, ast.Name) and d.id == "dataclass")
               or (isinstance(d, ast.Call) and isinstance(d.func, ast.Name) and d.func.id == "dataclass")
               for d in node.decorator_list)


def signatures(path: Path) -> list[tuple[str, int, bool]]:
    """``(qualified name, parameters, exempt)`` of every function and method of one file; ``self`` and
    ``cls`` do not count, ``*args`` and ``**kwargs`` do. A dataclass's alternate constructors (its
    classmethods) are exempt, as its generated ``__init__`` is: their parameters are its fields."""
    out = []

    def visit(node, prefix: str, in_dataclass: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.", _is_dataclass(child))
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = child.args
                names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
                if prefix and names and names[0] in ("self", "cls"):
                    names = names[1:]
                n = len(names) + (a.vararg is not None) + (a.kwarg is not None)
                classmethod_ = any(isinstance(d, ast.Name) and d.id == "classmethod" for d in child.decorator_list)
                out.append((prefix + child.name, n, in_dataclass and classmethod_))
                visit(child, f"{prefix}{child.name}.", False)

    visit(ast.parse(path.read_text()), "", False)
    return out


def _checked_files():
    return [p for p in FILES if layer_of(p) not in ("cli", "models")]


def test_no_function_takes_more_than_ten_parameters():
    """The house rule (CONTRIBUTING.md): outside the CLI and the models, at most 10 parameters."""
    wrong = [f"{p.relative_to(PACKAGE)}: {name} takes {n}"
             for p in _checked_files() for name, n, exempt in signatures(p)
             if not exempt and n > LIMITS.get((str(p.relative_to(PACKAGE)), name), MAX_PARAMETERS)]
    assert not wrong, "too many parameters (pass a value of soc_cli.numerics.linear or an options dataclass):\n" \
        + "\n".join(wrong)
    for (file, name), limit in LIMITS.items():
        assert name in {s[0] for s in signatures(PACKAGE / file)}, (file, name)   # the limit still has a subject


def test_the_signature_counter_can_fail(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("class A:\n    def __init__(self, a, b, *c, d=1, **e):\n        pass\n\n"
                     "@dataclass(frozen=True)\nclass D:\n    @classmethod\n    def build(cls, *, a, b, c):\n        pass\n"
                     "    def f(self, a):\n        pass\n")
    assert signatures(probe) == [("A.__init__", 5, False), ("D.build", 3, True), ("D.f", 1, False)]


def test_executors_and_the_version_have_rows():
    """The rows above check real files (a renamed module would silently leave its row unchecked)."""
    layers = {layer_of(p) for p in FILES}
    assert set(FORBIDDEN) <= layers, set(FORBIDDEN) - layers
    assert ("soc_cli", "_version") in soc_imports(PACKAGE / "artifacts.py")
    assert ("soc_cli", "stages") not in {x for x in soc_imports(PACKAGE / "artifacts.py")}
