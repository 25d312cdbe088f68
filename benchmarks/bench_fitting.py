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
same warm Spot bind took 0.25-0.41 s between fits of this run (0.25-0.87 s on other days), the
creature's 0.14-0.23 s, the blob's 0.10-0.26 s; each `x bind` is against the bind timed just
before that fit:

    model     target     method                         cold s  s      bind s   x bind  cage      model err  surface err  seen err  goal
    --------  ---------  -----------------------------  ------  -----  -------  ------  --------  ---------  -----------  --------  -------------------
    spot      clean      descent adam, 10 of 500 steps  9.811   490.5  0.2486   1973    0.1813    0.07514    0.07485                no (projected time)
    spot      clean      scan (defaults)                35.98   15.17  0.2779   54.6    0.005231  0.002239   0.001326               yes
    spot      noise      scan (defaults)                14.41   17.95  0.2748   65.34   0.01942   0.005801   0.002876               yes
    spot      outliers   scan (defaults)                15.83   18.42  0.41     44.94   0.6696    0.2614     0.2614                 no
    spot      outliers   scan robust=True               8.662   7.474  0.3449   21.67   0.004522  0.00203    0.001103               yes
    spot      outliers   scan robust='trimmed'          27.69   15.12  0.2847   53.1    0.02577   0.007399   0.001742               yes
    spot      noise      scan robust=True               7.106   7.145  0.2832   25.23   0.0197    0.006144   0.003142               yes
    spot      partial    scan one_sided=True            24.55   10.93  0.2783   39.29   0.2615    0.1463     0.1461       0.003918  yes
    spot      partial    scan one_sided, trimmed        22.08   6.486  0.2557   25.37   0.2637    0.15       0.15         0.01      no
    spot      sampled    scan (defaults)                13.96   14.61  0.2802   52.13   0.03093   0.008992   0.008965               no
    spot      sampled    scan one_sided, model_faces    25.25   14.39  0.2663   54.03   0.01351   0.007802   0.002478               no
    spot      half scan  scan one_sided, model_faces    26.05   12.81  0.2959   43.29   0.2637    0.1476     0.1474       0.007585  no
    spot      surface    point_to_surface (defaults)    43.17   23.81  0.2996   79.47   0.0722    0.008212   0.006618               no
    creature  clean      descent adam, 10 of 500 steps  10.59   529.3  0.1579   3352    0.2396    0.09256    0.09247                no (projected time)
    creature  clean      scan (defaults)                27.81   11.18  0.2219   50.39   0.008383  0.003159   0.001148               yes
    creature  noise      scan (defaults)                10.65   11.47  0.1518   75.54   0.01668   0.005848   0.003691               yes
    creature  outliers   scan (defaults)                12.38   12.67  0.2336   54.27   0.5133    0.1907     0.1906                 no
    creature  outliers   scan robust=True               6.445   7.057  0.1843   38.28   0.006488  0.003545   0.0007926              yes
    creature  outliers   scan robust='trimmed'          29.88   13.98  0.1877   74.48   0.01357   0.005906   0.0008772              yes
    creature  noise      scan robust=True               6.973   6.803  0.1944   34.99   0.01959   0.006024   0.003705               yes
    creature  partial    scan one_sided=True            22.37   7.788  0.1879   41.45   0.1062    0.07609    0.07608      0.01268   no
    creature  partial    scan one_sided, trimmed        18.22   5.588  0.1428   39.13   0.1111    0.08258    0.08256      0.01659   no
    creature  sampled    scan (defaults)                11.11   11.66  0.1456   80.06   0.01804   0.005574   0.003437               no
    creature  sampled    scan one_sided, model_faces    21.92   11.39  0.1485   76.68   0.01195   0.005337   0.0007053              no
    creature  half scan  scan one_sided, model_faces    19.93   9.074  0.1442   62.93   0.09912   0.07679    0.07674      0.01666   no
    creature  surface    point_to_surface (defaults)    37.44   19.23  0.1535   125.3   0.02075   0.00736    0.002416               no
    blob      clean      descent adam, 10 of 500 steps  8.505   425.3  0.1042   4081    0.2579    0.02338    0.02266                no (projected time)
    blob      clean      scan (defaults)                24.49   8.151  0.09945  81.96   0.07418   0.007445   0.0005871              no
    blob      noise      scan (defaults)                8.102   8.296  0.09992  83.02   0.08772   0.008201   0.0008776              no
    blob      outliers   scan (defaults)                8.735   8.877  0.1022   86.88   0.07419   0.007652   0.0004557              no
    blob      outliers   scan robust=True               5.167   5.008  0.1145   43.75   0.0748    0.007724   0.0005727              no
    blob      outliers   scan robust='trimmed'          24.73   11.73  0.1067   109.9   0.07725   0.007718   0.0006009              no
    blob      noise      scan robust=True               4.708   4.875  0.1018   47.89   0.06995   0.009425   0.001213               no
    blob      partial    scan one_sided=True            19.16   6.673  0.1084   61.54   0.09235   0.04705    0.04699      0.03652   no
    blob      partial    scan one_sided, trimmed        17.79   4.518  0.1202   37.58   0.1402    0.06015    0.06013      0.0505    no
    blob      sampled    scan (defaults)                9.101   9.261  0.1001   92.53   0.06258   0.009681   0.0004879              no
    blob      sampled    scan one_sided, model_faces    19.3    9.014  0.1091   82.6    0.07091   0.009511   0.0005955              no
    blob      half scan  scan one_sided, model_faces    19.33   7.358  0.09875  74.51   0.0923    0.0392     0.03912      0.02965   no
    blob      surface    point_to_surface (defaults)    38.45   16.18  0.1026   157.8   0.1005    0.009534   0.004185               no

    model     pairs         kd-tree s  dense jax s  dense / tree
    --------  ------------  ---------  -----------  ------------
    spot      11714 x 5000  0.01261    0.6466       51.26
    creature  11462 x 5000  0.01242    0.6431       51.8
    blob      10242 x 5000  0.0117     0.577        49.3

Five known deformations (seeds 0-4; the table above is deformation 2 of Spot and 0 of the
creature and the blob): clean clouds with the defaults and with `robust=True`, noisy clouds with
the defaults and clouds with outliers with `robust=True` (bounds doubled for these two):

    model     deformation  target    mean, max disp  method            s      bind s  x bind  cage      model err  surface err  chamfer / truth's  goal
    --------  -----------  --------  --------------  ----------------  -----  ------  ------  --------  ---------  -----------  -----------------  ----
    spot      0            clean     0.080, 0.220    scan (defaults)   12.23  0.2757  44.36   0.009492  0.00377    0.001884     0.9938             yes
    spot      0            clean     0.080, 0.220    scan robust=True  6.47   0.264   24.51   0.009477  0.003794   0.001886     0.9942             yes
    spot      0            noise     0.080, 0.220    scan (defaults)   12.76  0.2865  44.54   0.02463   0.007999   0.003549     1.011              yes
    spot      0            outliers  0.080, 0.220    scan robust=True  6.144  0.2521  24.37   0.01426   0.005564   0.002962     0.9987             yes
    spot      1            clean     0.080, 0.233    scan (defaults)   12.49  0.2671  46.76   0.01277   0.004671   0.003344     0.9963             yes
    spot      1            clean     0.080, 0.233    scan robust=True  6.852  0.2566  26.7    0.0226    0.007211   0.004433     1.003              no
    spot      1            noise     0.080, 0.233    scan (defaults)   15.57  0.3427  45.42   0.04198   0.007943   0.006457     1.004              no
    spot      1            outliers  0.080, 0.233    scan robust=True  6.339  0.2745  23.09   0.02243   0.007149   0.004827     0.9991             yes
    spot      2            clean     0.080, 0.277    scan (defaults)   13.16  0.2574  51.11   0.005231  0.002239   0.001326     0.9939             yes
    spot      2            clean     0.080, 0.277    scan robust=True  7.268  0.2594  28.01   0.0235    0.007345   0.001624     1.008              no
    spot      2            noise     0.080, 0.277    scan (defaults)   14.08  0.2655  53.02   0.01942   0.005801   0.002876     1.004              yes
    spot      2            outliers  0.080, 0.277    scan robust=True  6.699  0.2732  24.52   0.004522  0.00203    0.001103     0.9985             yes
    spot      3            clean     0.080, 0.233    scan (defaults)   13.25  0.2677  49.49   0.004138  0.001784   0.001005     0.9933             yes
    spot      3            clean     0.080, 0.233    scan robust=True  6.018  0.2633  22.85   0.004126  0.001838   0.001017     0.9932             yes
    spot      3            noise     0.080, 0.233    scan (defaults)   13.05  0.2514  51.93   0.02311   0.006989   0.00311      1.012              yes
    spot      3            outliers  0.080, 0.233    scan robust=True  6.066  0.2615  23.2    0.02053   0.007044   0.001406     0.9995             yes
    spot      4            clean     0.080, 0.212    scan (defaults)   12.27  0.266   46.12   0.009652  0.00412    0.001887     0.9936             yes
    spot      4            clean     0.080, 0.212    scan robust=True  6.911  0.2624  26.34   0.009592  0.004085   0.001887     0.9938             yes
    spot      4            noise     0.080, 0.212    scan (defaults)   13.35  0.2582  51.68   0.02829   0.008416   0.003772     1.01               yes
    spot      4            outliers  0.080, 0.212    scan robust=True  6.885  0.2533  27.18   0.01691   0.006595   0.003224     0.9987             yes
    creature  0            clean     0.080, 0.309    scan (defaults)   10.84  0.1389  78.04   0.008383  0.003159   0.001148     0.9949             yes
    creature  0            clean     0.080, 0.309    scan robust=True  5.498  0.1479  37.17   0.004356  0.002233   0.0005838    0.9957             yes
    creature  0            noise     0.080, 0.309    scan (defaults)   11.27  0.1811  62.24   0.01668   0.005848   0.003691     0.9999             yes
    creature  0            outliers  0.080, 0.309    scan robust=True  5.749  0.1491  38.57   0.006488  0.003545   0.0007926    0.9992             yes
    creature  1            clean     0.080, 0.284    scan (defaults)   11.14  0.148   75.24   0.005541  0.002082   0.0009083    0.9944             yes
    creature  1            clean     0.080, 0.284    scan robust=True  5.556  0.1523  36.47   0.003919  0.001304   0.0005155    0.9957             yes
    creature  1            noise     0.080, 0.284    scan (defaults)   11.45  0.1432  79.98   0.03149   0.007676   0.003762     1.017              yes
    creature  1            outliers  0.080, 0.284    scan robust=True  5.315  0.1548  34.33   0.005464  0.002111   0.0006455    0.9985             yes
    creature  2            clean     0.080, 0.289    scan (defaults)   10.96  0.1493  73.4    0.006033  0.003305   0.001161     0.9954             yes
    creature  2            clean     0.080, 0.289    scan robust=True  5.37   0.1541  34.85   0.02613   0.00746    0.003259     0.9993             no
    creature  2            noise     0.080, 0.289    scan (defaults)   11.18  0.1487  75.19   0.02197   0.006703   0.005211     1.01               yes
    creature  2            outliers  0.080, 0.289    scan robust=True  5.455  0.2188  24.94   0.0179    0.005624   0.002089     0.9993             yes
    creature  3            clean     0.080, 0.287    scan (defaults)   10.5   0.1494  70.26   0.008213  0.002588   0.001584     0.9942             yes
    creature  3            clean     0.080, 0.287    scan robust=True  5.637  0.1404  40.16   0.005839  0.001098   0.0005668    0.9953             yes
    creature  3            noise     0.080, 0.287    scan (defaults)   13.5   0.1845  73.15   0.03078   0.007021   0.005928     1.005              yes
    creature  3            outliers  0.080, 0.287    scan robust=True  7.067  0.2135  33.1    0.006562  0.001262   0.0006916    0.9991             yes
    creature  4            clean     0.080, 0.307    scan (defaults)   11.13  0.1487  74.84   0.002628  0.001355   0.0005626    0.9955             yes
    creature  4            clean     0.080, 0.307    scan robust=True  5.886  0.1654  35.59   0.003139  0.001425   0.0005441    0.9955             yes
    creature  4            noise     0.080, 0.307    scan (defaults)   10.7   0.1631  65.59   0.01587   0.007009   0.003826     1.005              yes
    creature  4            outliers  0.080, 0.307    scan robust=True  5.581  0.1402  39.81   0.004334  0.001954   0.0006207    0.9989             yes
    blob      0            clean     0.080, 0.303    scan (defaults)   9.521  0.1057  90.09   0.07418   0.007445   0.0005871    1.107              no
    blob      0            clean     0.080, 0.303    scan robust=True  4.796  0.1072  44.73   0.07653   0.007694   0.0005231    1.088              no
    blob      0            noise     0.080, 0.303    scan (defaults)   9.355  0.1358  68.9    0.08772   0.008201   0.0008776    1.057              no
    blob      0            outliers  0.080, 0.303    scan robust=True  4.897  0.1137  43.07   0.0748    0.007724   0.0005727    1.016              no
    blob      1            clean     0.080, 0.279    scan (defaults)   11.21  0.114   98.38   0.06714   0.01104    0.0008505    1.19               no
    blob      1            clean     0.080, 0.279    scan robust=True  5.658  0.179   31.61   0.07215   0.01087    0.001089     1.207              no
    blob      1            noise     0.080, 0.279    scan (defaults)   11.58  0.1458  79.42   0.06953   0.01062    0.001319     1.073              no
    blob      1            outliers  0.080, 0.279    scan robust=True  6.675  0.2583  25.84   0.06465   0.01114    0.001159     1.028              no
    blob      2            clean     0.080, 0.328    scan (defaults)   10.54  0.143   73.67   0.06803   0.00937    0.0006659    1.126              no
    blob      2            clean     0.080, 0.328    scan robust=True  4.789  0.1071  44.73   0.06819   0.009674   0.0006953    1.131              no
    blob      2            noise     0.080, 0.328    scan (defaults)   9.393  0.1415  66.38   0.07906   0.009053   0.001182     1.061              no
    blob      2            outliers  0.080, 0.328    scan robust=True  4.655  0.101   46.08   0.06743   0.009496   0.0006795    1.019              no
    blob      3            clean     0.080, 0.292    scan (defaults)   8.668  0.1027  84.41   0.06598   0.009083   0.0006906    1.155              no
    blob      3            clean     0.080, 0.292    scan robust=True  4.909  0.1075  45.66   0.06449   0.009133   0.0006909    1.152              no
    blob      3            noise     0.080, 0.292    scan (defaults)   8.455  0.1018  83.09   0.07933   0.009048   0.001144     1.056              no
    blob      3            outliers  0.080, 0.292    scan robust=True  4.322  0.1011  42.76   0.06754   0.00901    0.0007642    1.023              no
    blob      4            clean     0.080, 0.291    scan (defaults)   8.73   0.0993  87.92   0.07507   0.00945    0.000521     1.137              no
    blob      4            clean     0.080, 0.291    scan robust=True  4.548  0.1051  43.28   0.0747    0.009395   0.00066      1.143              no
    blob      4            noise     0.080, 0.291    scan (defaults)   9.308  0.1013  91.9    0.08685   0.009832   0.001035     1.074              no
    blob      4            outliers  0.080, 0.291    scan robust=True  4.592  0.1133  40.53   0.07506   0.009403   0.0007114    1.018              no
    spot clean scan (defaults): goal met on 5 of 5 deformations; cage median 0.009492, worst 0.01277; model median 0.00377, worst 0.004671
    spot clean scan robust=True: goal met on 3 of 5 deformations; cage median 0.009592, worst 0.0235; model median 0.004085, worst 0.007345
    spot noise scan (defaults): goal met on 4 of 5 deformations; cage median 0.02463, worst 0.04198; model median 0.007943, worst 0.008416
    spot outliers scan robust=True: goal met on 5 of 5 deformations; cage median 0.01691, worst 0.02243; model median 0.006595, worst 0.007149
    creature clean scan (defaults): goal met on 5 of 5 deformations; cage median 0.006033, worst 0.008383; model median 0.002588, worst 0.003305
    creature clean scan robust=True: goal met on 4 of 5 deformations; cage median 0.004356, worst 0.02613; model median 0.001425, worst 0.00746
    creature noise scan (defaults): goal met on 5 of 5 deformations; cage median 0.02197, worst 0.03149; model median 0.007009, worst 0.007676
    creature outliers scan robust=True: goal met on 5 of 5 deformations; cage median 0.006488, worst 0.0179; model median 0.002111, worst 0.005624
    blob clean scan (defaults): goal met on 0 of 5 deformations; cage median 0.06803, worst 0.07507; model median 0.00937, worst 0.01104
    blob clean scan robust=True: goal met on 0 of 5 deformations; cage median 0.07215, worst 0.07653; model median 0.009395, worst 0.01087
    blob noise scan (defaults): goal met on 0 of 5 deformations; cage median 0.07933, worst 0.08772; model median 0.009053, worst 0.01062
    blob outliers scan robust=True: goal met on 0 of 5 deformations; cage median 0.06754, worst 0.07506; model median 0.009403, worst 0.01114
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
