"""iavca: reposition individualized finite-element human body models with complete anatomy.

The public API::

    import iavca
    model = iavca.read_model("body.k")          # LS-DYNA, .npz, .vtu, .xdmf, .inp, .msh
    report = iavca.quality.assess(model)
    iavca.write_model(model, "body.vtu")
"""

from . import quality
from ._version import __version__
from .errors import IavcaError
from .io import read_model, write_model
from .model import FEModel, NodeSet, Part, RawKeyword
from .plugins import create_plugin_manager

__all__ = [
    "FEModel",
    "IavcaError",
    "NodeSet",
    "Part",
    "RawKeyword",
    "__version__",
    "create_plugin_manager",
    "quality",
    "read_model",
    "write_model",
]
