"""Bind and pose times of the normal-control coordinates (GC, GC + exterior, SC global/local, QGC)
against MVC on the same model and cage (Spot and its 120-vertex cage; QGC also on a quad box cage
around Spot), and the memory of the Somigliana 3x3 blocks.

    python benchmarks/bench_normal_control.py [--smoke] [--float32]

Timings are best-of-3 wall times after a compile run, on a shared machine: noisy, compare the
ratios within one run only.

Measured on the shared 2-core machine (load average ~7, so absolute numbers are inflated and
the two MVC pose times of one run differ 2x; float64, Spot 2930 points, 120-vertex / 236-triangle
cage; box = 3x3x3-quad box around Spot):

    method                      points  bind s  bind/pt vs mvc  pose ms  pose/pt vs mvc
    mvc                         2930    0.053   1               0.26     1
    green                       2930    0.071   1.4             0.86     3.4
    green exterior=True         2930    0.092   1.8             0.90     3.5
    somigliana (global)         2930    0.92    17              6.2      24
    somigliana local bulging=1  2930    1.1     21              12.3     48
    mvc (box, triangulated)     2930    0.019   1               0.14     1
    qgc (box quads)             2930    8.2     438             1.14     8.0
    SC blocks: 3204 numbers per point = 25 KiB float64 (12.5 KiB float32); 100k points 2.39 GiB

    pose (same run)             points  pose ms  vs mvc  x8 ms  x8 vs mvc  grad ms  grad vs mvc
    mvc                         2930    0.51     1       1.0    1          0.75     1
    somigliana                  2930    6.5      13      12.8   13         27       36
    somigliana bulging=1        2930    5.8      11      15.5   15         21       28
    somigliana local            2930    9.3      18      29     29         41       54
    somigliana local bulging=1  2930    8.6      17      38     38         48       64

Somigliana binding used forward-mode Hessians before (about 200-1000x MVC, depending on the
load); its closed-form Hessians make it about 12-17x. Its pose was per-point einsums before
(150-180x MVC's pose global, 400-480x local, 2000 points); the stored blocks are now read by one
or two GEMMs against per-cage weights, about 15-25x (the blocks are 27x MVC's weights), and a
batch of deformed cages widens the GEMMs instead of re-reading the blocks.
"""

from __future__ import annotations

import numpy as np
from _timing import best_time, parser, peak_rss_mb, print_table, setup


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=None, help="number of model points (default: all)")
    p.add_argument("--sc-points", type=int, default=None, help="points for Somigliana (default: all)")
    args = p.parse_args()
    setup(args)

    import jax
    import jax.numpy as jnp

    import cagejax as cj
    from cagejax import shapes

    mesh, cage = shapes.spot()
    points = np.asarray(mesh.vertices)
    n = 64 if args.smoke else (args.points or len(points))
    n_sc = 16 if args.smoke else min(args.sc_points or n, n)
    points = points[:n]
    dtype = np.float32 if args.float32 else np.float64
    points = points.astype(dtype)
    cage = cj.Cage(np.asarray(cage.vertices, dtype), cage.triangles)
    lo, hi = points.min(0), points.max(0)
    pad = 0.05 * (hi - lo)
    box = shapes.box(lo=lo - pad, hi=hi + pad, divisions=(3, 3, 3), quads=True)
    box = cj.Cage(np.asarray(box.vertices, dtype), None, box.quads)
    box_tri = box.triangulated()

    rng = np.random.default_rng(0)
    cases = [
        ("mvc", cage, points, {}),
        ("green", cage, points, {}),
        ("green", cage, points, {"exterior": True}),
        ("somigliana", cage, points[:n_sc], {}),
        *([] if args.smoke else [("somigliana", cage, points[:n_sc], {"variant": "local", "bulging": 1.0})]),
        ("mvc", box_tri, points, {}),
        ("green", box_tri, points, {}),
        ("qgc", box, points, {}),
    ]
    rows = []
    ref = {}
    batch = 8
    for name, cg, pts, opts in cases:
        def do_bind(cg=cg, pts=pts, name=name, opts=opts):
            return cj.bind(pts, cg, method=name, **opts)

        t_bind = best_time(lambda: do_bind().weights, repeat=1)
        b = do_bind()
        v = np.asarray(cg.vertices)
        deformed = jnp.asarray(v + 0.02 * cg.diagonal() * rng.normal(size=v.shape), dtype)
        many = jnp.asarray(v[None] + 0.02 * cg.diagonal() * rng.normal(size=(batch, *v.shape)), dtype)
        pose = jax.jit(cj.Binding.deform)
        t_pose = best_time(pose, b, deformed)
        t_batch = best_time(pose, b, many)
        err = float(np.abs(np.asarray(pose(b, jnp.asarray(v))) - pts).max()) / cg.diagonal()
        label = name + "".join(f" {k}={v}" for k, v in opts.items())
        cage_name = "spot" if cg is cage else ("box quads" if cg is box else "box tris")
        key = (cage_name, len(pts))
        geometry = "spot" if cg is cage else "box"  # QGC on the quads vs MVC on their triangulation
        if name == "mvc":
            ref[geometry] = (t_bind / len(pts), t_pose / len(pts))
        mvc_bind, mvc_pose = ref[geometry]
        stored = sum(a.size * a.dtype.itemsize for a in [b.weights, *b.extra.values()]) / 2**20
        rows.append({
            "method": label, "cage": cage_name, "points": key[1], "bind s": t_bind,
            "bind/pt vs mvc": t_bind / len(pts) / mvc_bind, "pose ms": 1e3 * t_pose,
            "pose/pt vs mvc": t_pose / len(pts) / mvc_pose, f"pose x{batch} ms": 1e3 * t_batch,
            "stored MB": stored, "rest err/diag": err,
        })  # fmt: skip
    print_table(rows)
    c, t = cage.n_vertices, cage.all_triangles.shape[0]
    per_point = 9 * c + 3 * t
    print(
        f"\nSomigliana binding: T (n, {c}, 3, 3) + K n (n, {t}, 3): {per_point} numbers per point = "
        f"{per_point * 8 / 1024:.1f} KiB float64, {per_point * 4 / 1024:.1f} KiB float32 "
        f"(bind(..., dtype='float32')); 100k points: {1e5 * per_point * 8 / 2**30:.2f} GiB float64 "
        "(see bench_somigliana.py for pose, memory and compile time at 26k points)"
    )
    pose_table(args, cage, points[:n_sc], dtype, rng)
    print(f"peak RSS {peak_rss_mb():.0f} MB")


def pose_table(args, cage, points, dtype, rng) -> None:
    """Somigliana pose variants against MVC's `weights @ C'` on the same points, in the same run:
    one pose, a batch of 8 deformed cages, and the gradient of a loss w.r.t. the cage vertices."""
    import jax
    import jax.numpy as jnp

    import cagejax as cj

    batch = 8
    v = np.asarray(cage.vertices)
    deformed = jnp.asarray(v + 0.02 * cage.diagonal() * rng.normal(size=v.shape), dtype)
    many = jnp.asarray(v[None] + 0.02 * cage.diagonal() * rng.normal(size=(batch, *v.shape)), dtype)
    pose = jax.jit(cj.Binding.deform)
    grad = jax.jit(jax.grad(lambda b, d: jnp.sum(b.deform(d) ** 2), argnums=1))
    variants = [("mvc", cj.bind(points, cage, method="mvc"))]
    # each variant binds with its options: the global variant without bulging stores only
    # sum_f K_f n_f, the others K_f n_f per face
    for opts in ({}, {"bulging": 1.0}, {"variant": "local"}, {"variant": "local", "bulging": 1.0}):
        if args.smoke and opts.get("bulging"):
            continue
        label = "somigliana" + "".join(f" {k}={val}" for k, val in opts.items())
        variants.append((label, cj.bind(points, cage, method="somigliana", **opts)))
    rows, ref = [], {}
    for label, b in variants:
        row = {"pose": label, "points": len(points)}
        # --smoke: one pose per variant only (each function compiles once per variant)
        for name, fn, arg in [("pose", pose, deformed), (f"x{batch}", pose, many), ("grad", grad, deformed)]:
            if args.smoke and name != "pose":
                continue
            seconds = best_time(fn, b, arg)
            ref.setdefault(name, seconds)
            row.update({f"{name} ms": 1e3 * seconds, f"{name} vs mvc": seconds / ref[name]})
        rows.append(row)
    print()
    print_table(rows)


if __name__ == "__main__":
    main()
