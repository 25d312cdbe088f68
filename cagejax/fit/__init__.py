"""Gradient-based cage fitting: find the (deformed or rest) cage that best explains a target shape.

`fit_cage` optimizes the *deformed* cage vertices `C'` of a `Binding` so that the posed model
`binding.deform(C')` matches a target: points in correspondence, an unordered point cloud or
scan (Chamfer), or a triangle mesh (point to surface), with optional point constraints, cage
priors (Laplacian smoothness, edge-length preservation, as-rigid-as-possible) and a reflective
symmetry. Unordered targets use the scan solver by default (`ScanSchedule`): a similarity
pre-alignment, then ICP-style stages with host KD-tree matches and L-BFGS, an ARAP prior that
relaxes coarse to fine; robust penalties for outliers; a one-sided loss for partial scans.

`fit_rest_cage` optimizes the *rest* cage of a pointwise coordinate type, re-binding inside the
loss, e.g. to tighten a cage around a model while a signed-distance penalty keeps every model
point inside it.

Losses are scale free: distances are divided by the rest cage's bounding-box diagonal `L`, and
the optimizers work on the displacement `(C - C_0) / L`.
"""

from ._fit_cage import FitObjective as FitObjective
from ._fit_cage import fit_cage as fit_cage
from ._fit_cage import fitting_loss as fitting_loss
from ._losses import LOSSES as LOSSES
from ._losses import ROBUST as ROBUST
from ._losses import point_triangle_sq_distance as point_triangle_sq_distance
from ._losses import robust_mean as robust_mean
from ._losses import signed_distance as signed_distance
from ._losses import winding_number as winding_number
from ._optimize import FitResult as FitResult
from ._regularizers import CageTopology as CageTopology
from ._regularizers import edge_length_energy as edge_length_energy
from ._regularizers import laplacian as laplacian
from ._regularizers import mirror_map as mirror_map
from ._regularizers import rigidity_energy as rigidity_energy
from ._regularizers import smoothness_energy as smoothness_energy
from ._rest import fit_rest_cage as fit_rest_cage
from ._scan import ScanSchedule as ScanSchedule
from ._scan import align_to_scan as align_to_scan
from ._scan import similarity_transform as similarity_transform

__all__ = [
    "LOSSES",
    "ROBUST",
    "CageTopology",
    "FitObjective",
    "FitResult",
    "ScanSchedule",
    "align_to_scan",
    "edge_length_energy",
    "fit_cage",
    "fit_rest_cage",
    "fitting_loss",
    "laplacian",
    "mirror_map",
    "point_triangle_sq_distance",
    "rigidity_energy",
    "robust_mean",
    "signed_distance",
    "similarity_transform",
    "smoothness_energy",
    "winding_number",
]
