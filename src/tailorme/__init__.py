"""tailorme: the TailorMe anatomically constrained volumetric human shape model, in Python.

Data flows scan -> template topology -> latent model (fit, edit) -> post-processing -> export,
and, for training, population -> Cartesian product (volumetric deformation transfer) ->
quadruplets -> network. The unit that flows is :class:`Layers` (skeleton wrap, skin).

The front door (everything a user needs, imported lazily so ``import tailorme`` stays light)::

    import tailorme
    model = tailorme.TailorMe.load("female")
    pipe = tailorme.Pipeline(model, edit_config=tailorme.EditConfig(local=True))
    out = pipe.edit(skin, tailorme.EditRequest(changes={"waist": -0.05}))
    out.summary()["quality"]["passed"]

Subpackages are the system's stages, each importing only those below it
(``mesh`` < ``core`` < ``population`` < ``learn`` < ``shape`` < ``app``; ``errors`` and
``cache`` sit under all of them).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "InvalidInputError": "tailorme.errors",
    "MeshFormatError": "tailorme.errors",
    "TailorMeError": "tailorme.errors",
    "TemplateNotFoundError": "tailorme.errors",
    "Sex": "tailorme.core.sex",
    "Template": "tailorme.core.template",
    "load_template": "tailorme.core.template",
    "Layers": "tailorme.core.layers",
    "LatentLayout": "tailorme.learn.latent",
    "measure": "tailorme.core.measure",
    "MEASUREMENTS": "tailorme.core.measure",
    "read_mesh": "tailorme.core.io",
    "load_scan": "tailorme.core.meshio",
    "write_mesh": "tailorme.core.io",
    "VolumetricTransfer": "tailorme.population.transfer",
    "TailorMe": "tailorme.shape.model",
    "ModelCard": "tailorme.shape.card",
    "FitConfig": "tailorme.shape.fit",
    "EditRequest": "tailorme.shape.edit",
    "EditConfig": "tailorme.shape.edit",
    "PostConfig": "tailorme.shape.post",
    "CollisionConfig": "tailorme.core.collision",
    "Pipeline": "tailorme.shape.pipeline",
    "Outcome": "tailorme.shape.pipeline",
    "EitherSex": "tailorme.shape.pipeline",
    "export_body": "tailorme.shape.export",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'tailorme' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
