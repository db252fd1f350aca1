"""Import the `lcm` package, and say in one line what is missing when it cannot load.

The `lcm` wheel from PyPI links the system's GLib (`libglib-2.0.so.0`), which a minimal Debian or Raspberry Pi
OS Lite may lack. Then `import lcm` fails with `No module named 'lcm.Release'`: the package's own fallback for
Windows build folders hides the real error, a failed `dlopen` of its native module. `import_lcm()` loads that
native module itself when the import fails, reads the loader's message, and raises `LcmUnavailable` naming the
missing library and the apt package that brings it.

Everything that opens an LCM bus (the adapter, the recorder, `bridge serve --lcm`) imports `lcm` through here,
and `steinswarm --version` reports `lcm_problem()`.
"""

from __future__ import annotations

import ctypes
import importlib.util
import re
from pathlib import Path
from types import ModuleType

from hw.errors import HwError

# Shared libraries the lcm wheel links from the system, and the Debian / Raspberry Pi OS package of each.
SYSTEM_PACKAGES = {"libglib-2.0.so.0": "libglib2.0-0", "libpcre2-8.so.0": "libpcre2-8-0"}


class LcmUnavailable(HwError, ImportError):
    """The `lcm` package is not installed, or its native module cannot load (a system library is missing)."""


def _native_module() -> Path | None:
    """Path of the lcm package's compiled `_lcm` module, without importing the package."""
    spec = importlib.util.find_spec("lcm")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        found = sorted(Path(folder).glob("_lcm*.so")) + sorted(Path(folder).glob("_lcm*.pyd"))
        if found:
            return found[0]
    return None


def diagnose(error: BaseException) -> str:
    """One line that says why `import lcm` failed and what to install."""
    if importlib.util.find_spec("lcm") is None:
        return "the lcm package is not installed (pip install 'lcm>=1.5.1')"
    native = _native_module()
    if native is None:
        return f"the lcm package has no native module _lcm ({error}); reinstall it (pip install --force-reinstall lcm)"
    try:
        ctypes.CDLL(str(native))
    except OSError as exc:
        text = str(exc)
        match = re.search(r"(lib[\w.+-]+\.so[\w.]*): cannot open shared object file", text)
        if match:
            lib = match[1]
            apt = SYSTEM_PACKAGES.get(lib)
            fix = f"sudo apt install {apt}" if apt else f"install the system package that provides {lib}"
            return f"LCM cannot load: its native module needs the system library {lib} ({fix})"
        return f"LCM cannot load its native module {native.name}: {text}"
    return f"import lcm failed: {error}"


def import_lcm() -> ModuleType:
    """`import lcm`, or `LcmUnavailable` with a one-line diagnosis."""
    try:
        import lcm
    except ImportError as exc:
        raise LcmUnavailable(diagnose(exc)) from exc
    return lcm


def lcm_problem() -> str | None:
    """None when `lcm` imports, else the one-line diagnosis."""
    try:
        import_lcm()
    except LcmUnavailable as exc:
        return str(exc)
    return None
