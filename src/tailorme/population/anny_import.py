"""Importing Anny (PyPI ``anny``) without PyTorch's compiler stack.

Anny's dependency ``roma`` wraps two of its autograd functions in ``torch._dynamo.disable`` when
it is imported, and importing ``torch._dynamo`` for that loads sympy, torch.fx and the compiler:
1.2 s of every cold pose step and registration on 2 cores, against 0.05 s for Anny itself
(measured, PyTorch 2.13). Nothing here compiles, and in eager mode the wrapper returns the
function unchanged. So while Anny and roma are imported (and only then: in a process with one
Python thread, neither imported yet, ``torch._dynamo`` not loaded), ``torch._dynamo`` is a
stand-in whose ``disable`` returns the function it is given; the real module loads as usual the
first time anything asks for it afterwards. Should the import ask the stand-in for anything
else, the partial import is dropped and Anny is imported plainly.
"""

from __future__ import annotations

import sys
import threading
import types


def _disable(fn=None, recursive=True, **kwargs):
    """The stand-in's ``torch._dynamo.disable``: eager code, nothing to keep dynamo out of."""
    return fn if fn is not None else (lambda f: f)


def _drop(prefixes) -> None:
    for name in [m for m in sys.modules if m.split(".")[0] in prefixes]:
        del sys.modules[name]


def import_anny():
    """The ``anny`` module (see the module notes); its ``ImportError`` as it is."""
    if "anny" in sys.modules:
        return sys.modules["anny"]
    import torch

    if ("torch._dynamo" in sys.modules or "roma" in sys.modules
            or threading.active_count() > 1 or "_dynamo" in vars(torch)):
        import anny
        return anny
    stand_in = types.ModuleType("torch._dynamo")
    stand_in.disable = _disable
    sys.modules["torch._dynamo"], torch._dynamo = stand_in, stand_in
    try:
        import anny
    except Exception:  # the stand-in did not serve (or Anny is missing: raised again below)
        anny = None
    finally:
        if sys.modules.get("torch._dynamo") is stand_in:
            del sys.modules["torch._dynamo"]
        if vars(torch).get("_dynamo") is stand_in:
            del torch._dynamo
    if anny is None:
        _drop(("anny", "roma"))
        import anny
    return anny


def import_roma():
    """The ``roma`` module, imported the way :func:`import_anny` imports it."""
    import_anny()
    import roma
    return roma
