"""Volumetric embeddings: tet meshes of the cage interior and the FEM machinery on them.

Energy-based coordinates (harmonic coordinates, bounded biharmonic weights, local barycentric
coordinates) are solved on a tetrahedral mesh of the cage interior whose first `c` vertices are
the cage vertices. This package is host-side (NumPy / SciPy / libigl / pytetwild): it builds
arrays once, and jitted code only consumes them.

- `tetrahedralize` (`_tetrahedralize`): pytetwild (fTetWild) mesh of the cage interior, fixed up
  so that the cage vertices are exactly its first `c` vertices and every boundary vertex lies on
  the cage.
- `boundary_conditions`, `conform_embedding` (`_boundary`): Dirichlet values of the cage's hat
  functions at the mesh vertices; the one boundary policy for a given tet mesh (boundary vertices
  within `boundary_tol` of the cage are snapped onto it with a warning, farther ones are refused).
- `cotangent_laplacian`, `mass_matrix` (`_fem`): linear FEM operators (libigl's sign conventions),
  built from the one P1 gradient / stiffness assembly.
- `locate`, `interpolate` (`_locate`): point location in the tet mesh (uniform grid of tet
  bounding boxes) and barycentric interpolation of vertex values to arbitrary points.
- `harmonic_solve` (`_solve`): the Dirichlet problem `L h = 0` with a JAX custom VJP.
- `save_tet_mesh`, `load_tet_mesh` (`_meshio`): gmsh `.msh` and medit `.mesh` files.
- `prepare_embedding`, `EMBEDDING_OPTIONS` (`_prepare`): what the energy-based coordinate types
  share (mesh, Dirichlet data, options, registration).
"""

from ._boundary import DEFAULT_BOUNDARY_TOL as DEFAULT_BOUNDARY_TOL
from ._boundary import boundary_conditions as boundary_conditions
from ._boundary import check_boundary_covered as check_boundary_covered
from ._boundary import conform_embedding as conform_embedding
from ._errors import EmbeddingError as EmbeddingError
from ._fem import assemble as assemble
from ._fem import boundary_faces as boundary_faces
from ._fem import cotangent_laplacian as cotangent_laplacian
from ._fem import mass_matrix as mass_matrix
from ._fem import p1_gradients as p1_gradients
from ._fem import stiffness_matrix as stiffness_matrix
from ._fem import tet_volumes as tet_volumes
from ._locate import interpolate as interpolate
from ._locate import locate as locate
from ._meshio import TetMeshFormatError as TetMeshFormatError
from ._meshio import load_tet_mesh as load_tet_mesh
from ._meshio import save_tet_mesh as save_tet_mesh
from ._prepare import EMBEDDING_OPTIONS as EMBEDDING_OPTIONS
from ._prepare import HANDLES as HANDLES
from ._prepare import mesh_compute as mesh_compute
from ._prepare import prepare_embedding as prepare_embedding
from ._prepare import register_embedding_method as register_embedding_method
from ._solve import DirichletSolver as DirichletSolver
from ._solve import harmonic_solve as harmonic_solve
from ._solve import lu_solve_columns as lu_solve_columns
from ._tetrahedralize import embed_cage_vertices as embed_cage_vertices
from ._tetrahedralize import tetrahedralize as tetrahedralize

__all__ = [
    "DirichletSolver",
    "EmbeddingError",
    "TetMeshFormatError",
    "boundary_conditions",
    "boundary_faces",
    "check_boundary_covered",
    "conform_embedding",
    "cotangent_laplacian",
    "embed_cage_vertices",
    "harmonic_solve",
    "interpolate",
    "load_tet_mesh",
    "locate",
    "mass_matrix",
    "prepare_embedding",
    "save_tet_mesh",
    "tet_volumes",
    "tetrahedralize",
]
