"""The folders show the architecture: torch only in dbstereo/net and dbstereo/training (and
only inside functions elsewhere), and the dependency between the two halves runs one way."""

from __future__ import annotations

import ast

from conftest import ROOT

TORCH_SIDE = ("dbstereo/net/", "dbstereo/training/trainer.py", "dbstereo/training/checkpoints.py",
              "dbstereo/training/store_weights.py", "dbstereo/training/gpu_session.py",
              "dbstereo/training/distill_head.py")


def _top_level_imports(path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in tree.body:  # module level only: function-level imports are lazy by design
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _all_imports(path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_torch_is_imported_at_module_level_only_on_the_torch_side():
    offenders = []
    for path in sorted([*ROOT.glob("dbstereo/**/*.py"), *ROOT.glob("service/**/*.py")]):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(TORCH_SIDE):
            continue
        if "torch" in _top_level_imports(path):
            offenders.append(rel)
    assert not offenders, f"torch at module level outside dbstereo/net and dbstereo/training: {offenders}"


def test_the_service_never_imports_torch_and_dbstereo_never_imports_the_service():
    service_torch = [p.name for p in ROOT.glob("service/**/*.py") if "torch" in _all_imports(p)]
    assert not service_torch, service_torch
    back = [p.relative_to(ROOT).as_posix() for p in ROOT.glob("dbstereo/**/*.py") if "service" in _all_imports(p)]
    assert not back, f"dbstereo imports the service: {back}"
