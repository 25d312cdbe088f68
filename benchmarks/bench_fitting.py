"""Cage fitting to unordered scans: the scan solver of `fit_cage` against today's dense Adam fit.

    python benchmarks/bench_fitting.py            # Spot, a creature and a blob, 5,000-point clouds
    python benchmarks/bench_fitting.py --smoke    # seconds, for CI

Cases: a model bound to its cage with MVC, deformed by a known cage (a smooth large deformation:
one end turns about a side axis, a gentle twist and two broad bumps, no folds; scaled so the mean
cage-vertex displacement is 8% of the cage diagonal), then 5,000 of the deformed model's vertices
in random order: clean, with Gaussian noise (0.2% of the diagonal per coordinate), or with 5% of
them replaced by outliers uniform in the bounding box, or a partial scan (the half of the
points on one side of a plane); `sampled` is 5,000 points uniform on the deformed surface instead
(a scan samples the surface, not the model's vertices). Models: Spot subdivided once (11,714
vertices, its 120-vertex cage), a four-legged creature with a head, ears and a tail (11,462
vertices, an 80-vertex cage from `cages.generate`), and a lumpy asymmetric blob (10,242 vertices,
a 58-vertex box cage of 6 x 2 x 2 quads): a smooth surface with few features, where a scan fixes
the surface but hardly its tangential motion.

Errors are relative to the cage diagonal: `cage` the largest vertex error against the true cage,
`model` the symmetric Hausdorff distance between the posed and the true deformed vertex sets (the
goal's measure), `surface` that between the two posed meshes as surfaces (each one's vertices to
the other's triangles): where `model` is well above `surface`, the fitted model has the right
shape but slid along it.
Times are wall seconds of a second call (compiled), `x bind` the ratio to the warm MVC bind of
the same model measured in this run (`cold s`: the first call, with compilation). The dense
Adam reference (`fit_cage(binding, cloud, loss="chamfer", solver="descent", optimizer="adam",
steps=500, smoothness=1e-3)`) runs a few of its 500 steps; its `s` is projected to 500 steps and
its errors are those after the steps run. The goal:
model 5e-3, cage 2e-2 within 100x the bind time, twice that with noise or outliers.

A second table fits the clean clouds of several known deformations of each model (`--deformations`,
seeds 0, 1, ...) with the defaults and with `robust=True`: one deformation says little, because
whether a limb ends in the right place depends on the deformation. Its `chamfer / truth's` is
the Chamfer distance of the fitted model to the cloud over that of the true deformed model:
below 1, the fit is a better minimizer of the objective than the truth, and what error remains
is the objective's (a cloud of 5,000 of the model's vertices), not the solver's.

The nearest-neighbour table times one matching both ways (posed model to cloud and back) with
SciPy's KD-tree on the host against the dense chunked JAX search that the descent solver uses.

Measured on the otherwise idle 2-core machine (MVC bind warm: Spot 0.25 s, creature 0.31 s, blob
0.14 s; this VM's speed varies from run to run: 0.25-0.87 s for the same Spot bind in different
runs, with the scan fits taking 10-28 s):

    model     target    method                         cold s  s      x bind  cage      model err  surface err  seen err  goal
    --------  --------  -----------------------------  ------  -----  ------  --------  ---------  -----------  --------  -------------------
    spot      clean     descent adam, 10 of 500 steps  8.564   428.2  1745    0.1813    0.07514    0.07485                no (projected time)
    spot      clean     scan (defaults)                32.8    17.97  73.22   0.005304  0.002216   0.00131                yes
    spot      noise     scan (defaults)                17.01   15.48  63.05   0.01614   0.006615   0.003289               yes
    spot      outliers  scan (defaults)                14.47   15.26  62.16   0.9503    0.2111     0.2111                 no
    spot      outliers  scan robust=True               9.276   8.772  35.74   0.004565  0.002047   0.00113                yes
    spot      outliers  scan robust='trimmed'          27.98   12.83  52.27   0.02536   0.007455   0.001817               yes
    spot      noise     scan robust=True               8.086   6.998  28.51   0.01683   0.006642   0.003273               yes
    spot      partial   scan one_sided=True            16.62   6.812  27.75   0.258     0.1481     0.148        0.009462  no
    spot      partial   scan one_sided, trimmed        14.95   3.585  14.61   0.263     0.1508     0.1508       0.0121    no
    spot      sampled   scan (defaults)                15.75   16.08  65.51   0.03057   0.008367   0.008347               no
    spot      surface   point_to_surface (defaults)    37.28   16.06  65.43   0.07452   0.008257   0.006404               no
    creature  clean     descent adam, 10 of 500 steps  9.075   453.7  1485    0.2396    0.09256    0.09247                no (projected time)
    creature  clean     scan (defaults)                28.25   12.88  42.17   0.006076  0.003149   0.001153               yes
    creature  noise     scan (defaults)                13.58   12.88  42.15   0.01817   0.006901   0.004072               yes
    creature  outliers  scan (defaults)                14.54   15.27  50      1.153     0.2027     0.2027                 no
    creature  outliers  scan robust=True               8.309   8.371  27.4    0.008785  0.004837   0.0007978              yes
    creature  outliers  scan robust='trimmed'          25.27   11.06  36.2    0.0136    0.005586   0.0008466              yes
    creature  noise     scan robust=True               7.671   6.655  21.79   0.01817   0.006901   0.004072               yes
    creature  partial   scan one_sided=True            15.17   4.038  13.22   0.3248    0.1326     0.1326       0.08032   no
    creature  partial   scan one_sided, trimmed        14.5    3.481  11.4    0.2603    0.1031     0.103        0.05922   no
    creature  sampled   scan (defaults)                12.95   13.83  45.29   0.01447   0.005465   0.003508               no
    creature  surface   point_to_surface (defaults)    35.15   15.02  49.17   0.04369   0.007644   0.003279               no
    blob      clean     descent adam, 10 of 500 steps  8.759   438    3203    0.2579    0.02338    0.02266                no (projected time)
    blob      clean     scan (defaults)                26.84   10.82  79.12   0.07252   0.007663   0.0005547              no
    blob      noise     scan (defaults)                10.77   13.12  95.97   0.07485   0.009887   0.001253               no
    blob      outliers  scan (defaults)                14.07   14.64  107     0.0699    0.007494   0.0005633              no
    blob      outliers  scan robust=True               7.872   7.071  51.7    0.0699    0.007494   0.0005633              no
    blob      outliers  scan robust='trimmed'          25.79   12.76  93.29   0.07696   0.007682   0.0005992              no
    blob      noise     scan robust=True               6.004   5.723  41.85   0.0728    0.009813   0.001164               no
    blob      partial   scan one_sided=True            15.74   3.777  27.62   0.1448    0.04529    0.04525      0.03625   no
    blob      partial   scan one_sided, trimmed        16.37   2.795  20.44   0.1395    0.04139    0.04134      0.03233   no
    blob      sampled   scan (defaults)                11.43   11.05  80.79   0.06891   0.009691   0.0004273              no
    blob      surface   point_to_surface (defaults)    32.64   13.31  97.32   0.1138    0.009477   0.005374               no

    model     pairs         kd-tree s  dense jax s  dense / tree
    --------  ------------  ---------  -----------  ------------
    spot      11714 x 5000  0.01256    0.6444       51.28
    creature  11462 x 5000  0.01214    0.7265       59.85
    blob      10242 x 5000  0.01186    0.5949       50.15

The defaults and `robust=True` over five known deformations (seeds 0-4; the table above is
deformation 2 of Spot and 0 of the creature and the blob), clean clouds, bounds of the clean case:

    model     deformation  mean, max disp  method            s      x bind  cage      model err  surface err  chamfer / truth's  goal
    --------  -----------  --------------  ----------------  -----  ------  --------  ---------  -----------  -----------------  ----
    spot      0            0.080, 0.220    scan (defaults)   13.59  55.39   0.009422  0.003777   0.001885     0.9942             yes
    spot      0            0.080, 0.220    scan robust=True  6.578  26.8    0.009422  0.003777   0.001885     0.9942             yes
    spot      1            0.080, 0.233    scan (defaults)   13.85  56.42   0.02227   0.006786   0.004233     1.003              no
    spot      1            0.080, 0.233    scan robust=True  6.841  27.87   0.02227   0.006786   0.004233     1.003              no
    spot      2            0.080, 0.277    scan (defaults)   13.54  55.16   0.005304  0.002216   0.00131      0.9944             yes
    spot      2            0.080, 0.277    scan robust=True  7.119  29.01   0.02419   0.007465   0.001598     1.009              no
    spot      3            0.080, 0.233    scan (defaults)   14.25  58.08   0.005118  0.002236   0.001307     0.9941             yes
    spot      3            0.080, 0.233    scan robust=True  6.81   27.75   0.01861   0.007021   0.001633     1.005              no
    spot      4            0.080, 0.212    scan (defaults)   14.27  58.14   0.009614  0.004098   0.001893     0.9939             yes
    spot      4            0.080, 0.212    scan robust=True  7.329  29.86   0.009614  0.004098   0.001893     0.9939             yes
    creature  0            0.080, 0.309    scan (defaults)   13.36  43.75   0.006076  0.003149   0.001153     0.9954             yes
    creature  0            0.080, 0.309    scan robust=True  7.21   23.6    0.004584  0.002351   0.0005798    0.9957             yes
    creature  1            0.080, 0.284    scan (defaults)   13.94  45.65   0.00433   0.001349   0.0005167    0.9961             yes
    creature  1            0.080, 0.284    scan robust=True  7.583  24.82   0.00433   0.001349   0.0005167    0.9961             yes
    creature  2            0.080, 0.289    scan (defaults)   15.12  49.5    0.08323   0.01517    0.01461      1.033              no
    creature  2            0.080, 0.289    scan robust=True  7.689  25.17   0.08323   0.01517    0.01461      1.033              no
    creature  3            0.080, 0.287    scan (defaults)   14.06  46.03   0.007938  0.002567   0.001588     0.9943             yes
    creature  3            0.080, 0.287    scan robust=True  6.5    21.28   0.006001  0.001129   0.0006005    0.9954             yes
    creature  4            0.080, 0.307    scan (defaults)   12.07  39.5    0.003459  0.001429   0.0005063    0.9956             yes
    creature  4            0.080, 0.307    scan robust=True  6.356  20.81   0.003459  0.001429   0.0005063    0.9956             yes
    blob      0            0.080, 0.303    scan (defaults)   10.84  79.27   0.07252   0.007663   0.0005547    1.113              no
    blob      0            0.080, 0.303    scan robust=True  5.336  39.02   0.07252   0.007663   0.0005547    1.113              no
    blob      1            0.080, 0.279    scan (defaults)   11.2   81.89   0.06141   0.01204    0.001        1.205              no
    blob      1            0.080, 0.279    scan robust=True  5.986  43.77   0.07004   0.01159    0.001024     1.212              no
    blob      2            0.080, 0.328    scan (defaults)   11.96  87.45   0.06887   0.009428   0.0006441    1.135              no
    blob      2            0.080, 0.328    scan robust=True  5.92   43.29   0.06887   0.009428   0.0006441    1.135              no
    blob      3            0.080, 0.292    scan (defaults)   12.9   94.33   0.06784   0.009126   0.0006891    1.155              no
    blob      3            0.080, 0.292    scan robust=True  6.697  48.98   0.06784   0.009126   0.0006891    1.155              no
    blob      4            0.080, 0.291    scan (defaults)   13.59  99.34   0.08008   0.009534   0.0006658    1.158              no
    blob      4            0.080, 0.291    scan robust=True  5.667  41.44   0.08008   0.009534   0.0006658    1.158              no
    spot scan (defaults): goal met on 4 of 5 deformations; cage median 0.009422, worst 0.02227; model median 0.003777, worst 0.006786
    spot scan robust=True: goal met on 2 of 5 deformations; cage median 0.01861, worst 0.02419; model median 0.006786, worst 0.007465
    creature scan (defaults): goal met on 4 of 5 deformations; cage median 0.006076, worst 0.08323; model median 0.002567, worst 0.01517
    creature scan robust=True: goal met on 4 of 5 deformations; cage median 0.004584, worst 0.08323; model median 0.001429, worst 0.01517
    blob scan (defaults): goal met on 0 of 5 deformations; cage median 0.06887, worst 0.08008; model median 0.009428, worst 0.01204
    blob scan robust=True: goal met on 0 of 5 deformations; cage median 0.07004, worst 0.08008; model median 0.009428, worst 0.01159
"""

from __future__ import annotations

import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _timing import best_time, parser, print_table, setup  # noqa: E402


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues: `(n, 3, 3)` rotations about the unit `axis` by `angles (n,)`."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3)[None] + s * k[None] + (1 - c) * (k @ k)[None]


def _field(p, frame, alpha):
    c, half, e, side, sign, centres, vec, diag = frame
    s = sign * (p - c) @ e / half
    t = np.clip((s - 0.2) / 0.8, 0.0, 1.0)
    turn = alpha * t * t * (3 - 2 * t)  # smoothstep: the far end turns, the rest stays
    pivot = c + sign * 0.2 * half * e
    q = np.einsum("nij,nj->ni", _rotations(e, alpha * 0.3 * s), p - c) + c
    q = np.einsum("nij,nj->ni", _rotations(side, turn), q - pivot) + pivot
    g = np.exp(-np.sum((p[:, None] - centres[None]) ** 2, axis=-1) / (0.35 * diag) ** 2)
    return q + alpha * g @ vec


def deformed_cage(vertices: np.ndarray, seed: int, mean: float = 0.08) -> np.ndarray:
    """A known smooth large deformation of the cage vertices with the given mean displacement."""
    rng = np.random.default_rng(seed)
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    ext, diag = hi - lo, float(np.linalg.norm(hi - lo))
    long = int(np.argmax(ext))
    e = np.eye(3)[long]
    side = np.eye(3)[(long + 1 + rng.integers(2)) % 3]
    sign = rng.choice([-1.0, 1.0])
    centres = v[rng.choice(len(v), 2, replace=False)]
    vec = rng.normal(size=(2, 3))
    vec *= 0.08 * diag / np.linalg.norm(vec, axis=1, keepdims=True)
    frame = (0.5 * (lo + hi), 0.5 * ext[long], e, side, sign, centres, vec, diag)
    a, b = 0.0, 3.0
    for _ in range(50):  # bisection on the amplitude
        mid = 0.5 * (a + b)
        m = np.mean(np.linalg.norm(_field(v, frame, mid) - v, axis=1)) / diag
        a, b = (mid, b) if m < mean else (a, mid)
    return _field(v, frame, 0.5 * (a + b))


def hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    return float(max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max()))


def chamfer(points: np.ndarray, cloud: np.ndarray) -> float:
    """The symmetric Chamfer distance of `fit_cage` (mean squared nearest distances both ways)."""
    from scipy.spatial import cKDTree

    points, cloud = np.asarray(points, dtype=np.float64), np.asarray(cloud, dtype=np.float64)
    return float(np.mean(cKDTree(cloud).query(points)[0] ** 2) + np.mean(cKDTree(points).query(cloud)[0] ** 2))


def surface_hausdorff(a: np.ndarray, b: np.ndarray, faces: np.ndarray) -> float:
    """Symmetric Hausdorff distance between two poses `a`, `b` of one triangle mesh as surfaces:
    each one's vertices to the other's triangles (libigl's AABB tree). Unlike the distance between
    the vertex sets it does not see the model sliding along its own surface."""
    from cagejax.fit._neighbours import SurfaceIndex

    return float(np.sqrt(max(SurfaceIndex(b, faces).query(a)[0].max(), SurfaceIndex(a, faces).query(b)[0].max())))


def models(smoke: bool):
    import trimesh

    from cagejax import cages, shapes

    mesh, cage = shapes.spot()
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if not smoke:
        v, f = trimesh.remesh.subdivide(v, f)
    out = [("spot", v, f, cage, 2)]
    if not smoke:
        cv, cf = creature()
        out.append(("creature", cv, cf, cages.generate(cv, cf, 80), 0))
        bv, bf = lumpy_blob()
        box = shapes.box(lo=(-1.45, -0.7, -0.65), hi=(1.5, 0.7, 0.78), divisions=(6, 2, 2))
        out.append(("blob", bv, bf, box, 0))
    return out


def creature(resolution: int = 36):
    """A four-legged creature with a neck, a head, two ears and a tail (11,462 vertices): the zero
    level set of a smooth union (log-sum-exp minimum) of capsules, meshed by libigl's marching
    cubes. Its limbs and ears are features a scan pins down, as Spot's are."""
    import igl

    capsules = [((-0.6, 0, 0), (0.6, 0, 0.05), 0.32), ((0.6, 0, 0.05), (0.95, 0, 0.35), 0.17),
                ((0.95, 0, 0.35), (1.25, 0, 0.3), 0.19), ((1.0, 0.1, 0.5), (0.95, 0.18, 0.72), 0.05),
                ((1.0, -0.1, 0.5), (1.05, -0.2, 0.7), 0.05), ((-0.6, 0, 0.05), (-1.15, 0, 0.45), 0.07),
                ((0.45, 0.18, -0.1), (0.5, 0.22, -0.75), 0.1), ((0.45, -0.18, -0.1), (0.6, -0.25, -0.72), 0.1),
                ((-0.45, 0.18, -0.1), (-0.5, 0.2, -0.75), 0.11), ((-0.45, -0.18, -0.1), (-0.42, -0.24, -0.75), 0.11)]
    lo, hi = np.array([-1.35, -0.55, -0.95]), np.array([1.55, 0.55, 0.9])
    axes = [np.linspace(lo[i], hi[i], int(resolution * (hi[i] - lo[i]))) for i in range(3)]
    grid = np.stack([g.ravel(order="F") for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    smooth = 0.08
    field = None
    for a, b, radius in capsules:
        a, b = np.array(a), np.array(b)
        t = np.clip((grid - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        d = np.linalg.norm(grid - (a + t[:, None] * (b - a)), axis=1) - radius
        field = d if field is None else -smooth * np.logaddexp(-field / smooth, -d / smooth)
    v, f, _ = igl.marching_cubes(field, grid, *(len(g) for g in axes), 0.0)
    return np.asarray(v), np.asarray(f)


def lumpy_blob():
    """An elongated, lumpy, asymmetric closed surface (10,242 vertices): an icosphere displaced
    radially by a few low-frequency bumps, so that no rotation or reflection maps it to itself."""
    from cagejax import shapes

    sphere = shapes.icosphere(5)
    u = np.asarray(sphere.vertices)
    lumps = (1.0 + 0.22 * np.sin(3 * u[:, 0] + 1) * np.cos(2 * u[:, 1]) + 0.15 * u[:, 2] ** 3
             + 0.12 * u[:, 0] * u[:, 1] + 0.1 * np.exp(-8 * np.sum((u - [0.6, 0.5, 0.62]) ** 2, axis=1)))
    return u * lumps[:, None] * np.array([1.45, 0.55, 0.45]), np.asarray(sphere.triangles)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, rng) -> np.ndarray:
    """`n` points uniform on the triangle mesh (area-weighted triangles, uniform barycentrics)."""
    corners = vertices[faces]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    tri = corners[rng.choice(len(faces), n, p=area / area.sum())]
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    return tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])


def clouds(posed: np.ndarray, diag: float, n: int, rng):
    """Shuffled clouds of `n` deformed model vertices: clean, noisy, with outliers, partial."""
    clean = posed[rng.choice(len(posed), n, replace=False)]
    noisy = clean + rng.normal(size=clean.shape) * 0.002 * diag
    outliers = clean.copy()
    k = n // 20
    lo, hi = posed.min(axis=0), posed.max(axis=0)
    outliers[rng.choice(n, k, replace=False)] = rng.uniform(lo, hi, (k, 3))
    centre = posed.mean(axis=0)
    direction = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    partial = clean[(clean - centre) @ direction > 0]
    return {"clean": clean, "noise": noisy, "outliers": outliers, "partial": partial}


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--models", default="spot,creature,blob",
                   help="comma-separated cases to run (spot, creature, blob)")
    p.add_argument("--deformations", type=int, default=5,
                   help="known deformations (seeds 0, 1, ...) of each model for the table of the "
                        "defaults over deformations (0: skip; the smoke run uses 1)")
    args = p.parse_args()
    setup(args)
    import cagejax as cj
    from cagejax import fit
    from cagejax.fit._losses import _nearest_index
    from cagejax.fit._neighbours import PointIndex

    dtype = np.float32 if args.float32 else np.float64
    n_cloud = 500 if args.smoke else 5000
    smoke_schedule = fit.ScanSchedule(rigidity=(1.0, 0.0), samples=(None, None), plane=(1000.0, 0.0), iterations=2,
                                      inner_steps=3)
    rows, nn_rows, deformation_rows = [], [], []
    for name, v, _faces, cage, seed in models(args.smoke):
        if name not in args.models.split(","):
            continue
        diag = cage.diagonal()
        cj.bind(v[:10].astype(dtype), cage)  # compile MVC
        bind_s = best_time(lambda v=v, cage=cage: cj.bind(v.astype(dtype), cage).weights, repeat=2, warmup=0)
        binding = cj.bind(v.astype(dtype), cage)
        truth = deformed_cage(np.asarray(cage.vertices), seed)
        posed = np.asarray(binding.deform(truth.astype(dtype)), dtype=np.float64)
        disp = np.linalg.norm(truth - np.asarray(cage.vertices), axis=1) / diag
        print(f"{name}: {len(v)} vertices, {cage.n_vertices}-vertex cage; true cage displacement mean {disp.mean():.3f}, "
              f"max {disp.max():.3f} of the diagonal; MVC bind {bind_s:.3f} s")
        rng = np.random.default_rng(0)
        targets = clouds(posed, diag, n_cloud, rng)

        # one nearest-neighbour matching both ways: host KD-tree vs dense JAX search
        cloud = targets["clean"]
        dense = jax.jit(lambda a, b: (_nearest_index(a, b), _nearest_index(b, a)))
        t_dense = best_time(dense, posed.astype(dtype), cloud.astype(dtype), repeat=2)
        t_tree = best_time(lambda c=cloud, p=posed: (PointIndex(c).query(p), PointIndex(p).query(c)), repeat=2)
        nn_rows.append({"model": name, "pairs": f"{len(posed)} x {len(cloud)}", "kd-tree s": t_tree,
                        "dense jax s": t_dense, "dense / tree": t_dense / t_tree})

        dense_steps = 10
        runs = [("clean", f"descent adam, {dense_steps} of 500 steps", dict(solver="descent", optimizer="adam",
                                                                           steps=dense_steps, smoothness=1e-3))]
        for cond in ("clean", "noise", "outliers"):
            runs.append((cond, "scan (defaults)", {}))
        runs += [("outliers", "scan robust=True", dict(robust=True)),
                 ("outliers", "scan robust='trimmed'", dict(robust="trimmed")),
                 ("noise", "scan robust=True", dict(robust=True)),
                 ("partial", "scan one_sided=True", dict(one_sided=True)),
                 ("partial", "scan one_sided, trimmed", dict(one_sided=True, robust="trimmed")),
                 ("sampled", "scan (defaults)", {}),
                 ("surface", "point_to_surface (defaults)", dict(loss="point_to_surface", target_faces=_faces))]
        if args.smoke:
            runs = runs[:2]
        targets["surface"] = posed
        targets["sampled"] = surface_samples(posed, _faces, n_cloud, np.random.default_rng(1))
        seen = (posed - posed.mean(axis=0)) @ np.array([0.3, 0.2, 1.0]) > 0  # the side the partial scan sees
        for cond, label, kw in runs:
            kw = dict(loss="chamfer") | kw
            if args.smoke and "solver" not in kw:
                kw["solver"] = smoke_schedule
            target = targets[cond].astype(dtype)
            start = time.perf_counter()
            res = fit.fit_cage(binding, target, **kw)
            cold = time.perf_counter() - start
            if kw.get("solver") == "descent" or args.smoke:
                warm = cold  # one run: the dense steps are slow, their compilation a small part
            else:
                start = time.perf_counter()
                res = fit.fit_cage(binding, target, **kw)
                warm = time.perf_counter() - start
            cage_err = float(np.linalg.norm(res.cage_vertices - truth, axis=1).max() / diag)
            model_err = hausdorff(res.points, posed) / diag
            surface_err = surface_hausdorff(res.points, posed, _faces) / diag
            seen_err = hausdorff(res.points[seen], posed[seen]) / diag
            bound = 1.0 if cond in ("clean", "partial", "sampled", "surface") else 2.0
            if cond == "partial":  # the unseen half is only held by the prior: the goal is for the seen half
                ok = seen_err <= 5e-3 and warm <= 100 * bind_s
            else:
                ok = model_err <= 5e-3 * bound and cage_err <= 2e-2 * bound and warm <= 100 * bind_s
            row = {"model": name, "target": cond, "method": label, "cold s": cold, "s": warm,
                   "x bind": warm / bind_s, "cage": cage_err, "model err": model_err,
                   "surface err": surface_err, "seen err": seen_err if cond == "partial" else "", "goal": "yes" if ok else "no"}
            if kw.get("solver") == "descent":
                row["s"] = warm * 500 / kw["steps"]  # the 500-step fit, projected from the steps run
                row["x bind"] = row["s"] / bind_s
                row["goal"] = "no (projected time)"
            rows.append(row)
            print_table(rows[-1:])

        # the defaults (and robust=True) over several known deformations of the same model, clean clouds
        n_deform = 1 if args.smoke else args.deformations
        for deform_seed in range(n_deform):
            truth_k = deformed_cage(np.asarray(cage.vertices), deform_seed)
            posed_k = np.asarray(binding.deform(truth_k.astype(dtype)), dtype=np.float64)
            disp_k = np.linalg.norm(truth_k - np.asarray(cage.vertices), axis=1) / diag
            cloud_k = clouds(posed_k, diag, n_cloud, np.random.default_rng(0))["clean"].astype(dtype)
            for label, kw in (("scan (defaults)", {}), ("scan robust=True", dict(robust=True))):
                kw = dict(loss="chamfer") | kw
                if args.smoke:
                    kw["solver"] = smoke_schedule
                start = time.perf_counter()
                res = fit.fit_cage(binding, cloud_k, **kw)
                warm = time.perf_counter() - start
                cage_err = float(np.linalg.norm(res.cage_vertices - truth_k, axis=1).max() / diag)
                model_err = hausdorff(res.points, posed_k) / diag
                surface_err = surface_hausdorff(res.points, posed_k, _faces) / diag
                loss_ratio = chamfer(res.points, cloud_k) / chamfer(posed_k, cloud_k)
                ok = model_err <= 5e-3 and cage_err <= 2e-2 and warm <= 100 * bind_s
                deformation_rows.append({
                    "model": name, "deformation": deform_seed,
                    "mean, max disp": f"{disp_k.mean():.3f}, {disp_k.max():.3f}", "method": label, "s": warm,
                    "x bind": warm / bind_s, "cage": cage_err, "model err": model_err,
                    "surface err": surface_err, "chamfer / truth's": loss_ratio, "goal": "yes" if ok else "no"})
                print_table(deformation_rows[-1:])
    print()
    print_table(nn_rows)
    print()
    print_table(rows)
    if deformation_rows:
        print()
        print_table(deformation_rows)
        for name in dict.fromkeys(r["model"] for r in deformation_rows):
            for label in dict.fromkeys(r["method"] for r in deformation_rows):
                sel = [r for r in deformation_rows if r["model"] == name and r["method"] == label]
                cage_errs, model_errs = [r["cage"] for r in sel], [r["model err"] for r in sel]
                met = sum(r["goal"] == "yes" for r in sel)
                print(f"{name} {label}: goal met on {met} of {len(sel)} deformations; cage median "
                      f"{np.median(cage_errs):.4g}, worst {max(cage_errs):.4g}; model median "
                      f"{np.median(model_errs):.4g}, worst {max(model_errs):.4g}")


if __name__ == "__main__":
    main()
