"""The layout's rules, read from the package's own imports (every ``import`` statement,
those inside functions too; ``if TYPE_CHECKING:`` blocks are hints, not imports).

Layers, bottom up: the **runtime** (what the service runs, core dependencies only), the
on-Pi **tools** above it (HIL checks, benchmarks: core dependencies too), the **offline**
layers (twin, training, evaluation: extras), and the **front** (the CLI and its commands).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tailctl"
RUNTIME = ("config", "schema", "hal", "control", "net", "telemetry", "daemon", "ppc", "deploy")
TOOLS = ("bench", "checks")
OFFLINE = ("sim", "learn", "evaluation", "checks.twin_bench", "commission")
FRONT = ("cli", "commands", "__main__")
HEAVY = ("torch", "mujoco", "numba", "matplotlib")
MAX_LINES = 500


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> str:
    rest = module.removeprefix("tailctl").lstrip(".")
    if not rest:
        return "runtime"  # the package root holds only __version__
    for layer, prefixes in (
        ("offline", OFFLINE),
        ("tools", TOOLS),
        ("runtime", RUNTIME),
        ("front", FRONT),
    ):
        if any(rest == p or rest.startswith(p + ".") for p in prefixes):
            return layer
    raise AssertionError(f"{module} is in no layer: add it to test_import_boundary.py")


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    hidden: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and ast.unparse(node.test).endswith("TYPE_CHECKING"):
            hidden.update(id(n) for child in node.body for n in ast.walk(child))
    return hidden


def _imports(path: Path, module: str) -> list[tuple[str, bool]]:
    """(imported module, at top level) for each import of the file."""
    tree = ast.parse(path.read_text())
    hidden = _type_checking_nodes(tree)
    top = {id(n) for n in tree.body}
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, bool]] = []
    for node in ast.walk(tree):
        if id(node) in hidden:
            continue
        if isinstance(node, ast.Import):
            found += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            found.append((name, id(node) in top))
            # `from tailctl.x import y` where y is a module imports that module too
            found += [
                (f"{name}.{a.name}", id(node) in top)
                for a in node.names
                if (PACKAGE.parent / f"{name}.{a.name}".replace(".", "/"))
                .with_suffix(".py")
                .exists()
                or (PACKAGE.parent / f"{name}.{a.name}".replace(".", "/") / "__init__.py").exists()
            ]
    return found


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}
GRAPH = {name: _imports(path, name) for name, path in MODULES.items()}


def _own(name: str) -> bool:
    return name == "tailctl" or name.startswith("tailctl.")


def test_every_module_is_in_a_layer() -> None:
    for name in MODULES:
        _layer(name)


def test_runtime_imports_only_runtime() -> None:
    bad = [
        f"{m} imports {dep}"
        for m, deps in GRAPH.items()
        if _layer(m) == "runtime"
        for dep, _top in deps
        if (_own(dep) and _layer(dep) != "runtime") or dep.split(".")[0] in HEAVY
    ]
    assert bad == []


def test_tools_import_no_offline_layer() -> None:
    bad = [
        f"{m} imports {dep}"
        for m, deps in GRAPH.items()
        if _layer(m) == "tools"
        for dep, _top in deps
        if (_own(dep) and _layer(dep) in ("offline", "front")) or dep.split(".")[0] in HEAVY
    ]
    assert bad == []


def test_only_the_cli_imports_the_commands() -> None:
    bad = [
        f"{m} imports {dep}"
        for m, deps in GRAPH.items()
        if m != "tailctl.cli"
        for dep, _top in deps
        if dep == "tailctl.commands" or dep.startswith("tailctl.commands.")
    ]
    assert bad == []


def test_heavy_packages_only_in_offline_modules() -> None:
    bad = [
        f"{m} imports {dep}"
        for m, deps in GRAPH.items()
        if _layer(m) != "offline"
        for dep, top in deps
        if dep.split(".")[0] in HEAVY and (top or _layer(m) != "front")
    ]
    assert bad == []


def test_commands_load_offline_code_only_inside_handlers() -> None:
    bad = [
        f"{m} imports {dep} at the top"
        for m, deps in GRAPH.items()
        if m.startswith("tailctl.commands")
        for dep, top in deps
        if top and _own(dep) and _layer(dep) == "offline"
    ]
    assert bad == []


def test_no_import_cycles() -> None:
    edges = {
        m: {d for d, _ in deps if d in MODULES and d != m and not m.startswith(d + ".")}
        for m, deps in GRAPH.items()
    }
    cycles: list[list[str]] = []
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_no_module_over_the_limit() -> None:
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


BLOCKED_PROBE = """
import sys
for name in {heavy!r}:
    sys.modules[name] = None  # as on the Pi: importing one fails
from tailctl.cli import build_parser, main
build_parser()
import tailctl.daemon, tailctl.ppc.pipeline, tailctl.bench.loop, tailctl.checks.timing
loaded = sorted(m for m in sys.modules if m.startswith({offline!r}))
print(loaded)
sys.exit(main({argv!r}))
"""


@pytest.mark.parametrize(
    ("argv", "extra"),
    [
        (["sim", "step", "0"], "sim"),
        (["run", "--sim"], "sim"),
        (["train", "fk", "--data", "x.npz"], "train"),
    ],
)
def test_without_extras_the_cli_loads_and_names_the_missing_one(
    argv: list[str], extra: str
) -> None:
    offline = tuple(f"tailctl.{p}" for p in OFFLINE)
    probe = BLOCKED_PROBE.format(heavy=HEAVY, offline=offline, argv=argv)
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    assert done.stdout.splitlines()[0] == "[]"  # nothing offline was loaded by start-up
    assert done.stderr.startswith(f"tailctl {argv[0]}: needs the '{extra}' extra"), done.stderr


def test_every_module_imports_with_the_extras() -> None:
    """Klipper's --import-test: a module loaded late cannot stay broken unnoticed."""
    pytest.importorskip("mujoco")
    pytest.importorskip("torch")
    names = sorted(m for m in MODULES if m != "tailctl.__main__")
    code = f"import importlib\nfor m in {names!r}:\n    importlib.import_module(m)\n"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
