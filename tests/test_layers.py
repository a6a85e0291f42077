"""The package's layers import only downward, and no two packages (or modules) import each other.

Every module under app/ is parsed (nothing is imported); every ``import app...`` / ``from app... import``
counts, at module level, under ``if TYPE_CHECKING:`` and inside functions alike: a function-local import
is still a dependency, it only runs later.
"""

import ast
from functools import cache
from pathlib import Path

APP = Path(__file__).resolve().parents[1] / "app"

# Module prefix -> layer, low to high; a module takes the layer of its longest matching prefix. A module may
# import its own layer and the layers below, never a higher one.
LAYERS = {
    # base: errors, settings of the method, geometry, checksums, the types shared across layers
    "app.errors": 0,
    "app.config": 0,
    "app.geometry": 0,
    "app.checksums": 0,
    "app.caching": 0,  # the LRU that map reads and map-side features share
    "app.types": 0,
    "app.io": 1,  # readers, point-cloud and trajectory types, map build
    "app.synthetic": 2,  # generated towns: LiDAR, camera and ground truth over app.io types (a data source)
    "app.projection": 3,
    # adapt/ (per-map descriptor training) included: it renders and generates, not retrieves
    "app.features": 4,
    "app.retrieval": 5,
    "app.localization": 6,
    "app.mapdb": 7,  # the method's map artifact (built from projection, features, retrieval, lifting)
    # service: SQL storage and the job worker, the REST API, its settings
    "app.storage": 8,
    "app.api": 8,
    "app.settings": 8,
    # tools over the method and the service
    "app.evaluation": 9,
    "app.calibration": 9,
    "app.batch": 9,  # answers through api.models and app.client
    "app.client": 9,  # the service's request and answer models (api.models)
    "app.synthetic.demo": 9,  # builds, relocalizes and evaluates a generated town
    "app.cli": 10,
}

# (importing module, imported module) -> why it may cross; keep this tiny.
EXCEPTIONS: dict[tuple[str, str], str] = {}


def module_name(path: Path, root: Path = APP) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path) for path in APP.rglob("*.py")}


def app_imports(path: Path, root: Path = APP) -> list[tuple[str, int]]:
    """(imported app module, line) of every import in the file, wherever it sits."""
    name = module_name(path, root)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # "from app.features.export import tool" imports the module app.features.export.tool
            submodules = {f"{target}.{alias.name}" for alias in node.names} & MODULES
            found += [(module, node.lineno) for module in sorted(submodules)]
            if len(submodules) < len(node.names):
                found.append((target, node.lineno))
    return [(target, line) for target, line in found if target == "app" or target.startswith("app.")]


def unit(module: str) -> str:
    """The LAYERS entry a module belongs to (its longest matching prefix); "app" itself is the empty root."""
    if module == "app":
        return "app"
    keys = [key for key in LAYERS if module == key or module.startswith(key + ".")]
    assert keys, f"{module} is in no layer: add its prefix to LAYERS in tests/test_layers.py"
    return max(keys, key=len)


def layer(module: str) -> int:
    return 0 if module == "app" else LAYERS[unit(module)]


@cache
def graph() -> dict[str, list[tuple[str, int]]]:
    return {module_name(path): app_imports(path) for path in sorted(APP.rglob("*.py"))}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(edges.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def test_every_module_has_a_layer():
    for module in graph():
        layer(module)


def test_layers_import_only_downward():
    upward = []
    for module, imports in graph().items():
        for target, line in imports:
            if layer(target) > layer(module) and (module, target) not in EXCEPTIONS:
                upward.append(
                    f"{module} (layer {layer(module)}, line {line}) imports {target} (layer {layer(target)})"
                )
    assert not upward, "imports of a higher layer:\n" + "\n".join(upward)


def test_no_import_cycle_between_packages():
    """Between the LAYERS entries (app.features with its adapt/, app.synthetic without its demo, ...)."""
    edges: dict[str, set[str]] = {}
    for module, imports in graph().items():
        for target, _ in imports:
            if unit(target) != unit(module) and (module, target) not in EXCEPTIONS:
                edges.setdefault(unit(module), set()).add(unit(target))
    assert not cycles(edges), f"packages that import each other: {cycles(edges)}"


def test_no_import_cycle_between_modules():
    modules = graph()
    edges: dict[str, set[str]] = {}
    for module, imports in modules.items():
        for target, _ in imports:
            if target in modules and target != module and (module, target) not in EXCEPTIONS:
                edges.setdefault(module, set()).add(target)
    assert not cycles(edges), f"modules that import each other: {cycles(edges)}"


def test_the_check_sees_an_upward_and_a_local_import(tmp_path):
    """The parser counts imports inside functions and relative ones, and the layer table ranks them."""
    source = tmp_path / "app" / "retrieval" / "probe.py"
    source.parent.mkdir(parents=True)
    source.write_text(
        "from app.io.types import PinholeCamera\n\n\ndef f():\n    from ..localization import pipeline\n"
    )
    imports = app_imports(source, tmp_path / "app")
    assert imports == [("app.io.types", 1), ("app.localization.pipeline", 5)]
    assert layer("app.io.types") < layer("app.retrieval.probe") < layer("app.localization")
    assert cycles({"a": {"b"}, "b": {"a", "c"}, "c": set()}) == [["a", "b"]]
