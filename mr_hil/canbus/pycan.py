"""`import can` without asammdf: python-can's MF4 support loaded when an MF4 log is first opened.

python-can's `can/__init__.py` imports every log format, and `can.io.mf4` imports asammdf (and, through
it, pandas) at once: 0.45 s of a controller's 0.65 s start, for a log format most runs never open.
`defer_mf4()` (called by the command-line layer before anything imports python-can) lets
`can.io.mf4` load as python-can loads it where asammdf is not installed, and makes its
`MF4Writer`/`MF4Reader` finish the job when one is made: the module is re-executed in place with
asammdf importable, so the classes python-can has already handed out (its writer and reader tables,
`can.MF4Writer`) see asammdf from then on. Nothing changes for a process that imported python-can or
asammdf before. docs/guide/startup.md says why.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import sys

MODULE = "can.io.mf4"


def defer_mf4() -> None:
    """Have the next `import can` leave asammdf alone until an MF4 log is opened (idempotent)."""
    if "can" in sys.modules or "asammdf" in sys.modules or any(isinstance(f, _Finder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _Finder())


class _Finder:  # a meta path finder (not importlib.abc's: importing that costs 7 ms)
    """Finds can.io.mf4 once, through the usual path finder, with a loader that hides asammdf."""

    def find_spec(self, name, path, target=None):
        if name != MODULE:
            return None
        sys.meta_path.remove(self)  # once: a later reload finds the module the usual way
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _HidingLoader(spec.loader)
        return spec


class _HidingLoader:  # a loader: create_module and exec_module
    def __init__(self, loader):
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        sys.modules["asammdf"] = None  # an ImportError inside the module: its `except ImportError` branch
        try:
            self.loader.exec_module(module)
        finally:
            if sys.modules.get("asammdf", 0) is None:
                del sys.modules["asammdf"]
        for cls in (module.MF4Writer, module.MF4Reader):
            cls.__init__ = _completing(cls.__init__, module)


def _completing(init, module):
    def __init__(self, *args, **kwargs):
        complete(module)
        init(self, *args, **kwargs)

    __init__.__wrapped__ = init
    return __init__


def complete(module=None) -> None:
    """python-can's MF4 module with asammdf, where asammdf is installed (re-executed in place, once)."""
    module = module or sys.modules.get(MODULE)
    if module is None or getattr(module, "asammdf", None) is not None:
        return
    try:
        import asammdf  # noqa: F401  # lazy: the point of this module (0.45 s with pandas)
    except ImportError:
        return  # python-can's own error ("asammdf was not found") follows from the class
    importlib.reload(module)
