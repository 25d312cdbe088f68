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
the same model timed just before the fit (`bind s`, the best of two; the VM's speed drifts within
a run) (`cold s`: the first call, with compilation). The dense
Adam reference (`fit_cage(binding, cloud, loss="chamfer", solver="descent", optimizer="adam",
steps=500, smoothness=1e-3)`) runs a few of its 500 steps; its `s` is projected to 500 steps and
its errors are those after the steps run. The goal:
model 5e-3, cage 2e-2 within 100x the bind time, twice that with noise or outliers.

A second table fits the clouds of several known deformations of each model (`--deformations`,
seeds 0, 1, ...): clean with the defaults and with `robust=True`, noisy with the defaults, with
outliers and `robust=True`. One deformation says little, because whether a limb ends in the
right place depends on the deformation. Its `chamfer / truth's` is
the Chamfer distance of the fitted model to the cloud over that of the true deformed model:
below 1, the fit is a better minimizer of the objective than the truth, and what error remains
is the objective's (a cloud of 5,000 of the model's vertices), not the solver's.

The nearest-neighbour table times one matching both ways (posed model to cloud and back) with
SciPy's KD-tree on the host against the dense chunked JAX search that the descent solver uses.

Measured on the otherwise idle 2-core machine (MVC bind warm: Spot 0.28 s, creature 0.22 s, blob
0.11 s; this VM's speed varies from run to run: 0.25-0.87 s for the same Spot bind in different
runs, with the scan fits taking 10-28 s):

    model     target    method                         cold s  s      x bind  cage      model err  surface err  seen err  goal
    --------  --------  -----------------------------  ------  -----  ------  --------  ---------  -----------  --------  -------------------
    spot      clean     descent adam, 10 of 500 steps  9.588   479.4  1701    0.1813    0.07514    0.07485                no (projected time)
    spot      clean     scan (defaults)                32.41   14.36  50.96   0.005271  0.002239   0.001324               yes
    spot      noise     scan (defaults)                15.18   16.04  56.89   0.01939   0.005816   0.002877               yes
    spot      outliers  scan (defaults)                16.19   17.16  60.89   0.664     0.261      0.261                  no
    spot      outliers  scan robust=True               8.248   7.659  27.17   0.004491  0.002039   0.001104               yes
    spot      outliers  scan robust='trimmed'          28.23   14.4   51.08   0.02479   0.007523   0.001718               yes
    spot      noise     scan robust=True               10.29   10.64  37.74   0.01939   0.005816   0.002877               yes
    spot      partial   scan one_sided=True            23.59   9.544  33.86   0.2535    0.1455     0.1453       0.007818  no
    spot      partial   scan one_sided, trimmed        19.64   6.233  22.11   0.2607    0.1481     0.1481       0.01249   no
    spot      sampled   scan (defaults)                17.6    16.58  58.82   0.03223   0.009676   0.00945                no
    spot      surface   point_to_surface (defaults)    44.14   22.68  80.48   0.0722    0.008212   0.006618               no
    creature  clean     descent adam, 10 of 500 steps  9.408   470.4  2100    0.2396    0.09256    0.09247                no (projected time)
    creature  clean     scan (defaults)                36.69   16.39  73.18   0.006067  0.00314    0.001165               yes
    creature  noise     scan (defaults)                16.03   17.92  80      0.02001   0.006097   0.004009               yes
    creature  outliers  scan (defaults)                15.57   15.11  67.47   0.5398    0.2071     0.2071                 no
    creature  outliers  scan robust=True               7.013   7.463  33.32   0.006498  0.003553   0.0008011              yes
    creature  outliers  scan robust='trimmed'          31      15.6   69.65   0.0136    0.005911   0.0008866              yes
    creature  noise     scan robust=True               8.922   8.94   39.91   0.02001   0.006097   0.004009               yes
    creature  partial   scan one_sided=True            23.7    7.924  35.38   0.319     0.1416     0.1416       0.08682   no
    creature  partial   scan one_sided, trimmed        22.3    4.438  19.82   0.2541    0.1038     0.1037       0.05869   no
    creature  sampled   scan (defaults)                14.56   15.02  67.07   0.01699   0.005916   0.003493               no
    creature  surface   point_to_surface (defaults)    49.19   25     111.6   0.02105   0.007435   0.002763               no
    blob      clean     descent adam, 10 of 500 steps  8.127   406.4  3800    0.2579    0.02338    0.02266                no (projected time)
    blob      clean     scan (defaults)                29.45   11.13  104     0.07756   0.0078     0.0005649              no
    blob      noise     scan (defaults)                12.54   12.95  121.1   0.07093   0.009386   0.001233               no
    blob      outliers  scan (defaults)                16.24   16.65  155.7   0.07586   0.007714   0.0005738              no
    blob      outliers  scan robust=True               6.726   6.599  61.7    0.07586   0.007714   0.0005738              no
    blob      outliers  scan robust='trimmed'          28.9    12.27  114.7   0.07715   0.007691   0.0006131              no
    blob      noise     scan robust=True               6.496   6.535  61.1    0.07093   0.009386   0.001233               no
    blob      partial   scan one_sided=True            17.03   5.612  52.48   0.1423    0.04694    0.04694      0.03731   no
    blob      partial   scan one_sided, trimmed        20.42   4.002  37.42   0.1352    0.0416     0.04157      0.03226   no
    blob      sampled   scan (defaults)                12.3    12.65  118.3   0.06577   0.009883   0.0004789              no
    blob      surface   point_to_surface (defaults)    38.77   18.65  174.4   0.1005    0.009534   0.004185               no

    model     pairs         kd-tree s  dense jax s  dense / tree
    --------  ------------  ---------  -----------  ------------
    spot      11714 x 5000  0.01352    0.6781       50.15
    creature  11462 x 5000  0.01203    0.6307       52.42
    blob      10242 x 5000  0.01138    0.5691       50.03

The defaults and `robust=True` over five known deformations (seeds 0-4; the table above is
deformation 2 of Spot and 0 of the creature and the blob), clean clouds, bounds of the clean case:

    model     deformation  mean, max disp  method            s      x bind  cage      model err  surface err  chamfer / truth's  goal
    --------  -----------  --------------  ----------------  -----  ------  --------  ---------  -----------  -----------------  ----
    spot      0            0.080, 0.220    scan (defaults)   15.09  53.55   0.009461  0.003787   0.001881     0.9942             yes
    spot      0            0.080, 0.220    scan robust=True  9.214  32.69   0.009461  0.003787   0.001881     0.9942             yes
    spot      1            0.080, 0.233    scan (defaults)   20.44  72.52   0.02258   0.007159   0.004404     1.003              no
    spot      1            0.080, 0.233    scan robust=True  11.97  42.47   0.02258   0.007159   0.004404     1.003              no
    spot      2            0.080, 0.277    scan (defaults)   17.68  62.71   0.005271  0.002239   0.001324     0.9939             yes
    spot      2            0.080, 0.277    scan robust=True  8.64   30.66   0.02346   0.007321   0.001613     1.008              no
    spot      3            0.080, 0.233    scan (defaults)   17.32  61.46   0.004126  0.001834   0.001025     0.9933             yes
    spot      3            0.080, 0.233    scan robust=True  8.702  30.87   0.004126  0.001834   0.001025     0.9933             yes
    spot      4            0.080, 0.212    scan (defaults)   17.18  60.95   0.009624  0.004092   0.001894     0.9938             yes
    spot      4            0.080, 0.212    scan robust=True  8.357  29.65   0.009624  0.004092   0.001894     0.9938             yes
    creature  0            0.080, 0.309    scan (defaults)   16.13  72.01   0.006067  0.00314    0.001165     0.9949             yes
    creature  0            0.080, 0.309    scan robust=True  8.29   37.01   0.004388  0.002254   0.0005818    0.9957             yes
    creature  1            0.080, 0.284    scan (defaults)   13.97  62.37   0.005267  0.003485   0.0008316    0.9949             yes
    creature  1            0.080, 0.284    scan robust=True  6.763  30.19   0.004018  0.001307   0.0005193    0.9958             yes
    creature  2            0.080, 0.289    scan (defaults)   13.36  59.66   0.006089  0.003315   0.001169     0.9953             yes
    creature  2            0.080, 0.289    scan robust=True  7.077  31.6    0.02371   0.007276   0.003008     0.9987             no
    creature  3            0.080, 0.287    scan (defaults)   13.43  59.95   0.008047  0.002586   0.001586     0.9942             yes
    creature  3            0.080, 0.287    scan robust=True  7.161  31.97   0.005887  0.001095   0.0005817    0.9953             yes
    creature  4            0.080, 0.307    scan (defaults)   15.09  67.37   0.003065  0.001425   0.0005393    0.9955             yes
    creature  4            0.080, 0.307    scan robust=True  6.296  28.11   0.003065  0.001425   0.0005393    0.9955             yes
    blob      0            0.080, 0.303    scan (defaults)   12.9   120.7   0.07756   0.0078     0.0005649    1.111              no
    blob      0            0.080, 0.303    scan robust=True  6.401  59.86   0.07756   0.0078     0.0005649    1.111              no
    blob      1            0.080, 0.279    scan (defaults)   14.05  131.3   0.05953   0.01139    0.0007485    1.201              no
    blob      1            0.080, 0.279    scan robust=True  6.778  63.38   0.07429   0.01074    0.001159     1.207              no
    blob      2            0.080, 0.328    scan (defaults)   11.95  111.8   0.06793   0.009654   0.0006716    1.124              no
    blob      2            0.080, 0.328    scan robust=True  6.394  59.79   0.06793   0.009654   0.0006716    1.124              no
    blob      3            0.080, 0.292    scan (defaults)   13.85  129.5   0.06462   0.009155   0.0007011    1.152              no
    blob      3            0.080, 0.292    scan robust=True  6.359  59.46   0.06462   0.009155   0.0007011    1.152              no
    blob      4            0.080, 0.291    scan (defaults)   12.32  115.2   0.07519   0.009432   0.0005262    1.136              no
    blob      4            0.080, 0.291    scan robust=True  7.385  69.06   0.0747    0.009389   0.0006647    1.143              no
    spot scan (defaults): goal met on 4 of 5 deformations; cage median 0.009461, worst 0.02258; model median 0.003787, worst 0.007159
    spot scan robust=True: goal met on 3 of 5 deformations; cage median 0.009624, worst 0.02346; model median 0.004092, worst 0.007321
    creature scan (defaults): goal met on 5 of 5 deformations; cage median 0.006067, worst 0.008047; model median 0.00314, worst 0.003485
    creature scan robust=True: goal met on 4 of 5 deformations; cage median 0.004388, worst 0.02371; model median 0.001425, worst 0.007276
    blob scan (defaults): goal met on 0 of 5 deformations; cage median 0.06793, worst 0.07756; model median 0.009432, worst 0.01139
    blob scan robust=True: goal met on 0 of 5 deformations; cage median 0.07429, worst 0.07756; model median 0.009389, worst 0.01074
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

        def bind_seconds(v=v, cage=cage):
            # this VM's speed drifts within a run: each fit is compared with binds timed just before it
            return best_time(lambda: cj.bind(v.astype(dtype), cage).weights, repeat=2, warmup=0)

        bind_seconds()  # compile MVC at this size
        bind_s = bind_seconds()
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
            bind_s = bind_seconds()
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
                   "bind s": bind_s, "x bind": warm / bind_s, "cage": cage_err, "model err": model_err,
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
            clouds_k = clouds(posed_k, diag, n_cloud, np.random.default_rng(0))
            runs_k = [("clean", "scan (defaults)", {}), ("clean", "scan robust=True", dict(robust=True)),
                      ("noise", "scan (defaults)", {}), ("outliers", "scan robust=True", dict(robust=True))]
            for cond, label, kw in runs_k[:2] if args.smoke else runs_k:
                cloud_k = clouds_k[cond].astype(dtype)
                bound = 1.0 if cond == "clean" else 2.0
                kw = dict(loss="chamfer") | kw
                if args.smoke:
                    kw["solver"] = smoke_schedule
                bind_s = bind_seconds()
                start = time.perf_counter()
                res = fit.fit_cage(binding, cloud_k, **kw)
                warm = time.perf_counter() - start
                cage_err = float(np.linalg.norm(res.cage_vertices - truth_k, axis=1).max() / diag)
                model_err = hausdorff(res.points, posed_k) / diag
                surface_err = surface_hausdorff(res.points, posed_k, _faces) / diag
                loss_ratio = chamfer(res.points, cloud_k) / chamfer(posed_k, cloud_k)
                ok = model_err <= 5e-3 * bound and cage_err <= 2e-2 * bound and warm <= 100 * bind_s
                deformation_rows.append({
                    "model": name, "deformation": deform_seed, "target": cond,
                    "mean, max disp": f"{disp_k.mean():.3f}, {disp_k.max():.3f}", "method": label, "s": warm,
                    "bind s": bind_s, "x bind": warm / bind_s, "cage": cage_err, "model err": model_err,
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
            for cond, label in dict.fromkeys((r["target"], r["method"]) for r in deformation_rows):
                sel = [r for r in deformation_rows if r["model"] == name and (r["target"], r["method"]) == (cond, label)]
                cage_errs, model_errs = [r["cage"] for r in sel], [r["model err"] for r in sel]
                met = sum(r["goal"] == "yes" for r in sel)
                print(f"{name} {cond} {label}: goal met on {met} of {len(sel)} deformations; cage median "
                      f"{np.median(cage_errs):.4g}, worst {max(cage_errs):.4g}; model median "
                      f"{np.median(model_errs):.4g}, worst {max(model_errs):.4g}")


if __name__ == "__main__":
    main()
