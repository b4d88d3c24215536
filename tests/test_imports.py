"""Every dexmpc module imports on its own: an import cycle shows up as an ImportError for the
module that starts it, whichever module a caller happens to import first."""

import pkgutil
import subprocess
import sys

from conftest import REPO_ROOT

import dexmpc

# In one fresh interpreter, each module is imported with no dexmpc module loaded before it
# (third-party packages stay loaded: only the package's own import order matters for a cycle).
IMPORT_EACH = """
import importlib, sys
failed = []
for name in sys.argv[1:]:
    for loaded in [m for m in sys.modules if m == "dexmpc" or m.startswith("dexmpc.")]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed.append(f"{name}: {type(exc).__name__}: {exc}")
print("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_every_module_imports_first_in_a_fresh_interpreter():
    modules = pkgutil.walk_packages(dexmpc.__path__, "dexmpc.")
    names = ["dexmpc", *(m.name for m in modules if not m.name.endswith("__main__"))]  # __main__ runs the CLI
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_EACH, *names],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]


def test_only_the_command_line_imports_the_command_line():
    """dexmpc.cli sits on top: no other module (vlm, tuning, runtime ...) imports it, so the library
    works without argparse types and a cli change cannot break it."""
    modules = pkgutil.walk_packages(dexmpc.__path__, "dexmpc.")
    names = [m.name for m in modules if not m.name.startswith("dexmpc.cli") and not m.name.endswith("__main__")]
    script = "import importlib, sys\nfor name in sys.argv[1:]: importlib.import_module(name)\n"
    script += "print(sorted(m for m in sys.modules if m.startswith('dexmpc.cli')))"
    done = subprocess.run(
        [sys.executable, "-c", script, *names], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]"
