"""tailorme: the TailorMe anatomically constrained volumetric human shape model, in Python.

Data flows population -> Cartesian product (volumetric deformation transfer) -> latent model
-> fit/edit -> post-processing -> export. The unit that flows is :class:`Layers`.
"""

from .errors import InvalidInputError, MeshFormatError, TailorMeError, TemplateNotFoundError
from .layers import Layers
from .template import Template, load_template

__version__ = "0.1.0"

__all__ = [
    "Layers", "Template", "load_template", "TailorMeError", "InvalidInputError",
    "MeshFormatError", "TemplateNotFoundError", "__version__",
]
