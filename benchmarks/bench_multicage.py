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


def scatter_pose(mb, vertices):
    """Reference: the same pose written into the output with one scatter per leaf and one for
    the blend zone, where `MultiBinding.deform` puts every point in place with one gather."""
    import jax.numpy as jnp

    out = jnp.zeros((mb.n_points, 3), vertices.dtype)
    for b, pid, vid in zip(mb.leaf_bindings, mb.leaf_point_ids, mb.leaf_vertex_ids, strict=True):
        if b is not None:
            out = out.at[pid].set(b.deform(vertices[vid]))
    if mb.blend_binding is not None:
        smooth = mb.blend_binding.deform(vertices[mb.enclosing_vertex_ids])
        beta = mb.blend_weights[:, None]
        out = out.at[mb.blend_point_ids].set(beta * out[mb.blend_point_ids] + (1.0 - beta) * smooth)
    return out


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
    scatter = jax.jit(scatter_pose)
    scatter_batch = jax.jit(jax.vmap(scatter_pose, in_axes=(None, 0)))
    rows = []
    for name, mc in models:
        if name.startswith("Spot"):
            points = mesh.vertices[:: max(1, len(mesh.vertices) // n)]
        else:
            points = rng.uniform(0.02, 0.98, size=(n, 3)) * mc.vertices.max(axis=0)
        t_bind = t_single_bind = float("inf")
        for _ in range(2):  # the second call is compiled
            start = time.perf_counter()
            mb = jax.block_until_ready(multicage.bind(points, mc, "mvc", blend_width=0.05, dtype=dtype))
            t_bind = min(t_bind, time.perf_counter() - start)
            start = time.perf_counter()
            single = jax.block_until_ready(cj.bind(points, mc.enclosing, "mvc", dtype=dtype))
            t_single_bind = min(t_single_bind, time.perf_counter() - start)
        shared = (mc.vertices + 0.02 * mc.diagonal * rng.normal(size=mc.vertices.shape)).astype(dtype)
        enclosing = shared[mc.enclosing_vertex_ids]
        batch, batch_enclosing = np.stack([shared] * 8), np.stack([enclosing] * 8)
        calls = [(deform, mb, shared), (scatter, mb, shared), (deform, single, enclosing)]
        calls += [(deform, mb, batch), (scatter_batch, mb, batch), (deform, single, batch_enclosing)]
        best = [best_time(fn, b, c, repeat=1) for fn, b, c in calls]
        for _ in range(rounds - 1):  # interleaved rounds: load drifts hit all cases alike
            best = [
                min(t, best_time(fn, b, c, repeat=1, warmup=0))
                for t, (fn, b, c) in zip(best, calls, strict=True)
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
                "scatter_ms": 1e3 * best[1],
                "single_ms": 1e3 * best[2],
                "x1_multi/single": best[0] / best[2],
                "x1_scatter/single": best[1] / best[2],
                "x8_multi/single": best[3] / best[5],
                "x8_scatter/single": best[4] / best[5],
                "bind_ratio": t_bind / t_single_bind,
            }
        )
    precision = "float32" if args.float32 else "float64"
    print(f"multicage (MVC leaves, blend 5%) vs single-cage MVC on the enclosing cage, {precision}")
    print_table(rows)


if __name__ == "__main__":
    main()
