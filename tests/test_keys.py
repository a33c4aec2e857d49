"""Key expressions: built in one place, and nowhere else."""

import ast
import re
from pathlib import Path

import pytest

from shared.errors import ConfigError
from shared.keys import Keys

ROOT = Path(__file__).resolve().parent.parent
# a key expression starts with the prefix; a file path like /tmp/mannequin/logs is not a key
KEY_PREFIX = re.compile(r"(?<![/\w.-])mannequin/")
PRODUCT_PACKAGES = ["shared", "firmware_bridge", "scanner_service", "optimizer_service", "simulation", "deploy", "bench"]


def test_keys_of_a_rig():
    k = Keys("lab1")
    assert k.bridge_state == "mannequin/lab1/bridge/state"
    assert k.bridge_setpoint == "mannequin/lab1/bridge/setpoint"
    assert k.scanner_capture == "mannequin/lab1/scanner/capture"
    assert k.optimizer_progress == "mannequin/lab1/optimizer/progress"
    assert k.sim_surface == "mannequin/lab1/sim/surface"
    assert k.health("bridge") == "mannequin/lab1/health/bridge"
    assert k.service_of_health_key(k.health("scanner")) == "scanner"
    assert k.all == "mannequin/lab1/**"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a b", "x" * 65, "-lead"])
def test_bad_rig_names_are_rejected(bad):
    with pytest.raises(ConfigError, match="rig name"):
        Keys(bad)


def test_bad_service_names_are_rejected():
    with pytest.raises(ConfigError):
        Keys("sim").health("a/b")


def _string_literals(tree: ast.AST):
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node


def test_no_module_but_keys_spells_the_prefix():
    offenders = []
    for pkg in PRODUCT_PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            if path == ROOT / "shared" / "keys.py":
                continue
            for node in _string_literals(ast.parse(path.read_text(), str(path))):
                if KEY_PREFIX.search(node.value):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert not offenders, "build keys with shared.keys.Keys instead:\n" + "\n".join(offenders)
