"""The layout's import rules, one test per arrow of docs/architecture.md (trainer -> clients -> service, and
the protocol layer that both ends of the wire import): the service never imports torch (its image has none),
the protocol pulls in neither FastAPI nor ONNX Runtime (clients import it as they are)."""

import pkgutil
import subprocess
import sys

import service
import service.protocol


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
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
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
