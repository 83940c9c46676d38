"""The layers of the README's architecture diagram, checked on the import graph.

Every module of ``energy``, ``mav_sim`` and ``fleet_controller`` is parsed (not imported)
and each of its imports is classified. A layer may import only the layers listed for it in
:data:`ALLOWED`; no module imports another package's private module or a private name of
another module, and no module changes ``os.environ`` when it is imported.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("energy", "mav_sim", "fleet_controller")

#: Third-party libraries a layer may use (besides the standard library).
NUMERIC = {"numpy"}

#: layer -> (project layers it may import, third-party packages it may import)
ALLOWED: dict[str, tuple[set[str], set[str]]] = {
    "energy": ({"energy"}, NUMERIC),
    "mav_sim": ({"energy", "mav_sim"}, NUMERIC | {"pymavlink"}),
    "core": ({"energy", "core"}, NUMERIC),
    "sim": ({"energy", "core", "sim"}, NUMERIC),
    "transports": (
        {"energy", "core", "transports", "runtime.clock"},
        NUMERIC | {"pymavlink", "aiomqtt", "mavsdk", "serial"},
    ),
    "runtime": ({"energy", "core", "transports", "runtime", "mav_sim"}, NUMERIC),
    "ui": (
        {"energy", "core", "runtime", "transports", "experiments", "ui"},
        NUMERIC | {"rich", "aiohttp", "pymavlink"},
    ),
    "experiments": (
        {"energy", "core", "sim", "experiments"},
        NUMERIC | {"pyarrow", "dask", "distributed", "matplotlib", "rich"},
    ),
    "sitl": ({"energy", "core", "transports", "runtime.clock", "sitl"}, NUMERIC | {"pymavlink"}),
    "testing": (
        {"energy", "core", "sim", "transports", "runtime", "mav_sim", "testing"},
        NUMERIC | {"pymavlink", "aiomqtt", "pytest"},
    ),
    "cli": (
        {
            "energy", "core", "sim", "transports", "runtime", "mav_sim", "ui", "experiments",
            "sitl", "cli",
        },
        NUMERIC | {"rich", "pymavlink"},
    ),
    "api": (  # fleet_controller/__init__.py
        {"energy", "core", "sim", "transports", "runtime", "testing"},
        set(),
    ),
}  # fmt: skip


#: Violations that exist today and are being removed (each entry: module, what). Nothing
#: may be added here; an entry that no longer applies fails the test, so the list shrinks.
KNOWN: dict[str, set[tuple[str, str]]] = {
    "layers": set(),
    "private": set(),
    "environ": set(),
}


def _known(check: str, module: str, found: list[str]) -> list[str]:
    """``found`` without the known violations; a known one that is gone fails."""
    known = {w for m, w in KNOWN[check] if m == module}
    seen = {f.split(": ", 1)[1] for f in found}
    fixed = known - seen
    assert not fixed, f"{module}: {sorted(fixed)} fixed: remove it from KNOWN"
    return [f for f in found if f.split(": ", 1)[1] not in known]


def _modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((".".join(parts), path))
    return out


def _layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "fleet_controller":
        return parts[0]
    if len(parts) == 1:
        return "api"
    if parts[1:3] == ["runtime", "clock"]:
        return "runtime.clock"
    return parts[1]


def _imports(module: str, path: Path) -> list[tuple[int, str, tuple[str, ...]]]:
    """``(line, imported module, names)`` for every import of the module's source."""
    tree = ast.parse(path.read_text(), str(path))
    out = []
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name, ()) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            out.append((node.lineno, base, tuple(a.name for a in node.names)))
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.lineno, node.args[0].value, ()))
    return out


def _is_project(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def _project_layer_of_import(name: str) -> str:
    return _layer(name)


MODULES = _modules()


def test_every_package_module_is_seen() -> None:
    names = {m for m, _ in MODULES}
    assert {"energy", "mav_sim", "fleet_controller.core.agent", "fleet_controller.cli"} <= names


@pytest.mark.parametrize("module,path", MODULES, ids=[m for m, _ in MODULES])
def test_layers_import_only_what_the_architecture_allows(module: str, path: Path) -> None:
    layer = _layer(module)
    if layer == "runtime.clock":
        layer = "runtime"
    if layer not in ALLOWED:
        pytest.fail(f"{module}: layer {layer!r} is not in the architecture (add it to ALLOWED)")
    layers, third_party = ALLOWED[layer]
    bad = []
    for line, name, _ in _imports(module, path):
        top = name.split(".")[0]
        if _is_project(name):
            target = _project_layer_of_import(name)
            if target not in layers and not (target == "runtime.clock" and "runtime" in layers):
                bad.append(f"line {line}: {name} ({target})")
        elif top not in sys.stdlib_module_names and top not in third_party and top != "__future__":
            bad.append(f"line {line}: third-party {name}")
    bad = _known("layers", module, bad)
    assert not bad, f"{module} ({layer}) imports what its layer may not: {bad}"


@pytest.mark.parametrize("module,path", MODULES, ids=[m for m, _ in MODULES])
def test_no_module_imports_private_names_of_another(module: str, path: Path) -> None:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    bad = []
    for line, name, names in _imports(module, path):
        if not _is_project(name):
            continue
        parts = name.split(".")
        private = [i for i, p in enumerate(parts) if p.startswith("_") and not p.startswith("__")]
        # a private module may be imported only from inside the package that holds it
        holder = ".".join(parts[: private[0]]) if private else ""
        if private and not module.startswith(holder + ".") and holder != package:
            bad.append(f"line {line}: private module {name}")
        if name != module:
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"line {line}: private name {n} from {name}")
    bad = _known("private", module, bad)
    assert not bad, f"{module}: {bad}"


@pytest.mark.parametrize("module,path", MODULES, ids=[m for m, _ in MODULES])
def test_no_module_changes_the_environment_when_imported(module: str, path: Path) -> None:
    tree = ast.parse(path.read_text(), str(path))
    bad = []
    for node in tree.body:  # module level only: functions may set what they must
        for sub in ast.walk(node):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                break
            if (
                isinstance(sub, ast.Attribute)
                and sub.attr == "environ"
                and isinstance(sub.value, ast.Name)
                and sub.value.id == "os"
            ):
                bad.append(f"line {sub.lineno}: os.environ")
    bad = _known("environ", module, bad)
    assert not bad, f"{module} touches os.environ at import time: {bad}"
