"""BBW box QP next to `igl.bbw` on several embeddings of the Spot cage, same handles, same run.

    python benchmarks/bench_bbw.py [--smoke] [--handles 24] [--tetgen]

Embeddings: the Spot cage meshed by `cagejax.embedding.tetrahedralize` at edge length 0.031 of
the diagonal (about 3-5k vertices, most of the surface ones on the cage) and at 0.02 (about 14k
vertices, 11k free: the cached sparse-LU route), and with `--tetgen` (needs the `tetgen` package)
a TetGen mesh that adds no vertices on the surface (`pq1.5a3e-5Y`: 2.7k vertices, all but the 120
cage vertices free, many of them near the cage). For each: our QP (`bbw_problem(...).solve`) and
`igl.bbw(V, T, b, bc)` on the same `--handles` columns (evenly spaced; `all` for every handle),
their ratio, the largest weight difference and the active-set steps. `--smoke`: the cube cage.
Timings on a shared machine are noisy; compare the ratios within one run.
"""

from __future__ import annotations

import os
import sys
import time

# one BLAS thread: libigl (Eigen) uses one, so the comparison is like for like
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import parser, peak_rss_mb, print_table, setup  # noqa: E402


def _embeddings(args):
    from cagejax import embedding as emb
    from cagejax import shapes

    if args.smoke:
        cage = shapes.cube()
        yield "cube, tetrahedralize 0.2", cage, emb.tetrahedralize(cage, edge_length_fac=0.2)
        return
    _, cage = shapes.spot()
    for fac in (0.031, 0.02):
        yield f"spot, tetrahedralize {fac}", cage, emb.tetrahedralize(cage, edge_length_fac=fac)
    if args.tetgen:
        import tetgen

        out = tetgen.TetGen(np.asarray(cage.vertices), np.asarray(cage.all_triangles)).tetrahedralize(
            switches="pq1.5a0.00003YQ"
        )
        yield "spot, TetGen pq1.5a3e-5Y", cage, (np.asarray(out[0]), np.asarray(out[1]))


def main(argv=None):
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--handles", default="24", help="number of handles (evenly spaced), or 'all'")
    p.add_argument("--tetgen", action="store_true", help="add a TetGen embedding (needs `pip install tetgen`)")
    args = p.parse_args(argv)
    setup(args)
    import igl

    from cagejax import embedding as emb
    from cagejax.coordinates._bbw import bbw_problem

    rows = []
    for name, cage, (V, T) in _embeddings(args):
        bi, bv = emb.boundary_conditions(V, T, cage)
        k = bv.shape[1] if args.smoke or args.handles == "all" else min(int(args.handles), bv.shape[1])
        cols = np.unique(np.linspace(0, bv.shape[1] - 1, k).round().astype(int))
        g = np.ascontiguousarray(bv[:, cols])
        start = time.perf_counter()
        problem = bbw_problem(V, T, bi)
        W, _ = problem.solve(g)
        ours = time.perf_counter() - start
        start = time.perf_counter()
        W_igl = igl.bbw(V, np.asarray(T, dtype=np.int64), np.asarray(bi, dtype=np.int64), g)
        ref = time.perf_counter() - start
        route = "dense inverse" if problem.reduced.dense else "cached LU columns"
        rows.append({"embedding": name, "vertices": len(V), "free": len(problem.f), "handles": len(cols),
                     "route": route, "cagejax_s": ours, "igl_s": ref, "ratio": ours / ref,
                     "max_abs_diff": float(np.abs(W - W_igl).max()),
                     "steps_mean": float(np.mean(problem.iterations))})  # fmt: skip
        print_table(rows[-1:])
    print()
    print_table(rows)
    print(f"peak RSS {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
