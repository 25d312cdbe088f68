"""Cage fitting to unordered scans: the scan solver of `fit_cage` against today's dense Adam fit.

    python benchmarks/bench_fitting.py            # Spot, a creature and a blob, 5,000-point clouds
    python benchmarks/bench_fitting.py --smoke    # seconds, for CI

Cases: a model bound to its cage with MVC, deformed by a known cage (a smooth large deformation:
one end turns about a side axis, a gentle twist and two broad bumps, no folds; scaled so the mean
cage-vertex displacement is 8% of the cage diagonal), then 5,000 of the deformed model's vertices
in random order: clean, with Gaussian noise (0.2% of the diagonal per coordinate), or with 5% of
them replaced by outliers uniform in the bounding box, or a partial scan (the half of the
points on one side of a plane); `sampled` is 5,000 points uniform on the deformed surface instead
(a scan samples the surface, not the model's vertices), `half scan` those of them on the partial
scan's side. Models: Spot subdivided once (11,714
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

Measured on the otherwise idle 2-core machine. This VM's speed drifts, also within a run: the
same warm Spot bind took 0.26-0.62 s between fits of this run (0.25-0.87 s on other days), the
creature's 0.15-0.49 s, the blob's 0.11-0.26 s; each `x bind` is against the bind timed just
before that fit:

    model     target    method                         cold s  s      bind s  x bind  cage      model err  surface err  seen err  goal
    --------  --------  -----------------------------  ------  -----  ------  ------  --------  ---------  -----------  --------  -------------------
    spot      clean     descent adam, 10 of 500 steps  12.69   634.5  0.4051  1566    0.1813    0.07514    0.07485                no (projected time)
    spot      clean     scan (defaults)                45.95   21.67  0.4808  45.08   0.005271  0.002239   0.001324               yes
    spot      noise     scan (defaults)                23.52   19.4   0.309   62.79   0.01959   0.005781   0.002875               yes
    spot      outliers  scan (defaults)                15.74   24.9   0.2585  96.32   0.664     0.261      0.261                  no
    spot      outliers  scan robust=True               13.11   11.22  0.3004  37.35   0.004491  0.002039   0.001104               yes
    spot      outliers  scan robust='trimmed'          39.07   19.37  0.3608  53.69   0.02479   0.007523   0.001718               yes
    spot      noise     scan robust=True               11.15   10.21  0.5374  18.99   0.01939   0.005816   0.002877               yes
    spot      partial   scan one_sided=True            26.58   10.46  0.4454  23.48   0.2519    0.1447     0.1445       0.007792  no
    spot      partial   scan one_sided, trimmed        26.92   9.638  0.3288  29.31   0.2607    0.1481     0.1481       0.01249   no
    spot      sampled   scan (defaults)                25.12   22.2   0.296   74.98   0.03081   0.00901    0.008985               no
    spot      surface   point_to_surface (defaults)    62.14   32.17  0.3807  84.51   0.0722    0.008212   0.006618               no
    creature  clean     descent adam, 10 of 500 steps  12.62   631    0.2278  2770    0.2396    0.09256    0.09247                no (projected time)
    creature  clean     scan (defaults)                45.57   18.23  0.2159  84.46   0.006067  0.00314    0.001165               yes
    creature  noise     scan (defaults)                20.62   17.87  0.2272  78.65   0.01598   0.005192   0.004066               yes
    creature  outliers  scan (defaults)                17.36   21.72  0.1917  113.3   0.5398    0.2071     0.2071                 no
    creature  outliers  scan robust=True               12.45   12.28  0.3732  32.9    0.006498  0.003553   0.0008011              yes
    creature  outliers  scan robust='trimmed'          43.31   16.84  0.1979  85.11   0.0136    0.005911   0.0008866              yes
    creature  noise     scan robust=True               8.562   7.417  0.2171  34.17   0.02001   0.006097   0.004009               yes
    creature  partial   scan one_sided=True            24.55   9.378  0.2199  42.65   0.319     0.1416     0.1416       0.08682   no
    creature  partial   scan one_sided, trimmed        27.51   6.64   0.215   30.88   0.2541    0.1038     0.1037       0.05869   no
    creature  sampled   scan (defaults)                17.16   22.63  0.1928  117.4   0.0181    0.005789   0.003439               no
    creature  surface   point_to_surface (defaults)    66.15   26.19  0.4897  53.48   0.02075   0.00736    0.002416               no
    blob      clean     descent adam, 10 of 500 steps  9.972   498.6  0.1168  4269    0.2579    0.02338    0.02266                no (projected time)
    blob      clean     scan (defaults)                30.09   11.64  0.1545  75.33   0.07491   0.007626   0.0005906              no
    blob      noise     scan (defaults)                15.8    15.51  0.1054  147.1   0.08734   0.00813    0.0008782              no
    blob      outliers  scan (defaults)                14.06   14.17  0.156   90.88   0.07361   0.007522   0.0004646              no
    blob      outliers  scan robust=True               8.796   9.61   0.2473  38.86   0.07586   0.007714   0.0005738              no
    blob      outliers  scan robust='trimmed'          35.37   13.13  0.1422  92.37   0.07715   0.007691   0.0006131              no
    blob      noise     scan robust=True               7.439   8.205  0.1119  73.3    0.07093   0.009386   0.001233               no
    blob      partial   scan one_sided=True            22.65   6.076  0.1561  38.91   0.1295    0.04596    0.04594      0.03735   no
    blob      partial   scan one_sided, trimmed        26.27   4.575  0.1536  29.78   0.1352    0.0416     0.04157      0.03226   no
    blob      sampled   scan (defaults)                14.86   15.31  0.1187  128.9   0.06229   0.009651   0.0005128              no
    blob      surface   point_to_surface (defaults)    46.23   21.36  0.1067  200.1   0.1005    0.009534   0.004185               no

    model     pairs         kd-tree s  dense jax s  dense / tree
    --------  ------------  ---------  -----------  ------------
    spot      11714 x 5000  0.01425    0.8019       56.26
    creature  11462 x 5000  0.01355    0.739        54.56
    blob      10242 x 5000  0.01163    0.6068       52.19

Five known deformations (seeds 0-4; the table above is deformation 2 of Spot and 0 of the
creature and the blob): clean clouds with the defaults and with `robust=True`, noisy clouds with
the defaults and clouds with outliers with `robust=True` (bounds doubled for these two):

    model     deformation  target    mean, max disp  method            s      bind s  x bind  cage      model err  surface err  chamfer / truth's  goal
    --------  -----------  --------  --------------  ----------------  -----  ------  ------  --------  ---------  -----------  -----------------  ----
    spot      0            clean     0.080, 0.220    scan (defaults)   21.23  0.3195  66.45   0.009556  0.0038     0.001891     0.9939             yes
    spot      0            clean     0.080, 0.220    scan robust=True  10.56  0.3628  29.1    0.009461  0.003787   0.001881     0.9942             yes
    spot      0            noise     0.080, 0.220    scan (defaults)   19.88  0.2838  70.07   0.02416   0.007952   0.003554     1.01               yes
    spot      0            outliers  0.080, 0.220    scan robust=True  10.6   0.327   32.42   0.01439   0.005602   0.002983     0.9987             yes
    spot      1            clean     0.080, 0.233    scan (defaults)   26.65  0.4595  58      0.01272   0.004663   0.003397     0.9964             yes
    spot      1            clean     0.080, 0.233    scan robust=True  14.33  0.4666  30.71   0.02258   0.007159   0.004404     1.003              no
    spot      1            noise     0.080, 0.233    scan (defaults)   27.69  0.409   67.71   0.04253   0.008094   0.007158     1.005              no
    spot      1            outliers  0.080, 0.233    scan robust=True  9.796  0.4093  23.93   0.02242   0.007147   0.004821     0.9991             yes
    spot      2            clean     0.080, 0.277    scan (defaults)   19.27  0.2957  65.16   0.005271  0.002239   0.001324     0.9939             yes
    spot      2            clean     0.080, 0.277    scan robust=True  12.99  0.4504  28.84   0.02346   0.007321   0.001613     1.008              no
    spot      2            noise     0.080, 0.277    scan (defaults)   25.25  0.4465  56.56   0.01959   0.005781   0.002875     1.004              yes
    spot      2            outliers  0.080, 0.277    scan robust=True  13.31  0.4328  30.76   0.004491  0.002039   0.001104     0.9985             yes
    spot      3            clean     0.080, 0.233    scan (defaults)   27.5   0.5204  52.85   0.004138  0.001774   0.001012     0.9933             yes
    spot      3            clean     0.080, 0.233    scan robust=True  15.56  0.6249  24.91   0.004126  0.001834   0.001025     0.9933             yes
    spot      3            noise     0.080, 0.233    scan (defaults)   29.24  0.4444  65.8    0.02331   0.007108   0.003108     1.013              yes
    spot      3            outliers  0.080, 0.233    scan robust=True  12.91  0.5434  23.75   0.0204    0.007122   0.001403     0.9995             yes
    spot      4            clean     0.080, 0.212    scan (defaults)   20.52  0.3566  57.55   0.009656  0.00412    0.001887     0.9937             yes
    spot      4            clean     0.080, 0.212    scan robust=True  11.28  0.3868  29.17   0.009624  0.004092   0.001894     0.9938             yes
    spot      4            noise     0.080, 0.212    scan (defaults)   28     0.3425  81.75   0.0283    0.008401   0.00377      1.01               yes
    spot      4            outliers  0.080, 0.212    scan robust=True  12.94  0.5422  23.87   0.0169    0.006593   0.003232     0.9987             yes
    creature  0            clean     0.080, 0.309    scan (defaults)   21.8   0.2395  91.02   0.006067  0.00314    0.001165     0.9949             yes
    creature  0            clean     0.080, 0.309    scan robust=True  10.31  0.3872  26.63   0.004388  0.002254   0.0005818    0.9957             yes
    creature  0            noise     0.080, 0.309    scan (defaults)   19.61  0.3235  60.6    0.01598   0.005192   0.004066     1.001              yes
    creature  0            outliers  0.080, 0.309    scan robust=True  7.342  0.1613  45.51   0.006498  0.003553   0.0008011    0.9992             yes
    creature  1            clean     0.080, 0.284    scan (defaults)   14.41  0.1573  91.59   0.005267  0.003485   0.0008316    0.9949             yes
    creature  1            clean     0.080, 0.284    scan robust=True  7.983  0.1715  46.56   0.004018  0.001307   0.0005193    0.9958             yes
    creature  1            noise     0.080, 0.284    scan (defaults)   15.25  0.1607  94.88   0.02997   0.007823   0.003325     1.017              yes
    creature  1            outliers  0.080, 0.284    scan robust=True  7.171  0.1508  47.54   0.005474  0.002117   0.0006503    0.9985             yes
    creature  2            clean     0.080, 0.289    scan (defaults)   15.4   0.2343  65.7    0.006089  0.003315   0.001169     0.9953             yes
    creature  2            clean     0.080, 0.289    scan robust=True  7.823  0.1552  50.41   0.02371   0.007276   0.003008     0.9987             no
    creature  2            noise     0.080, 0.289    scan (defaults)   14.97  0.3329  44.99   0.02202   0.006673   0.005209     1.01               yes
    creature  2            outliers  0.080, 0.289    scan robust=True  7.28   0.1557  46.75   0.02109   0.006647   0.00244      0.9994             yes
    creature  3            clean     0.080, 0.287    scan (defaults)   16.48  0.2101  78.46   0.008047  0.002586   0.001586     0.9942             yes
    creature  3            clean     0.080, 0.287    scan robust=True  7.771  0.1994  38.97   0.005887  0.001095   0.0005817    0.9953             yes
    creature  3            noise     0.080, 0.287    scan (defaults)   16.9   0.1999  84.56   0.0296    0.006618   0.005612     1.009              yes
    creature  3            outliers  0.080, 0.287    scan robust=True  10.1   0.1896  53.27   0.006575  0.001265   0.0006875    0.9991             yes
    creature  4            clean     0.080, 0.307    scan (defaults)   14.32  0.191   74.97   0.002693  0.001403   0.0005504    0.9955             yes
    creature  4            clean     0.080, 0.307    scan robust=True  7.5    0.1481  50.66   0.003065  0.001425   0.0005393    0.9955             yes
    creature  4            noise     0.080, 0.307    scan (defaults)   15.36  0.1486  103.4   0.01719   0.007023   0.003824     1.005              no
    creature  4            outliers  0.080, 0.307    scan robust=True  8.132  0.1517  53.61   0.004353  0.001941   0.0006213    0.9989             yes
    blob      0            clean     0.080, 0.303    scan (defaults)   14.49  0.1093  132.6   0.07491   0.007626   0.0005906    1.106              no
    blob      0            clean     0.080, 0.303    scan robust=True  7.256  0.1438  50.47   0.07756   0.0078     0.0005649    1.111              no
    blob      0            noise     0.080, 0.303    scan (defaults)   13.57  0.2173  62.45   0.08734   0.00813    0.0008782    1.055              no
    blob      0            outliers  0.080, 0.303    scan robust=True  9.032  0.2102  42.97   0.07586   0.007714   0.0005738    1.016              no
    blob      1            clean     0.080, 0.279    scan (defaults)   13.85  0.2284  60.61   0.0681    0.01079    0.0008849    1.189              no
    blob      1            clean     0.080, 0.279    scan robust=True  6.396  0.1123  56.96   0.07429   0.01074    0.001159     1.207              no
    blob      1            noise     0.080, 0.279    scan (defaults)   13.39  0.1163  115.1   0.0707    0.01097    0.001297     1.072              no
    blob      1            outliers  0.080, 0.279    scan robust=True  8.223  0.175   46.98   0.06473   0.01117    0.001159     1.027              no
    blob      2            clean     0.080, 0.328    scan (defaults)   18.06  0.1595  113.2   0.06783   0.009139   0.0006368    1.124              no
    blob      2            clean     0.080, 0.328    scan robust=True  7.831  0.2643  29.63   0.06793   0.009654   0.0006716    1.124              no
    blob      2            noise     0.080, 0.328    scan (defaults)   13.39  0.2161  61.95   0.0781    0.008983   0.001202     1.062              no
    blob      2            outliers  0.080, 0.328    scan robust=True  6.737  0.1087  61.99   0.06779   0.009398   0.0006856    1.019              no
    blob      3            clean     0.080, 0.292    scan (defaults)   13.13  0.1514  86.75   0.06464   0.00914    0.000688     1.153              no
    blob      3            clean     0.080, 0.292    scan robust=True  6.786  0.2181  31.11   0.06462   0.009155   0.0007011    1.152              no
    blob      3            noise     0.080, 0.292    scan (defaults)   14.71  0.1332  110.5   0.07156   0.00881    0.001244     1.055              no
    blob      3            outliers  0.080, 0.292    scan robust=True  7.496  0.1198  62.56   0.06751   0.009056   0.0007711    1.023              no
    blob      4            clean     0.080, 0.291    scan (defaults)   14.65  0.1073  136.5   0.07519   0.009432   0.0005262    1.136              no
    blob      4            clean     0.080, 0.291    scan robust=True  6.779  0.217   31.24   0.0747    0.009389   0.0006647    1.143              no
    blob      4            noise     0.080, 0.291    scan (defaults)   16.3   0.1218  133.9   0.08667   0.009826   0.001035     1.075              no
    blob      4            outliers  0.080, 0.291    scan robust=True  8.297  0.167   49.68   0.07469   0.009407   0.0006912    1.018              no
    spot clean scan (defaults): goal met on 5 of 5 deformations; cage median 0.009556, worst 0.01272; model median 0.0038, worst 0.004663
    spot clean scan robust=True: goal met on 3 of 5 deformations; cage median 0.009624, worst 0.02346; model median 0.004092, worst 0.007321
    spot noise scan (defaults): goal met on 4 of 5 deformations; cage median 0.02416, worst 0.04253; model median 0.007952, worst 0.008401
    spot outliers scan robust=True: goal met on 5 of 5 deformations; cage median 0.0169, worst 0.02242; model median 0.006593, worst 0.007147
    creature clean scan (defaults): goal met on 5 of 5 deformations; cage median 0.006067, worst 0.008047; model median 0.00314, worst 0.003485
    creature clean scan robust=True: goal met on 4 of 5 deformations; cage median 0.004388, worst 0.02371; model median 0.001425, worst 0.007276
    creature noise scan (defaults): goal met on 4 of 5 deformations; cage median 0.02202, worst 0.02997; model median 0.006673, worst 0.007823
    creature outliers scan robust=True: goal met on 5 of 5 deformations; cage median 0.006498, worst 0.02109; model median 0.002117, worst 0.006647
    blob clean scan (defaults): goal met on 0 of 5 deformations; cage median 0.0681, worst 0.07519; model median 0.00914, worst 0.01079
    blob clean scan robust=True: goal met on 0 of 5 deformations; cage median 0.07429, worst 0.07756; model median 0.009389, worst 0.01074
    blob noise scan (defaults): goal met on 0 of 5 deformations; cage median 0.0781, worst 0.08734; model median 0.008983, worst 0.01097
    blob outliers scan robust=True: goal met on 0 of 5 deformations; cage median 0.06779, worst 0.07586; model median 0.009398, worst 0.01117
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


def fit_errors(res, truth: np.ndarray, posed: np.ndarray, faces: np.ndarray, diag: float
               ) -> tuple[float, float, float]:
    """`(cage, model, surface)` errors of a fit over the cage diagonal (see the module docstring)."""
    cage_err = float(np.linalg.norm(res.cage_vertices - truth, axis=1).max() / diag)
    return cage_err, hausdorff(res.points, posed) / diag, surface_hausdorff(res.points, posed, faces) / diag


def goal_met(model_err: float, cage_err: float, seconds: float, bind_s: float, bound: float = 1.0) -> bool:
    """The issue's goal: model 5e-3 and cage 2e-2 of the diagonal (times `bound`) within 100 binds."""
    return model_err <= 5e-3 * bound and cage_err <= 2e-2 * bound and seconds <= 100 * bind_s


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
                 ("sampled", "scan one_sided, model_faces", dict(one_sided=True, model_faces=_faces)),
                 ("half scan", "scan one_sided, model_faces", dict(one_sided=True, model_faces=_faces)),
                 ("surface", "point_to_surface (defaults)", dict(loss="point_to_surface", target_faces=_faces))]
        if args.smoke:
            runs = runs[:2]
        targets["surface"] = posed
        targets["sampled"] = surface_samples(posed, _faces, n_cloud, np.random.default_rng(1))
        side = np.array([0.3, 0.2, 1.0])
        seen = (posed - posed.mean(axis=0)) @ side > 0  # the side the partial scan sees
        targets["half scan"] = targets["sampled"][(targets["sampled"] - posed.mean(axis=0)) @ side > 0]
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
            cage_err, model_err, surface_err = fit_errors(res, truth, posed, _faces, diag)
            seen_err = hausdorff(res.points[seen], posed[seen]) / diag
            bound = 1.0 if cond in ("clean", "partial", "sampled", "surface", "half scan") else 2.0
            partial = cond in ("partial", "half scan")
            if partial:  # the unseen half is only held by the prior: the goal is for the seen half
                ok = seen_err <= 5e-3 and warm <= 100 * bind_s
            else:
                ok = goal_met(model_err, cage_err, warm, bind_s, bound)
            row = {"model": name, "target": cond, "method": label, "cold s": cold, "s": warm,
                   "bind s": bind_s, "x bind": warm / bind_s, "cage": cage_err, "model err": model_err,
                   "surface err": surface_err, "seen err": seen_err if partial else "", "goal": "yes" if ok else "no"}
            if kw.get("solver") == "descent":
                row["s"] = warm * 500 / kw["steps"]  # the 500-step fit, projected from the steps run
                row["x bind"] = row["s"] / bind_s
                row["goal"] = "no (projected time)"
            rows.append(row)
            print_table(rows[-1:])

        # several known deformations of the same model: clean, noisy and outlier clouds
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
                cage_err, model_err, surface_err = fit_errors(res, truth_k, posed_k, _faces, diag)
                loss_ratio = chamfer(res.points, cloud_k) / chamfer(posed_k, cloud_k)
                ok = goal_met(model_err, cage_err, warm, bind_s, bound)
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
