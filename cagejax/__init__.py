"""cagejax: cage-based deformation of 3D geometry in JAX.

Bind a model to a cage once (`bind`), then pose it for any deformed cage
(`Binding.deform`): jit-able, vmap-able over batches of cages, and differentiable.
"""

from importlib.metadata import PackageNotFoundError, version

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

from ._animate import AnimationError as AnimationError  # isort: skip
from .coordinates import LBCError as LBCError  # isort: skip
from .coordinates._sbc import NonPlanarFaceError as NonPlanarFaceError  # isort: skip
from .embedding import EmbeddingError as EmbeddingError  # isort: skip
from .embedding import TetMeshFormatError as TetMeshFormatError  # isort: skip
from .multicage import MultiCageError as MultiCageError  # isort: skip
from .skeleton import SkeletonError as SkeletonError  # isort: skip

try:
    __version__ = version("cagejax")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
