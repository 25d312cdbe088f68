"""Bind time of MEC and MLC (batched per-point Newton solves) next to MVC (closed form), same run.

Points: the Spot mesh vertices plus surface samples pulled slightly inward (26k in all by
default), bound to its 120-vertex cage (236 triangles) with `cagejax.bind` (host-side checks
included). `compile_s` is the first call on one chunk (compilation plus one chunk), `warm_s`
the best of `--repeat` binds of all points afterwards; `vs_mvc` columns divide by MVC's numbers
from the same run. Goals (issue 14): MEC at most 2.5x and MLC at most 4x MVC's warm bind time.

    python benchmarks/bench_probabilistic.py [--smoke] [--float32] [--points N] [--repeat R]

Recorded 2026-12-21, float64, the otherwise idle 2-core machine, 26,000 points, compile = first
chunk of 8192, host-side checks included, 1024 points per batched Newton solve (the default for
this cage):

    method  compile_s  compile_vs_mvc  warm_s  warm_vs_mvc  max_repro_err/diag  fallback_points
    mvc     4.087      1               0.5746  1            2.0e-15             0
    mec     3.353      0.82            1.312   2.28         9.7e-11             0
    mlc     6.862      1.68            2.065   3.59         1.9e-11             54

With the former 128 points per solve, in a run of its own on the idle machine: mec 4.0x, mlc
5.1x (2.3x and 3.8x when the machine was loaded, which slows the multithreaded MVC more).
The same script on the previous implementation (optimistix per-point Newton, unnormalized MLC
averaging), in a run of its own: mec 10.2x and mlc 10.5x MVC warm, compile 2.1x and 2.8x MVC.
MLC's remaining cost is mostly the two dense (3t x c) incidence products per point (averaging
and back-transform); its host-side inside check (libigl winding numbers) costs about 0.4x an
MVC bind.
"""

from __future__ import annotations

import time

import numpy as np
from _timing import parser, peak_rss_mb, print_table, setup


def sample_points(mesh, cage, n: int) -> np.ndarray:
    """Mesh vertices, then surface samples moved 1e-3 diagonals inward: `n` points."""
    import trimesh

    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    extra = max(n - len(mesh.vertices), 0)
    samples, fi = trimesh.sample.sample_surface(tm, max(extra, 1), seed=0)
    inward = -np.asarray(tm.face_normals)[fi] * 1e-3 * cage.diagonal()
    return np.concatenate([np.asarray(mesh.vertices), samples + inward])[:n]


def main():
    p = parser(__doc__)
    p.add_argument("--points", type=int, default=26_000)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    setup(args)
    import cagejax as cj
    from cagejax import shapes

    mesh, cage = shapes.spot()
    n = 600 if args.smoke else args.points
    chunk = 300 if args.smoke else 8192
    dtype = np.float32 if args.float32 else np.float64
    points = sample_points(mesh, cage, n).astype(dtype)
    methods = ["mvc", "mec", "mlc"]
    compile_s, warm, bindings = {}, dict.fromkeys(methods, float("inf")), {}
    for method in methods:
        start = time.perf_counter()
        first = cj.bind(points[:chunk], cage, method=method, chunk_size=chunk, progress=False)
        first.weights.block_until_ready()
        compile_s[method] = time.perf_counter() - start
    for _ in range(1 if args.smoke else args.repeat):  # interleaved: the load of a shared machine varies
        for method in methods:
            start = time.perf_counter()
            b = cj.bind(points, cage, method=method, chunk_size=chunk, progress=False)
            b.weights.block_until_ready()
            warm[method] = min(warm[method], time.perf_counter() - start)
            bindings[method] = b
    rows = []
    for method in methods:
        b = bindings[method]
        err = float(np.abs(np.asarray(b.deform(cage.vertices)) - points).max() / cage.diagonal())
        fallback = int(np.count_nonzero(np.asarray(b.extra["fallback"]))) if "fallback" in b.extra else 0
        rows.append({"method": method, "points": len(points), "compile_s": compile_s[method],
                     "compile_vs_mvc": compile_s[method] / compile_s["mvc"], "warm_s": warm[method],
                     "us_per_point": 1e6 * warm[method] / len(points),
                     "warm_vs_mvc": warm[method] / warm["mvc"],
                     "max_repro_err/diag": err, "min_weight": float(np.asarray(b.weights).min()),
                     "fallback_points": fallback})  # fmt: skip
    print_table(rows)
    print(f"peak RSS {peak_rss_mb():.0f} MB; cage {cage.n_vertices} vertices, {cage.n_faces} faces; "
          f"goals: mec warm_vs_mvc <= 2.5, mlc <= 4")  # fmt: skip


if __name__ == "__main__":
    main()
