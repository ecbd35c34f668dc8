"""The layout's import rules, one test per arrow of docs/architecture.md (trainer -> clients -> service, and
the protocol layer both ends of the wire import): the service never imports torch (its image has none), clients
or trainer; clients never import trainer, torch or ONNX Runtime; the protocol pulls in neither FastAPI nor ONNX
Runtime nor other service modules (clients import it as they are)."""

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
