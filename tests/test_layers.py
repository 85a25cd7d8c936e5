"""The package layers: imports go only downward, and no package imports another's private names.

The order (each layer may import only the layers before it; model and linalg are
both the base above validation and do not import each other):

    validation -> {model, linalg} -> design -> {compleib, control} -> sim -> {batch, identification, tuning}
    -> report
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "jflex"
RANK = {"validation": 0, "model": 1, "linalg": 1, "design": 2, "compleib": 3, "control": 3, "sim": 4, "batch": 5,
        "identification": 5, "tuning": 5, "report": 6}


def _imports(path: pathlib.Path):
    """(target package, imported names, line) for every jflex import in a module of a subpackage."""
    package = path.relative_to(ROOT).parts[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 0 and (node.module or "").startswith("jflex"):
                parts = node.module.split(".")[1:]
            elif node.level == 1:
                parts = [package] + (node.module.split(".") if node.module else [])
            elif node.level == 2:
                parts = node.module.split(".") if node.module else []
            else:
                continue
            if parts:
                yield parts, [a.name for a in node.names], node.lineno
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("jflex."):
                    yield alias.name.split(".")[1:], [], node.lineno


def _violations(path: pathlib.Path) -> list[str]:
    package = path.relative_to(ROOT).parts[0]
    out = []
    for parts, names, line in _imports(path):
        target = parts[0]
        where = f"{path.relative_to(ROOT.parent)}:{line}"
        if target not in RANK:
            out.append(f"{where} imports jflex.{'.'.join(parts)}, which is in no layer")
            continue
        if target == package:
            continue
        if RANK[target] >= RANK[package]:
            out.append(f"{where}: {package} (layer {RANK[package]}) imports {target} (layer {RANK[target]})")
        private = [p for p in parts[1:] if p.startswith("_")] + [n for n in names if n.startswith("_")]
        if private:
            out.append(f"{where}: {package} imports private {private} of {target}")
    return out


def test_layers_import_only_downward_and_only_public_names():
    modules = [p for p in ROOT.glob("*/*.py")]
    assert {p.relative_to(ROOT).parts[0] for p in modules} == set(RANK), "every subpackage has a layer"
    problems = [v for p in modules for v in _violations(p)]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(
    "source, expected",
    [
        ("from ..report import write_csv\n", "design (layer 2) imports report (layer 6)"),
        ("from ..linalg._lyapunov import kron_solve\n", "imports private ['_lyapunov'] of linalg"),
        ("from ..linalg import _kron\n", "imports private ['_kron'] of linalg"),
        ("from jflex.sim import simulate\n", "design (layer 2) imports sim (layer 4)"),
    ],
)
def test_the_check_catches_what_it_forbids(tmp_path, monkeypatch, source, expected):
    # The check itself, on planted modules of a fake tree: each forbidden import is reported.
    fake = tmp_path / "jflex"
    (fake / "design").mkdir(parents=True)
    module = fake / "design" / "_planted.py"
    module.write_text(source)
    monkeypatch.setattr(__import__(__name__), "ROOT", fake)
    assert any(expected in v for v in _violations(module)), _violations(module)
