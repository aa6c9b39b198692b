"""docs/equations.md: the table from the paper's equations (25)-(51) to the code stays true.

Each equation has exactly one row, and every dotted name the table gives (the function column
and the names in the notes) imports and is there: a rename or a move breaks this test, not
only the docs. Attributes of a class (``ReachArea.shift``) are named without their module and
are not checked; every ``package.module.name`` is.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TABLE = ROOT / "docs" / "equations.md"
PACKAGES = ("jaxgrasp", "db", "pipeline", "service", "graspdb")
DOTTED = re.compile(r"`((?:" + "|".join(PACKAGES) + r")(?:\.\w+)+)`")


def _rows() -> dict[int, list[str]]:
    """{equation: its cells} from the table's rows ``| (n) | … |``."""
    rows: dict[int, list[str]] = {}
    for line in TABLE.read_text().splitlines():
        m = re.match(r"\|\s*\((\d+)\)\s*\|", line)
        if m:
            n = int(m.group(1))
            assert n not in rows, f"equation ({n}) has two rows"
            rows[n] = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]  # \| is a literal bar
    return rows


def _resolve(name: str):
    """The object a dotted name refers to: the longest importable module prefix, then attributes."""
    parts = name.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)  # AttributeError names what is missing
        return obj
    raise ModuleNotFoundError(f"{name}: no importable module prefix")


def test_every_equation_has_one_row_with_one_function():
    rows = _rows()
    assert sorted(rows) == list(range(25, 52)), f"rows for {sorted(rows)}"
    for n, cells in rows.items():
        assert len(cells) == 4, f"({n}): expected | eq. | what | function | notes |, got {len(cells)} cells"
        names = DOTTED.findall(cells[2])
        assert len(names) == 1 and cells[2] == f"`{names[0]}`", (
            f"({n}): the function cell must be one `module.function`"
        )


@pytest.mark.parametrize("name", sorted({n for cells in _rows().values() for c in cells for n in DOTTED.findall(c)}))
def test_named_function_exists(name):
    obj = _resolve(name)
    assert callable(obj), f"{name} is not callable"


def test_the_check_fails_on_a_rename():
    with pytest.raises(AttributeError):
        _resolve("jaxgrasp.equilibrium.no_such_function")
    with pytest.raises(AttributeError):  # a moved module: its old path no longer resolves
        _resolve("jaxgrasp.no_such_module.equilibrium")
