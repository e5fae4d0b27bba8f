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

The same stack is loaded by the first ``torch.broadcast_shapes`` call (``torch._refs`` imports
torch.fx's symbolic shapes and sympy there: 0.4 s), and roma calls it in every affine
transform it builds, which Anny's rest model and kinematics do. Once imported, roma's
transforms take their batch shape from :func:`_batch_shape` (the same broadcast of two plain
shapes, in Python; torch's raises the same way roma's own assertion does before it).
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


def _batch_shape(a, b):
    """``torch.broadcast_shapes(a, b)`` of two shapes of one length, each pair of sizes equal
    or one of them 1 (what roma asserts before it asks)."""
    import torch

    return torch.Size(x if y == 1 else y for x, y in zip(a, b))


def _affine_init(self, linear, translation):
    """roma's ``_BaseAffine.__init__`` (roma 1.x) with :func:`_batch_shape`."""
    self.linear, self.translation = linear, translation
    a, b = tuple(linear.shape[: -self._linear_ndim]), tuple(translation.shape[:-1])
    assert len(a) == len(b) and all(x == y or x == 1 or y == 1 for x, y in zip(a, b)), (
        "Linear and translation parts should have the same number of batch dimensions, with "
        f"broadcastable sizes (got {a} and {b}).")
    self.batch_shape = _batch_shape(a, b)


def _shapes_in_python(roma) -> None:
    """roma's transforms broadcast their batch shapes with :func:`_affine_init` (the module
    notes), where roma's own initialiser is the one this replaces."""
    base = getattr(getattr(roma, "transforms", None), "_BaseAffine", None)
    init = getattr(base, "__init__", None)
    code = getattr(init, "__code__", None)
    if (code is not None and init is not _affine_init and "broadcast_shapes" in code.co_names
            and code.co_varnames[:3] == ("self", "linear", "translation")):
        base.__init__ = _affine_init


def import_anny():
    """The ``anny`` module (see the module notes); its ``ImportError`` as it is."""
    if "anny" in sys.modules:
        return sys.modules["anny"]
    anny = _import_anny()
    _shapes_in_python(sys.modules["roma"])
    return anny


def _import_anny():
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
