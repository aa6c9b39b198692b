"""The import graph runs one way: jaxgrasp <- db <- pipeline <- service <- graspdb.

Every module of each package is parsed with ``ast`` (nothing is imported), and every import
in it, at module level or inside a function, counted: a lazy import is a dependency too.
A package may import only the packages below it, so the numerical core stays free of I/O, the
store of the batch, the batch of the service, and only the command line sees everything.
Relative imports resolve inside their own package, which is always allowed.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Bottom to top; each package may import those before it (and itself).
LAYERS = ("jaxgrasp", "db", "pipeline", "service", "graspdb")


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in a file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module.split(".")[0]))
    return out


@pytest.mark.parametrize("package", LAYERS)
def test_imports_go_down_only(package):
    allowed = set(LAYERS[: LAYERS.index(package) + 1])
    forbidden = set(LAYERS) - allowed
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package}/: no modules found"
    bad = [
        f"{f.relative_to(ROOT)}:{line} imports {mod}" for f in files for line, mod in _imports(f) if mod in forbidden
    ]
    assert not bad, f"{package} may import only {sorted(allowed)}:\n" + "\n".join(bad)


def test_the_check_sees_a_violation(tmp_path):
    # the parser must find lazy (function-level) and dotted imports, or the test above proves nothing
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef g():\n    from service.app import create_app\n    import pipeline.capture as c\n")
    assert {m for _, m in _imports(f)} == {"os", "service", "pipeline"}


def test_the_service_runs_the_batch_below_it():
    # a run's subprocess is the pipeline's own entry point, not the command line above the service
    src = (ROOT / "service" / "app.py").read_text()
    assert '"-m", "pipeline.precompute"' in src and '"-m", "graspdb"' not in src
