"""The dependency direction of ARCHITECTURE.md, read from every module's imports."""
import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROJECT = {"rtfa", "simulators", "streams", "services", "experiments"}
THIRD_PARTY = {"numpy", "scipy", "pyfftw", "posix_ipc", "msgpack", "zmq", "threadpoolctl", "matplotlib",
               "distributed", "dask"}
ALLOWED = {
    # the estimator must not see the truth: numpy/scipy and its own modules only
    "rtfa": {"numpy", "scipy"},
    "streams": {"numpy", "posix_ipc"},
    "simulators": {"numpy", "scipy", "pyfftw", "rtfa.optics"},
    "experiments": {"numpy", "scipy", "threadpoolctl", "matplotlib", "distributed", "dask", "rtfa", "simulators"},
    "services": PROJECT | THIRD_PARTY,
}


def imports_of(package: str):
    """(module path, imported dotted name) for every absolute import in ``package``."""
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                yield from ((path, alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                yield path, node.module


def allowed(package: str, name: str) -> bool:
    top = name.split(".")[0]
    if top == package or top in sys.stdlib_module_names:
        return True
    return any(name == rule or name.startswith(rule + ".") for rule in ALLOWED[package])


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_what_the_architecture_allows(package):
    wrong = [f"{path.relative_to(ROOT)} imports {name}" for path, name in imports_of(package)
             if not allowed(package, name)]
    assert not wrong, "\n".join(wrong)


def test_the_rule_sees_a_forbidden_import():
    assert not allowed("rtfa", "simulators.bench") and not allowed("simulators", "rtfa.solvers")
    assert allowed("simulators", "rtfa.optics") and allowed("rtfa", "numpy.linalg")
