"""Generalized barycentric coordinates: pure functions of (points, cage) -> coordinates.

Importing this package registers every coordinate type with `cagejax.bind`.
"""

from ._bbw import bbw as bbw
from ._green import green as green
from ._green import green_deform as green_deform
from ._harmonic import harmonic as harmonic
from ._lbc import LBCConfig as LBCConfig  # noqa: E501
from ._lbc import LBCError as LBCError
from ._lbc import lbc as lbc
from ._lbc import prepare_lbc as prepare_lbc
from ._lbc import solve_lbc as solve_lbc
from .._errors import OutsideCageError as OutsideCageError
from ._mec import mec as mec
from ._mlc import mlc as mlc
from ._mvc import mvc as mvc
from ._newton import NewtonConfig as NewtonConfig
from ._pmvc import pmvc as pmvc
from ._qgc import qgc as qgc
from ._qgc import qgc_deform as qgc_deform
from ._qmvc import qmvc as qmvc
from ._sbc import sbc as sbc
from ._somigliana import somigliana as somigliana
from ._somigliana import somigliana_deform as somigliana_deform
from ._types import CoordinateType as CoordinateType

from ._types import _value_class  # isort: skip

# the curated exports: one value class per registered coordinate type, named after it (acronyms of
# up to four letters in capitals, words capitalized)
MVC, SBC, PMVC, QMVC, Green, QGC, Somigliana, MEC, MLC, Harmonic, BBW, LBC = (
    _value_class(name, name.upper() if len(name) <= 4 else name.capitalize())
    for name in ("mvc", "sbc", "pmvc", "qmvc", "green", "qgc", "somigliana", "mec", "mlc", "harmonic", "bbw", "lbc")
)
del _value_class
