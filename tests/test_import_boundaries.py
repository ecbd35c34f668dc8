"""The layout's import rules, one test per arrow of docs/architecture.md (trainer -> clients -> service, and
the protocol layer both ends of the wire import): the service never imports torch (its image has none), clients
or trainer; clients never import trainer, torch or ONNX Runtime; the protocol pulls in neither FastAPI nor ONNX
Runtime nor other service modules (clients import it as they are); the trainer and the clients import from
service only the protocol and the named few that check an export the way the service runs it. And no import
circle anywhere in the project, imports inside functions included."""

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import clients
import service
import service.protocol

ROOT = Path(__file__).resolve().parents[1]


def _modules(package) -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(package.__path__, prefix=f"{package.__name__}."))


def _loaded_after_import(modules: list[str], watched: tuple[str, ...]) -> list[str]:
    """Which of `watched` a fresh interpreter has loaded after importing `modules`."""
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        f"print(','.join(w for w in {watched!r} if w in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return [w for w in out.stdout.strip().split(",") if w]


def test_no_service_module_imports_torch():
    modules = _modules(service)
    assert "service.sampler" in modules and "service.app" in modules
    assert _loaded_after_import(modules, ("torch",)) == [], f"a service module imported torch ({modules})"


def test_protocol_is_light():
    modules = [m for m in _modules(service.protocol) if m != "service.protocol.zenoh_config"]
    assert "service.protocol.schemas" in modules and "service.protocol.sampler" in modules
    heavy = ("torch", "onnxruntime", "fastapi", "starlette", "uvicorn", "zenoh", "httpx")
    assert _loaded_after_import(modules, heavy) == []
    # The Zenoh configuration needs zenoh and nothing else heavy.
    assert _loaded_after_import(["service.protocol.zenoh_config"], heavy) == ["zenoh"]


def _imported_roots(package_dir: Path) -> dict[str, set[str]]:
    """module file -> top-level names it imports anywhere (function-level imports included)."""
    found: dict[str, set[str]] = {}
    for path in sorted(package_dir.rglob("*.py")):
        roots: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                roots.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                roots.add(node.module.split(".")[0])
        found[path.relative_to(ROOT).as_posix()] = roots
    return found


def test_service_never_imports_clients_or_trainer():
    for module, roots in _imported_roots(ROOT / "service").items():
        assert not roots & {"clients", "trainer", "torch", "bench"}, f"{module} imports {roots}"


def test_clients_never_import_trainer_torch_or_onnxruntime():
    imports = _imported_roots(ROOT / "clients")
    assert "clients/rollout.py" in imports and "clients/envs/__init__.py" in imports
    for module, roots in imports.items():
        assert not roots & {"trainer", "torch", "onnxruntime", "bench"}, f"{module} imports {roots}"
    # Nor anything that pulls them in: every client module imported in a fresh interpreter.
    modules = sorted(
        m.name
        for m in pkgutil.walk_packages(clients.__path__, prefix="clients.")
        if m.name != "clients.local"
    )
    assert _loaded_after_import([*modules, "clients.local"], ("torch", "onnxruntime", "trainer")) == []


def test_protocol_imports_no_other_service_module():
    for module, _ in _imported_roots(ROOT / "service" / "protocol").items():
        tree = ast.parse((ROOT / module).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("service."):
                assert node.module.startswith("service.protocol"), f"{module} imports {node.module}"


# What the trainer and the clients import from service beyond service.protocol, name by name: only what checks an
# export the way the service will run it (the model loader, the sampler). Anything else they need from the service
# belongs in service.protocol.
BEYOND_PROTOCOL = {
    # The exporter checks every file it writes with the service's loader and sampler, and records the engine
    # version a reduced precision was checked on.
    ("trainer.export", "service.model"): {"load_model", "read_card"},
    ("trainer.export", "service.sampler"): {"Sampler"},
    ("trainer.export", "service.backends"): {"openvino_version"},
    # The card's energy quantiles are the service's own sampler's energies on the exported file.
    ("trainer.ood", "service.model"): {"load_model"},
    ("trainer.ood", "service.sampler"): {"Sampler"},
    # LocalPolicy serves an exported file in process as the service does, warm-start sessions included.
    ("clients.local", "service.model"): {"load_model"},
    ("clients.local", "service.sampler"): {"Sampler", "segment_for"},
    ("clients.local", "service.sessions"): {"SessionConfig", "SessionStore"},
}


def _service_imports_beyond_protocol(package: str) -> dict[tuple[str, str], set[str]]:
    """(importing module, service module) -> names imported, for every import of a service module outside
    service.protocol anywhere in `package`'s files."""
    found: dict[tuple[str, str], set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        importer = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                pairs = [(node.module, alias.name) for alias in node.names]
            elif isinstance(node, ast.Import):
                pairs = [(alias.name, "*") for alias in node.names]
            else:
                continue
            for module, name in pairs:
                if module == "service" or module.startswith("service."):
                    if module == "service.protocol" or module.startswith("service.protocol."):
                        continue
                    found.setdefault((importer, module), set()).add(name)
    return found


def test_trainer_and_clients_import_from_service_only_the_protocol_and_the_export_checks():
    found = {**_service_imports_beyond_protocol("trainer"), **_service_imports_beyond_protocol("clients")}
    extra = {key: names - BEYOND_PROTOCOL.get(key, set()) for key, names in found.items()}
    extra = {key: names for key, names in extra.items() if names}
    assert not extra, f"imports from service outside service.protocol that are not named here: {extra}"
    assert found == BEYOND_PROTOCOL, "a named import is gone: take it out of BEYOND_PROTOCOL"


# ------------------------------------------------------------------------------------------- the whole graph

PROJECT = ("service", "clients", "trainer", "bench")


def _module_files() -> dict[str, Path]:
    """Every project module by dotted name (a package by its `__init__.py`)."""
    files: dict[str, Path] = {}
    for package in PROJECT:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return files


def _import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere in its file (inside functions and `TYPE_CHECKING`
    blocks included). `from a.b import c` reads the module `a.b.c` when there is one, else `a.b`; a package's
    `__init__` counts only where the package itself is named."""
    files = _module_files()

    def known(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        found: set[str | None] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found.update(known(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    base = ".".join([*parts[: len(parts) - node.level + 1], *([base] if base else [])])
                for alias in node.names:
                    found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in files else known(base))
        graph[module] = {m for m in found if m is not None and m != module}
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as its path (first module repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = 1
        path.append(module)
        for dep in sorted(graph.get(module, ())):
            if state.get(dep) == 1:
                return [*path[path.index(dep) :], dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        path.pop()
        state[module] = 2
        return None

    for module in sorted(graph):
        if module not in state and (cycle := visit(module)):
            return cycle
    return None


def test_the_cycle_finder_reports_the_path():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]


def test_no_import_circle_anywhere():
    graph = _import_graph()
    assert {"service.app", "clients.http", "trainer.export", "bench.common"} <= graph.keys()
    assert "trainer.ood" in graph["trainer.export"] and "service.zenoh_channel" in graph["service.app"]
    assert "trainer.experiments.robotic.protocol" in graph["trainer.experiments.robotic.ablation"]
    cycle = _find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])
