"""The library's public API is ``planshift/__init__.py``; the service and the client use nothing deeper."""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import planshift

ROOT = Path(__file__).resolve().parents[1]


def _planshift_imports(path: Path):
    """(line, module, name) for every import of planshift in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "planshift" or a.name.startswith("planshift."):
                    yield node.lineno, a.name, None
        elif isinstance(node, ast.ImportFrom) and node.module and (
                node.module == "planshift" or node.module.startswith("planshift.")):
            for a in node.names:
                yield node.lineno, node.module, a.name


def _offending(paths, base: Path = ROOT):
    bad = []
    for path in paths:
        for line, module, name in _planshift_imports(path):
            if module != "planshift" or name is None or name not in planshift.__all__:
                bad.append(f"{path.relative_to(base)}:{line}: {module} {name or '(module import)'}")
    return bad


@pytest.mark.parametrize("package", ["service", "clients"])
def test_service_and_client_import_only_the_public_api(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no Python files under {package}/"
    assert _offending(files) == []


def test_the_check_catches_a_deep_import(tmp_path):
    # the rule must be able to fail: a deep import and a whole-module import are both flagged
    f = tmp_path / "deep.py"
    f.write_text("from planshift.planning.planner import plan\nimport planshift\nfrom planshift import plan\n")
    bad = [b.split(": ", 1)[1] for b in _offending([f], tmp_path)]
    assert bad == ["planshift.planning.planner plan", "planshift (module import)"]


def test_every_public_name_resolves():
    for name in planshift.__all__:
        assert getattr(planshift, name) is not None, name
    with pytest.raises(AttributeError):
        planshift.no_such_name  # noqa: B018


def test_public_api_covers_the_pipeline():
    for name in ("Scene", "World", "learn", "Model", "plan", "Controller", "rollout",
                 "PlanshiftError", "InvalidInputError", "UnreachableTargetError", "ModelFormatError"):
        assert name in planshift.__all__
    assert callable(planshift.Model.load) and callable(planshift.Model.save)


def test_top_level_is_small():
    top = sorted(p.name for p in (ROOT / "planshift").glob("*.py"))
    packages = sorted(p.parent.name for p in (ROOT / "planshift").glob("*/__init__.py"))
    assert len(top) <= 8, top
    assert len(packages) >= 6, packages
    for pkg in packages:
        importlib.import_module(f"planshift.{pkg}")


def test_no_module_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in (ROOT / "planshift").rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 600}
    assert long == {}
