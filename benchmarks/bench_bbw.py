"""BBW box QP next to `igl.bbw` on several embeddings of the Spot cage, same handles, same run.

    python benchmarks/bench_bbw.py [--smoke] [--handles 24] [--fine-handles 2] [--cores all,1]

Embeddings: the Spot cage meshed by `cagejax.embedding.tetrahedralize` at edge length 0.031 of
the diagonal (about 3-5k vertices, most of the surface ones on the cage) and at 0.02 (about 14k
vertices, 11k free: the sparse route; `--fine-handles` of its handles, since one handle takes
about a minute on one core on either side), and, when the `tetgen` package is installed, a
TetGen mesh that adds no vertices on the surface (`pq1.5a3e-5Y`: 2.7k vertices, all but the 120
cage vertices free, many of them near the cage). For each: our QP (`bbw_problem(...).solve`) and
`igl.bbw(V, T, b, bc)` on the same `--handles` columns (evenly spaced; `all` for every handle),
their ratio, the largest weight difference and the active-set steps.

Both solve the handles on parallel threads (libigl's `parallel_for`; our `workers`, one BLAS
thread each), so each embedding is timed twice: on every core of the machine (`all`) and with
the process pinned to one core (`1`, like for like per core). `--smoke`: the cube cage.
Timings on a shared machine are noisy; compare the ratios within one run.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import parser, peak_rss_mb, print_table, setup  # noqa: E402


def _embeddings(args):
    from cagejax import embedding as emb
    from cagejax import shapes

    if args.smoke:
        cage = shapes.cube()
        yield "cube, tetrahedralize 0.2", cage, emb.tetrahedralize(cage, edge_length_fac=0.2), None
        return
    _, cage = shapes.spot()
    yield "spot, tetrahedralize 0.031", cage, emb.tetrahedralize(cage, edge_length_fac=0.031), None
    try:
        import tetgen
    except ImportError:
        print("(no TetGen embedding: `pip install tetgen` to add it)")
    else:
        out = tetgen.TetGen(np.asarray(cage.vertices), np.asarray(cage.all_triangles)).tetrahedralize(
            switches="pq1.5a0.00003YQ"
        )
        yield "spot, TetGen pq1.5a3e-5Y", cage, (np.asarray(out[0]), np.asarray(out[1])), None
    yield "spot, tetrahedralize 0.02", cage, emb.tetrahedralize(cage, edge_length_fac=0.02), args.fine_handles


def _pinned(cores: str):
    """CPUs to run on: every one this process may use, or the first only."""
    allowed = sorted(os.sched_getaffinity(0))
    return set(allowed) if cores == "all" else set(allowed[: int(cores)])


def main(argv=None):
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--handles", default="24", help="number of handles (evenly spaced), or 'all'")
    p.add_argument("--fine-handles", type=int, default=2, help="handles on the 11k-free embedding")
    p.add_argument("--cores", default="all,1", help="comma-separated: 'all' and/or a number of cores")
    args = p.parse_args(argv)
    setup(args)
    import igl

    from cagejax import embedding as emb
    from cagejax.coordinates._bbw import bbw_problem

    rows = []
    initial = os.sched_getaffinity(0)
    for name, cage, (V, T), limit in _embeddings(args):
        bi, bv = emb.boundary_conditions(V, T, cage)
        k = bv.shape[1] if args.smoke or args.handles == "all" else min(int(args.handles), bv.shape[1])
        cols = np.unique(np.linspace(0, bv.shape[1] - 1, k).round().astype(int))
        if limit is not None:
            cols = cols[np.unique(np.linspace(0, len(cols) - 1, min(limit, len(cols))).round().astype(int))]
        g = np.ascontiguousarray(bv[:, cols])
        for cores in args.cores.split(","):
            cpus = _pinned(cores)
            os.sched_setaffinity(0, cpus)  # the threads both sides start inherit it
            try:
                start = time.perf_counter()
                problem = bbw_problem(V, T, bi)
                W, _ = problem.solve(g)
                ours = time.perf_counter() - start
                start = time.perf_counter()
                W_igl = igl.bbw(V, np.asarray(T, dtype=np.int64), np.asarray(bi, dtype=np.int64), g)
                ref = time.perf_counter() - start
            finally:
                os.sched_setaffinity(0, initial)
            route = "dense inverse" if problem.reduced.dense else "sparse LU"
            rows.append({"embedding": name, "vertices": len(V), "free": len(problem.f), "handles": len(cols),
                         "cores": len(cpus), "route": route, "cagejax_s": ours, "igl_s": ref, "ratio": ours / ref,
                         "max_abs_diff": float(np.abs(W - W_igl).max()),
                         "steps_mean": float(np.mean(problem.iterations))})  # fmt: skip
            print_table(rows[-1:])
    print()
    print_table(rows)
    print(f"peak RSS {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
