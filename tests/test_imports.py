"""Importing a module changes no global setting of the process: its environment, torch's thread count."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLAS_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

# Imports every module of the packages (but a package's __main__, its command line, which runs when imported), then
# prints what changed since numpy and torch alone were imported.
IMPORT_ALL = """
import importlib, json, os, pkgutil
import numpy, torch

environ, threads = dict(os.environ), torch.get_num_threads()
imported = []
for package in ("sb3_maddpgk", "wrappers", "zoo"):
    imported.append(importlib.import_module(package).__name__)
    for info in pkgutil.walk_packages(importlib.import_module(package).__path__, package + "."):
        if not info.name.endswith(".__main__"):
            imported.append(importlib.import_module(info.name).__name__)
changed = sorted(name for name in {*environ, *os.environ} if environ.get(name) != os.environ.get(name))
print(json.dumps({"imported": imported, "changed": changed, "threads": [threads, torch.get_num_threads()]}))
"""


def test_importing_any_module_leaves_the_environment_and_torch_threads_as_they_were():
    # Without the thread counts a module could set by default (a set value would hide that).
    env = {name: value for name, value in os.environ.items() if name not in BLAS_THREADS}
    result = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300, check=True
    )
    found = json.loads(result.stdout.splitlines()[-1])
    assert {"zoo.benchmark", "zoo.benchmark.common", "zoo.reproduce", "zoo.sweep", "wrappers.mpe"} <= set(
        found["imported"]
    )
    assert found["changed"] == []
    assert found["threads"][0] == found["threads"][1]
