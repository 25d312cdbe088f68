"""Multicage posing and binding cost against a single-cage MVC binding of the same points.

    python benchmarks/bench_multicage.py [--smoke] [--float32] [--points N]

Models: a box `[0, a] x [0, b] x [0, c]` split into k = 2, 4, 8 unit leaf boxes (grids 2x1x1,
2x2x1, 2x2x2), each leaf's sides subdivided into 3x3 quads, MVC in every leaf, blended over 5%
of the diagonal; and Spot split at the neck (2 leaves, MVC). The reference is a single-cage MVC
binding of the same points to the enclosing cage (the union of the leaves), posed by the same
deformed vertices. Each row gives the jitted `deform` time for one pose and a batch of 8, the
point-leaf pairs that carry weight per point, and the time of `multicage.bind` against
`cagejax.bind` (MVC, enclosing cage). Timings on a shared machine are noisy: compare the ratios
within one run (the deform cases are timed in interleaved rounds, best of each).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time, parser, print_table, setup  # noqa: E402


def main(argv=None):
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=20000)
    args = p.parse_args(argv)
    setup(args)
    import jax

    import cagejax as cj
    from cagejax import multicage, shapes

    n = 1500 if args.smoke else args.points
    rounds = 3 if args.smoke else 9
    dtype = np.float32 if args.float32 else np.float64
    rng = np.random.default_rng(0)
    models = [
        (f"{k} boxes", multicage.box_grid(s, 3)) for k, s in ((2, (2, 1, 1)), (4, (2, 2, 1)), (8, (2, 2, 2)))
    ]
    mesh, cage = shapes.spot()
    models.append(("Spot, 2 leaves", multicage.split_by_plane(cage, [0.0, 0.0, 1.0], -0.35)))
    deform = jax.jit(lambda b, c: b.deform(c))
    rows = []
    for name, mc in models:
        if name.startswith("Spot"):
            points = mesh.vertices[:: max(1, len(mesh.vertices) // n)]
        else:
            points = rng.uniform(0.02, 0.98, size=(n, 3)) * mc.vertices.max(axis=0)
        start = time.perf_counter()
        mb = jax.block_until_ready(multicage.bind(points, mc, "mvc", blend_width=0.05, dtype=dtype))
        t_bind = time.perf_counter() - start
        start = time.perf_counter()
        single = jax.block_until_ready(cj.bind(points, mc.enclosing, "mvc", dtype=dtype))
        t_single_bind = time.perf_counter() - start
        shared = (mc.vertices + 0.02 * mc.diagonal * rng.normal(size=mc.vertices.shape)).astype(dtype)
        enclosing = shared[mc.enclosing_vertex_ids]
        calls = [
            (mb, shared),
            (single, enclosing),
            (mb, np.stack([shared] * 8)),
            (single, np.stack([enclosing] * 8)),
        ]
        best = [best_time(deform, b, c, repeat=1) for b, c in calls]
        for _ in range(rounds - 1):  # interleaved rounds: load drifts hit all cases alike
            best = [
                min(t, best_time(deform, b, c, repeat=1, warmup=0))
                for t, (b, c) in zip(best, calls, strict=True)
            ]
        # point-vertex pairs that carry weight: each leaf's points times its vertices, and the blend zone
        pairs = sum(len(ids) * len(mc.leaf_vertex_ids[k]) for k, ids in enumerate(mb.leaf_point_ids))
        pairs += len(mb.blend_point_ids) * len(mc.enclosing_vertex_ids)
        rows.append(
            {
                "model": name,
                "points": len(points),
                "blend": len(mb.blend_point_ids),
                "pairs_vs_single": pairs / (len(points) * len(mc.enclosing_vertex_ids)),
                "multi_ms": 1e3 * best[0],
                "single_ms": 1e3 * best[1],
                "x1_ratio": best[0] / best[1],
                "x8_ratio": best[2] / best[3],
                "bind_ratio": t_bind / t_single_bind,
            }
        )
    precision = "float32" if args.float32 else "float64"
    print(f"multicage (MVC leaves, blend 5%) vs single-cage MVC on the enclosing cage, {precision}")
    print_table(rows)


if __name__ == "__main__":
    main()
