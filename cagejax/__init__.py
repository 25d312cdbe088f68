"""cagejax: cage-based deformation of 3D geometry in JAX.

Bind a model to a cage once (`bind`), then pose it for any deformed cage
(`Binding.deform`): jit-able, vmap-able over batches of cages, and differentiable.
"""

import importlib
from typing import TYPE_CHECKING

# Names are imported on first use (PEP 562), so that `import cagejax` and the command line's
# start are cheap (no JAX import until something needs it) and a Ctrl-C while the command
# line starts is reported like one during its work.
_SUBMODULES = ("augment", "cages", "cli", "coordinates", "embedding", "fit", "multicage", "shapes", "skeleton", "viz")
_EXPORTS = {
    "animate": "._animate",
    "save_animation": "._animate",
    "Binding": "._binding",
    "BindingError": "._binding",
    "bind": "._binding",
    "load_binding": "._binding",
    "Cage": "._cage",
    "CageError": "._cage",
    "orient_faces": "._cage",
    "validate_cage": "._cage",
    "CagejaxError": "._errors",
    "OptionError": "._errors",
    "OutsideCageError": "._errors",
    "SolverError": "._errors",
    "Mesh": "._io",
    "MeshFormatError": "._io",
    "OutputPathError": "._io",
    "load_cage": "._io",
    "load_mesh": "._io",
    "save_cage": "._io",
    "save_mesh": "._io",
    "lbs_deform": "._lbs",
    "lbs_matrix": "._lbs",
    "lbs_pose_translations": "._lbs",
    "stack_transforms": "._lbs",
    "translation_transforms": "._lbs",
    "Method": "._registry",
    "MethodProperties": "._registry",
    "Option": "._registry",
    "get_method": "._registry",
    "methods": "._registry",
    "register": "._registry",
    "view": "._view",
    "AnimationError": "._animate",
    "LBCError": ".coordinates",
    "NonPlanarFaceError": ".coordinates._sbc",
    "EmbeddingError": ".embedding",
    "TetMeshFormatError": ".embedding",
    "MultiCageError": ".multicage",
    "SkeletonError": ".skeleton",
}
__all__ = sorted((*_SUBMODULES, *_EXPORTS))


def __getattr__(name: str):
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("cagejax")
        except PackageNotFoundError:  # running from a source tree
            return "0.0.0"
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cagejax' has no attribute {name!r}")


def __dir__():
    return __all__


if TYPE_CHECKING:
    from . import augment as augment
    from . import cages as cages
    from . import coordinates as coordinates
    from . import fit as fit
    from . import multicage as multicage
    from . import skeleton as skeleton
    from . import viz as viz
    from ._animate import animate as animate
    from ._animate import save_animation as save_animation
    from ._binding import Binding as Binding
    from ._binding import BindingError as BindingError
    from ._binding import bind as bind
    from ._binding import load_binding as load_binding
    from ._cage import Cage as Cage
    from ._cage import CageError as CageError
    from ._cage import orient_faces as orient_faces
    from ._cage import validate_cage as validate_cage
    from ._errors import CagejaxError as CagejaxError
    from ._errors import OptionError as OptionError
    from ._errors import OutsideCageError as OutsideCageError
    from ._errors import SolverError as SolverError
    from ._io import Mesh as Mesh
    from ._io import MeshFormatError as MeshFormatError
    from ._io import OutputPathError as OutputPathError
    from ._io import load_cage as load_cage
    from ._io import load_mesh as load_mesh
    from ._io import save_cage as save_cage
    from ._io import save_mesh as save_mesh
    from ._lbs import lbs_deform as lbs_deform
    from ._lbs import lbs_matrix as lbs_matrix
    from ._lbs import lbs_pose_translations as lbs_pose_translations
    from ._lbs import stack_transforms as stack_transforms
    from ._lbs import translation_transforms as translation_transforms
    from ._registry import Method as Method
    from ._registry import MethodProperties as MethodProperties
    from ._registry import Option as Option
    from ._registry import get_method as get_method
    from ._registry import methods as methods
    from ._registry import register as register
    from ._view import view as view
    from ._animate import AnimationError as AnimationError
    from .coordinates import LBCError as LBCError
    from .coordinates._sbc import NonPlanarFaceError as NonPlanarFaceError
    from .embedding import EmbeddingError as EmbeddingError
    from .embedding import TetMeshFormatError as TetMeshFormatError
    from .multicage import MultiCageError as MultiCageError
    from .skeleton import SkeletonError as SkeletonError
