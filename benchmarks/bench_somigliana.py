"""Somigliana posing, batched posing, memory and compile time against MVC in the same run.

    python benchmarks/bench_somigliana.py [--smoke] [--points N]

Model: N points on the surface of Spot (26k by default: its vertices plus random points on its
triangles), cage: Spot's 120-vertex / 236-triangle cage, float64. References measured in the
same run: MVC's matmul pose `weights @ C'` (the yardstick for posing), MVC bind (memory,
compile). Pose times are best-of-5 after a compile run; memory and compile time are measured
in a fresh subprocess per method (peak RSS of the process, and above its RSS after import;
compile = first bind of 256 points minus the second; children run first). The global variant
without bulging stores ``T`` and ``sum_f K_f n_f``; the local variant and bulging store ``K_f n_f``
per face too. On a shared machine the absolute numbers are noisy: compare ratios within one run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _timing import best_time, parser, peak_rss_mb, print_table, setup


def _model(n: int):
    from cagejax import shapes

    mesh, cage = shapes.spot()
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    rng = np.random.default_rng(0)
    extra = max(n - len(v), 0)
    faces = f[rng.integers(0, len(f), extra)]
    w = rng.dirichlet(np.ones(3), extra)
    points = np.concatenate([v, np.einsum("nk,nkd->nd", w, v[faces])])[:n]
    return points, cage


def _peak_mb() -> float:
    """Peak RSS of this process (``VmHWM``: reset by exec, unlike ``ru_maxrss``, which a child
    inherits from its parent at fork)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return peak_rss_mb()


def child(args) -> None:
    """One method in a fresh process: compile time (256 points) and peak memory of a full bind."""
    import cagejax as cj

    rss0 = _peak_mb()
    points, cage = _model(args.points)
    # one compiled chunk shape for the small and the full bind: the second call and the full
    # bind reuse the first call's compilation
    opts = {"chunk_size": 256, **json.loads(args.child_options)}
    if args.child_storage == "float32":
        opts["dtype"] = "float32"
    small = points[:256]
    start = time.perf_counter()
    cj.bind(small, cage, method=args.child, **opts).weights.block_until_ready()
    first = time.perf_counter() - start
    start = time.perf_counter()
    cj.bind(small, cage, method=args.child, **opts).weights.block_until_ready()
    second = time.perf_counter() - start
    start = time.perf_counter()
    b = cj.bind(points, cage, method=args.child, **opts)
    b.weights.block_until_ready()
    full = time.perf_counter() - start
    stored = sum(a.size * a.dtype.itemsize for a in [b.weights, *b.extra.values()]) / 2**20
    print(json.dumps({"compile": first - second, "bind": full, "peak": _peak_mb(), "import": rss0,
                      "stored": stored}))  # fmt: skip


def _run_child(method: str, points: int, storage: str | None = None, options: dict | None = None) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", method, "--points", str(points),
           "--child-options", json.dumps(options or {})]  # fmt: skip
    if storage:
        cmd += ["--child-storage", storage]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=None, help="model points (default 26000; --smoke 300)")
    p.add_argument("--child", default=None, help=argparse_hidden())
    p.add_argument("--child-storage", default=None, help=argparse_hidden())
    p.add_argument("--child-options", default="{}", help=argparse_hidden())
    args = p.parse_args()
    setup(args)
    args.points = args.points or (300 if args.smoke else 26000)
    if args.child:
        child(args)
        return

    mem = []
    # --smoke: one (cheap) child, to check the machinery; Somigliana compiles once, below
    children = [("mvc", None, {})] + ([] if args.smoke else [
        ("somigliana", None, {}), ("somigliana", "float32", {}), ("somigliana", None, {"variant": "local"})
    ])  # fmt: skip
    for method, storage, options in children:
        r = _run_child(method, args.points, storage, options)
        label = " ".join(
            [method, *(f"{k}={v}" for k, v in options.items()), *(["float32 storage"] if storage else [])]
        )
        mem.append({"bind": label, "points": args.points,
                    "bind s": r["bind"], "compile s": r["compile"], "stored MB": r["stored"],
                    "peak RSS MB": r["peak"], "above import MB": r["peak"] - r["import"]})  # fmt: skip
    for r in mem:
        r["compile vs mvc"] = r["compile s"] / mem[0]["compile s"]
    print_table(mem)
    print()

    import jax
    import jax.numpy as jnp

    import cagejax as cj

    points, cage = _model(args.points)
    n = len(points)
    v = np.asarray(cage.vertices)
    rng = np.random.default_rng(1)
    batches = (1, 2) if args.smoke else (1, 4, 16)
    mvc = cj.bind(points, cage, method="mvc")
    local = cj.bind(points, cage, method="somigliana", variant="local")

    def derived(b, extra=None, **options):  # the arrays `bind` stores with these options (one bind)
        opts = tuple(sorted({**b.options_dict, **options}.items()))
        return cj.Binding(b.method, opts, b.cage, b.points, b.weights, extra or b.extra)

    def float32(b):  # = bind(..., dtype="float32")
        return derived(b, {k: a.astype(jnp.float32) for k, a in b.extra.items()})

    sc = derived(local, {"T_rows": local.extra["T_rows"], "KN_sum": local.extra["KN_rows"].sum(-1)},
                 variant="global")  # fmt: skip
    pose = jax.jit(cj.Binding.deform)
    rows = []
    bulging = derived(local, variant="global", bulging=1.0)
    cases = [("mvc (weights @ C')", mvc), ("somigliana", sc), ("somigliana float32 storage", float32(sc)),
             ("somigliana bulging=1", bulging), ("somigliana local", local),
             ("somigliana local float32 storage", float32(local))]  # fmt: skip
    if args.smoke:  # the machinery: one row per layout
        cases = cases[:3] + cases[4:5]
    for label, b in cases:
        row = {"pose": label, "points": n}
        for k in batches:
            cages = v[None] + 0.02 * cage.diagonal() * rng.normal(size=(k, *v.shape))
            arg = jnp.asarray(cages[0] if k == 1 else cages)
            per_pose = best_time(pose, b, arg, repeat=5) / k
            ref = best_time(pose, mvc, arg, repeat=5) / k  # again beside each row: the load drifts
            row[f"x{k} ms/pose"] = 1e3 * per_pose
            row[f"x{k} vs mvc"] = per_pose / ref
        row[f"x{batches[-1]}/x1 per pose"] = row[f"x{batches[-1]} ms/pose"] / row["x1 ms/pose"]
        rows.append(row)
    print_table(rows)
    rest = float(np.abs(np.asarray(pose(sc, jnp.asarray(v))) - points).max() / cage.diagonal())
    rest32 = float(np.abs(np.asarray(pose(float32(sc), jnp.asarray(v))) - points).max() / cage.diagonal())
    print(f"rest pose error / diag: float64 {rest:.1e}, float32 storage {rest32:.1e}")


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    main()
