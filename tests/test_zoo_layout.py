"""The zoo's modules import one way: scripts import the library modules, never another script's CLI."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import zoo
from zoo.algos import ALGO_CLASSES
from zoo.config import ALGOS

ZOO = Path(zoo.__file__).parent


def module_name(path):
    parts = path.relative_to(ZOO.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(ZOO.rglob("*.py"))}


def zoo_imports(path):
    """The zoo modules ``path`` imports, at its top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name in MODULES}
        elif isinstance(node, ast.ImportFrom) and node.module in MODULES:
            found.add(node.module)
            # from zoo.plots import drawing, load
            found |= {f"{node.module}.{alias.name}" for alias in node.names} & set(MODULES)
    return found - {"zoo"}


def test_no_zoo_module_imports_one_that_imports_it_back():
    graph = {name: zoo_imports(path) for name, path in MODULES.items()}
    assert {"zoo.experiment", "zoo.config"} <= graph["zoo.train"] and "zoo.plots.drawing" in graph["zoo.report"]

    def cycle_from(name, stack):
        if name in stack:
            return [*stack[stack.index(name) :], name]
        for imported in sorted(graph[name]):
            found = cycle_from(imported, [*stack, name])
            if found:
                return found
        return None

    cycles = [cycle for name in graph if (cycle := cycle_from(name, []))]
    assert cycles == []


def test_only_the_command_line_imports_the_train_script():
    importers = sorted(name for name, path in MODULES.items() if "zoo.train" in zoo_imports(path))
    assert importers == []


def test_scripts_run_without_importing_zoo_train():
    code = "import json, sys, zoo.optimize, zoo.enjoy, zoo.reproduce; print(json.dumps(sorted(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ZOO.parent)
    loaded = json.loads(result.stdout)
    assert {"zoo.optimize", "zoo.enjoy", "zoo.reproduce", "zoo.experiment", "zoo.callbacks"} <= set(loaded)
    assert "zoo.train" not in loaded


def test_every_algorithm_has_its_class():
    assert tuple(ALGO_CLASSES) == ALGOS
