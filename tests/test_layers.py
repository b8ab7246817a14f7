"""The import contract: layers import only downwards, and the stages stand on their own.

core < each stage (datasets, slam, vocab, topics, places, loopclosure; none imports another)
< evaluation < mapping < app. Every import counts, those inside functions too."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# the package's folders: keyplaces/<layer> and the stage folders at the top level (pyproject's package-dir)
SOURCES = {"core": ROOT / "keyplaces" / "core", "evaluation": ROOT / "keyplaces" / "evaluation",
           "mapping": ROOT / "keyplaces" / "mapping", "app": ROOT / "keyplaces" / "app",
           **{stage: ROOT / stage for stage in ("datasets", "slam", "vocab", "topics", "places", "loopclosure")}}
STAGES = ("datasets", "slam", "vocab", "topics", "places", "loopclosure")
RANK = {"core": 0, **{stage: 1 for stage in STAGES}, "evaluation": 2, "mapping": 3, "app": 4}


def imported_units(source: str) -> list[tuple[int, str]]:
    """(line, unit) of every `keyplaces.<unit>` the source imports, wherever the import sits."""
    units = []
    for node in ast.walk(ast.parse(source)):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] if node.module != "keyplaces" else [f"keyplaces.{a.name}" for a in node.names]
        units += [(node.lineno, name.split(".")[1]) for name in names
                  if name.startswith("keyplaces.") and len(name.split(".")) > 1]
    return units


def violations(unit: str, source: str, where: str) -> list[str]:
    """The imports of `source` (a module of layer `unit`) that break the contract."""
    found = []
    for line, target in imported_units(source):
        if target == unit:
            continue
        if target not in RANK:
            found.append(f"{where}:{line}: imports keyplaces.{target}, which belongs to no layer")
        elif RANK[target] > RANK[unit] or (RANK[target] == RANK[unit] == 1):
            found.append(f"{where}:{line}: {unit} imports keyplaces.{target}")
    return found


def test_every_import_runs_downwards():
    found = []
    for unit, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            found += violations(unit, path.read_text(), str(path.relative_to(ROOT)))
    top_level = sorted(p.name for p in (ROOT / "keyplaces").glob("*.py"))
    assert top_level == ["__init__.py", "__main__.py"], "modules outside a layer: " + ", ".join(top_level)
    assert not found, "\n".join(found)


def test_the_contract_catches_an_upward_or_sideways_import():
    assert violations("core", "def f():\n    from keyplaces.mapping.system import MappingSystem\n", "x.py")
    assert violations("vocab", "from keyplaces.slam.features import build_feature_extractor\n", "x.py")
    assert violations("loopclosure", "import keyplaces.app.cli\n", "x.py")
    assert violations("slam", "from keyplaces import pipeline\n", "x.py")
    assert not violations("mapping", "from keyplaces.vocab import build_vocabulary\nimport keyplaces.core.errors\n",
                          "x.py")
