"""Cage fitting to unordered scans: the scan solver of `fit_cage` against today's dense Adam fit.

    python benchmarks/bench_fitting.py            # Spot and a blob, 5,000-point clouds
    python benchmarks/bench_fitting.py --smoke    # seconds, for CI

Cases: a model bound to its cage with MVC, deformed by a known cage (a smooth large deformation:
one end turns about a side axis, a gentle twist and two broad bumps, no folds; scaled so the mean
cage-vertex displacement is 8% of the cage diagonal), then 5,000 of the deformed model's vertices
in random order: clean, with Gaussian noise (0.2% of the diagonal per coordinate), or with 5% of
them replaced by outliers uniform in the bounding box, or a partial scan (the half of the
points on one side of a plane); `sampled` is 5,000 points uniform on the deformed surface instead
(a scan samples the surface, not the model's vertices). Models: Spot subdivided once (11,714
vertices, its 120-vertex cage) and a lumpy asymmetric blob (10,242 vertices, a 58-vertex box cage
of 6 x 2 x 2 quads).

Errors are relative to the cage diagonal: `cage` the largest vertex error against the true cage,
`model` the symmetric Hausdorff distance between the posed and the true deformed vertex sets.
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

Measured on the otherwise idle 2-core machine (MVC bind warm: Spot 0.42 s, blob 0.11 s; this VM's
speed varies from run to run: 0.31-0.87 s for the same Spot bind in other runs, with the scan fits
taking 10-28 s):

    model  target    method                         cold s  s      x bind  cage      model err  seen err  goal
    -----  --------  -----------------------------  ------  -----  ------  --------  ---------  --------  -------------------
    spot   clean     descent adam, 10 of 500 steps  13.24   661.9  1586    0.1813    0.07514              no (projected time)
    spot   clean     scan (defaults)                32.86   11.15  26.71   0.005549  0.002163             yes
    spot   noise     scan (defaults)                11.56   10.2   24.43   0.01774   0.006041             yes
    spot   outliers  scan (defaults)                9.783   10.86  26.03   0.4865    0.1928               no
    spot   outliers  scan robust=True               5.461   5.072  12.15   0.02476   0.007627             yes
    spot   outliers  scan robust='trimmed'          22.97   9.078  21.75   0.0517    0.0194               no
    spot   noise     scan robust=True               6.313   6.511  15.6    0.02101   0.007442             yes
    spot   partial   scan one_sided=True            16.9    4.173  10      0.2633    0.15       0.00997   no
    spot   partial   scan one_sided, trimmed        15.04   2.829  6.78    0.2644    0.1524     0.01206   no
    spot   sampled   scan (defaults)                9.771   9.836  23.57   0.03211   0.008162             no
    spot   surface   point_to_surface (defaults)    33.25   12.99  31.12   0.07305   0.009955             no
    blob   clean     descent adam, 10 of 500 steps  8.011   400.6  3702    0.2579    0.02338              no (projected time)
    blob   clean     scan (defaults)                23.14   8.808  81.39   0.08444   0.007903             no
    blob   noise     scan (defaults)                8.853   9.22   85.2    0.07568   0.009508             no
    blob   outliers  scan (defaults)                8.354   8.263  76.36   0.08507   0.007626             no
    blob   outliers  scan robust=True               4.28    4.404  40.7    0.08507   0.007626             no
    blob   outliers  scan robust='trimmed'          22.73   7.557  69.84   0.0741    0.007736             no
    blob   noise     scan robust=True               3.971   3.99   36.87   0.07532   0.009524             no
    blob   partial   scan one_sided=True            13.98   2.328  21.52   0.1449    0.04544    0.03598   no
    blob   partial   scan one_sided, trimmed        15.22   1.913  17.68   0.1441    0.04508    0.03677   no
    blob   sampled   scan (defaults)                7.85    8.908  82.32   0.07969   0.009698             no
    blob   surface   point_to_surface (defaults)    37.28   11.1   102.6   0.1298    0.009102             no

    model  pairs         kd-tree s  dense jax s  dense / tree
    -----  ------------  ---------  -----------  ------------
    spot   11714 x 5000  0.01485    0.8583       57.81
    blob   10242 x 5000  0.01164    0.568        48.78

The defaults and `robust=True` over five known deformations (seeds 0-4; the table above is
deformation 2 of Spot and 0 of the blob), clean clouds, bounds of the clean case:

    model  deformation  mean, max disp  method            s      x bind  cage      model err  chamfer / truth's  goal
    -----  -----------  --------------  ----------------  -----  ------  --------  ---------  -----------------  ----
    spot   0            0.080, 0.220    scan (defaults)   11.65  27.92   0.0145    0.003763   0.9943             yes
    spot   0            0.080, 0.220    scan robust=True  5.67   13.59   0.0145    0.003763   0.9943             yes
    spot   1            0.080, 0.233    scan (defaults)   11.04  26.44   0.03062   0.007394   1.004              no
    spot   1            0.080, 0.233    scan robust=True  5.257  12.6    0.03062   0.007394   1.004              no
    spot   2            0.080, 0.277    scan (defaults)   10.29  24.65   0.005549  0.002163   0.9951             yes
    spot   2            0.080, 0.277    scan robust=True  5.308  12.72   0.024     0.007752   1.009              no
    spot   3            0.080, 0.233    scan (defaults)   10.22  24.48   0.005118  0.002213   0.9945             yes
    spot   3            0.080, 0.233    scan robust=True  4.936  11.83   0.02107   0.007107   1.005              no
    spot   4            0.080, 0.212    scan (defaults)   9.809  23.5    0.01559   0.004332   0.9943             yes
    spot   4            0.080, 0.212    scan robust=True  6.118  14.66   0.01559   0.004332   0.9943             yes
    blob   0            0.080, 0.303    scan (defaults)   9.595  88.67   0.08444   0.007903   1.136              no
    blob   0            0.080, 0.303    scan robust=True  5.455  50.41   0.08444   0.007903   1.136              no
    blob   1            0.080, 0.279    scan (defaults)   8.68   80.21   0.07021   0.01161    1.222              no
    blob   1            0.080, 0.279    scan robust=True  3.932  36.33   0.07021   0.01161    1.222              no
    blob   2            0.080, 0.328    scan (defaults)   7.783  71.93   0.0747    0.009452   1.154              no
    blob   2            0.080, 0.328    scan robust=True  3.99   36.87   0.07613   0.009269   1.157              no
    blob   3            0.080, 0.292    scan (defaults)   7.508  69.38   0.06833   0.008808   1.167              no
    blob   3            0.080, 0.292    scan robust=True  3.776  34.89   0.06833   0.008808   1.167              no
    blob   4            0.080, 0.291    scan (defaults)   7.856  72.6    0.08152   0.009342   1.186              no
    blob   4            0.080, 0.291    scan robust=True  3.961  36.6    0.08152   0.009342   1.186              no
    spot scan (defaults): goal met on 4 of 5 deformations; cage median 0.0145, worst 0.03062; model median 0.003763, worst 0.007394
    spot scan robust=True: goal met on 2 of 5 deformations; cage median 0.02107, worst 0.03062; model median 0.007107, worst 0.007752
    blob scan (defaults): goal met on 0 of 5 deformations; cage median 0.0747, worst 0.08444; model median 0.009342, worst 0.01161
    blob scan robust=True: goal met on 0 of 5 deformations; cage median 0.07613, worst 0.08444; model median 0.009269, worst 0.01161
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
    import igl

    f = np.ascontiguousarray(faces, dtype=np.int64)
    a, b = np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64)
    return float(np.sqrt(max(igl.point_mesh_squared_distance(a, b, f)[0].max(),
                             igl.point_mesh_squared_distance(b, a, f)[0].max())))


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
