"""No module imports a private (leading-underscore) name of another: what modules share has a public name."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sb3_maddpgk", "wrappers", "zoo")


def private_imports(path: Path) -> list[str]:
    found = []
    modules = imported_modules(path)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            found += [f"{node.module}.{alias.name}" for alias in node.names if private(alias.name)]
        elif isinstance(node, ast.Attribute) and private(node.attr) and getattr(node.value, "id", None) in modules:
            found.append(f"{node.value.id}.{node.attr}")  # module._name, the module imported as a name
    return found


def private(name: str) -> bool:
    """``_name``, not a dunder such as ``__version__``."""
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def imported_modules(path: Path) -> set[str]:
    """Names bound to modules of the packages in ``path`` (``from zoo import plots``, ``import zoo.sweep as sweep``)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            for alias in node.names:
                candidate = ROOT.joinpath(*node.module.split("."), alias.name)
                if candidate.with_suffix(".py").is_file() or (candidate / "__init__.py").is_file():
                    names.add(alias.asname or alias.name)
        elif isinstance(node, ast.Import):
            names |= {alias.asname for alias in node.names if alias.asname and alias.name.split(".")[0] in PACKAGES}
    return names


def test_no_module_of_the_packages_imports_a_private_name_of_another():
    found = {
        str(path.relative_to(ROOT)): names
        for package in PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
        if (names := private_imports(path))
    }
    assert found == {}


def test_the_check_sees_a_private_import(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("from zoo.sweep import _child_env\nfrom zoo import sweep\nsweep._child_env\n")
    assert private_imports(module) == ["zoo.sweep._child_env", "sweep._child_env"]
