"""The layout's import rules: the service never imports torch (its image has none)."""

import pkgutil
import subprocess
import sys

import service


def test_no_service_module_imports_torch():
    modules = sorted(m.name for m in pkgutil.walk_packages(service.__path__, prefix="service."))
    assert "service.sampler" in modules and "service.app" in modules
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False", f"a service module imported torch (modules: {modules})"
