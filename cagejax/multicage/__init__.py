"""Multilevel cages after *Cages (González García, Paradinas, Coll, Patow, CGF 2013).

A model is enclosed by a union of **leaf cages** with disjoint interiors that share vertices (and
faces) where they touch; together they span an **enclosing cage** (the union without the shared
faces). Each leaf binds the points it contains with its own coordinate type. Near the faces that
two leaves share, the leaves' deformations are blended into that of the enclosing cage, whose
coordinates are smooth across the shared faces:

    x' = beta(t) f_leaf(x) + (1 - beta(t)) f_enclosing(x),   beta(t) = 6t^5 - 15t^4 + 10t^3,

with `d` the distance from `x` to the shared faces of its leaf and `t = min(d / h, 1)`; `h` is
`blend_width` times the bounding-box diagonal. `beta` is C2 with `beta(0) = beta'(0) = 0` and
`beta(1) = 1`, `beta'(1) = 0`, so the result is the leaf's own deformation beyond `h` (exactly)
and C1 across the shared faces, where each leaf alone is only C0 (MVC) or discontinuous (Green).
(The distance is C1 wherever its nearest point on the shared faces is unique, e.g. throughout
the blend zone of a flat interface wider than `h`; at the medial axis of a curved or folded
interface the blend is C0.)
(Blending the two leaves' deformations with each other instead would keep each leaf's own
kink at the shared face, where MVC is only C0 and Green coordinates jump; the enclosing cage has
no face there, which is why it is the blend partner.)

`MultiCage.parent(cage)` adds a coarser control cage above the leaves: the leaf vertices are bound
to it, so that moving the coarse cage moves the leaves and the model, and offsets of leaf vertices
refine the result locally.

Cost: each leaf's binding holds the weights of its own points against its own vertices, and the
enclosing cage's binding those of the blend zone; `MultiBinding.deform` poses each leaf, blends,
and puts every point in place with one gather, so a pose costs `sum_k n_k c_k + n_blend c_enc`
multiply-adds (points `n_k` and vertices `c_k` of leaf `k`), not every point against every leaf.
`bind` computes winding numbers (the leaf of each point) and distances to the shared faces (the
blend weights) on the device; the leaf labels come to the host once, since they size each leaf's
binding (JAX shapes are static). Validating a `MultiCage` is host geometry (libigl).
`box_grid` builds a multicage of unit boxes (tests, benchmarks).
"""

from ._binding import MultiBinding, bind, blend_profile, load
from ._cage import MultiCage, MultiCageError, box_grid, split_by_plane

__all__ = [
    "MultiBinding",
    "MultiCage",
    "MultiCageError",
    "bind",
    "box_grid",
    "blend_profile",
    "load",
    "split_by_plane",
]
