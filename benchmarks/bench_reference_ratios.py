"""Ratios against references measured in the same run: QGC vs QMVC on a quad cage, MVC called
directly vs jitted vs `bind`, MVC bind peak memory, and PMVC's direction count vs MVC.

    python benchmarks/bench_reference_ratios.py [--smoke] [--float32]

1. QGC bind on Spot's quad cage (68 vertices, 66 quads; CageModeler's `spot_quad_cage.obj`) next
   to QMVC bind on the same cage and points (CageModeler's ratio on a 34-quad cage: 2.8x).
2. `cagejax.coordinates.mvc(points, V, T)` called directly (it compiles itself), under an
   outer `jax.jit`, and through `bind`, on points inside the Spot cage (26k points; --smoke 2k).
3. MVC bind peak memory for 8k (one chunk), 26k and 104k points, each in a fresh process:
   peak resident memory during the bind (sampled every 2 ms) above the resident memory after
   import and after a warm-up bind of one chunk of other points (which compiles the chunk). The
   peak above the warm-up minus the weights is what the bind needs besides its result: the same
   for every size when memory is bounded by the weights plus a chunk. Linux only
   (`/proc/self/statm`).
4. PMVC for 384, 1536 and 3456 directions: bind time as a multiple of MVC's, reproduction
   error `max |W C - x| / diag`, the smallest weight, the discretization error (largest
   difference to PMVC with 4x the largest count) and the largest difference to MVC (where MVC
   is negative PMVC differs by design).
Timings on a shared machine are noisy; only the ratios measured in one run mean much.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's cagejax first
from _timing import best_time, parser, print_table, setup  # noqa: E402

_ROOT = Path(__file__).resolve().parents[1]
# the shared reference data next to the checkout (../shared), or above a worktree folder
_CAGEMODELER = next(
    (p / "shared" / "data" / "cagemodeler" for p in (_ROOT, _ROOT.parent, _ROOT.parent.parent)
     if (p / "shared" / "data" / "cagemodeler").is_dir()),
    _ROOT / "shared" / "data" / "cagemodeler",
)  # fmt: skip


def _inside_points(cj, cage, n, rng):
    """`n` points uniformly inside `cage` (winding number), the bind workload."""
    from cagejax.cages._geometry import inside_mask

    v = np.asarray(cage.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    out = []
    while sum(len(o) for o in out) < n:
        p = rng.uniform(lo, hi, (2 * n, 3))
        out.append(p[inside_mask(v, np.asarray(cage.all_triangles), p)])
    return np.concatenate(out)[:n]


def _quad_cage(cj, smoke=False):
    path = _CAGEMODELER / "spot_quad_cage.obj"
    if path.exists() and not smoke:
        return "spot quad cage", cj.load_cage(path)
    from cagejax import shapes

    return "box quad cage", shapes.box(divisions=(2, 2, 2) if smoke else (3, 3, 3), quads=True)


def qgc_vs_qmvc(cj, points, repeat, smoke=False):
    name, cage = _quad_cage(cj, smoke)
    rows = []
    times = {}
    for method in ("qmvc", "qgc"):
        times[method] = best_time(lambda m=method: cj.bind(points, cage, method=m).weights, repeat=repeat)
        rows.append({"cage": f"{name} ({cage.n_vertices} v, {cage.quads.shape[0]} quads)", "method": method,
                     "points": len(points), "bind_s": times[method],
                     "x_qmvc": times[method] / times["qmvc"]})  # fmt: skip
    return rows


def mvc_call_modes(cj, points, cage, repeat):
    import jax

    from cagejax.coordinates import mvc

    v, t = cage.vertices, cage.all_triangles
    jitted = jax.jit(mvc)
    modes = {
        "mvc(points, V, T) direct": lambda: mvc(points, v, t),
        "jax.jit(mvc)(points, V, T)": lambda: jitted(points, v, t),
        "bind(points, cage)": lambda: cj.bind(points, cage, method="mvc").weights,
    }
    rows = []
    ref = None
    for name, fn in modes.items():
        seconds = best_time(fn, repeat=repeat)
        ref = ref or seconds
        rows.append({"call": name, "points": len(points), "seconds": seconds, "x_direct": seconds / ref})
    return rows


_MEMORY_CHILD = r"""
import json, sys, threading, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", sys.argv[2] == "float64")
sys.path.insert(0, sys.argv[3])
import cagejax as cj
data = np.load(sys.argv[1])
points, cage = data["points"][: int(sys.argv[4])], cj.Cage(data["vertices"], data["triangles"])

def rss():  # current resident memory (MB), not the process's all-time peak
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20

peak = [0.0]
def sample(stop):
    while not stop.is_set():
        peak[0] = max(peak[0], rss())
        time.sleep(0.002)

after_import = rss()
jax.block_until_ready(cj.bind(data["warmup"], cage, method="mvc").weights)  # compiles the chunk
warm = rss()
stop = threading.Event()
thread = threading.Thread(target=sample, args=(stop,), daemon=True)
thread.start()
w = cj.bind(points, cage, method="mvc").weights
jax.block_until_ready(w)
stop.set()
thread.join()
print(json.dumps({"after_import": after_import, "warm": warm, "peak": max(peak[0], rss()),
                  "weights": w.nbytes / 2**20}))
"""


def mvc_bind_memory(points, cage, dtype_name, sizes):
    """Peak memory of an MVC bind of `n` points for each `n` in `sizes`, each in a fresh process
    after the same warm-up (one default chunk of other points, which compiles the chunk)."""
    import tempfile

    from cagejax._binding import DEFAULT_CHUNK_SIZE

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "input.npz")
        warmup = points[::-1][: min(len(points), DEFAULT_CHUNK_SIZE)]
        np.savez(path, points=points, warmup=warmup, vertices=np.asarray(cage.vertices),
                 triangles=np.asarray(cage.triangles))  # fmt: skip
        for n in sizes:
            out = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, path, dtype_name, str(_ROOT), str(n)],
                                 capture_output=True, text=True, check=True)  # fmt: skip
            m = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append({
                "points": n, "chunks": -(-n // DEFAULT_CHUNK_SIZE), "weights_MB": m["weights"],
                "peak_above_import_MB": m["peak"] - m["after_import"],
                "peak_above_warm_MB": m["peak"] - m["warm"],
                "above_warm_minus_weights_MB": m["peak"] - m["warm"] - m["weights"],
            })  # fmt: skip
    return rows


def pmvc_directions(cj, points, cage, repeat, counts):
    v = np.asarray(cage.vertices, dtype=np.float64)
    t_mvc = best_time(lambda: cj.bind(points, cage, method="mvc").weights, repeat=repeat)
    ref = np.asarray(cj.bind(points, cage, method="mvc").weights, dtype=np.float64)
    fine = 4 * max(counts)  # the discretization error is measured against 4x the directions
    finest = np.asarray(cj.bind(points, cage, method="pmvc", n_directions=fine).weights, dtype=np.float64)
    rows = []
    for n_dir in counts:
        seconds = best_time(lambda n=n_dir: cj.bind(points, cage, method="pmvc", n_directions=n).weights,
                            repeat=repeat)  # fmt: skip
        w = np.asarray(cj.bind(points, cage, method="pmvc", n_directions=n_dir).weights, dtype=np.float64)
        rows.append({"n_directions": n_dir, "points": len(points), "bind_s": seconds,
                     "x_mvc": seconds / t_mvc,
                     "repro/diag": float(np.abs(w @ v - points).max() / cage.diagonal()),
                     "min_w": float(w.min()), f"max|w-w({fine})|": float(np.abs(w - finest).max()),
                     "max|w-mvc|": float(np.abs(w - ref).max())})  # fmt: skip
    return rows


def main(argv=None):
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    setup(args)
    import cagejax as cj
    from cagejax import shapes

    dtype = np.float32 if args.float32 else np.float64
    rng = np.random.default_rng(0)
    repeat = 1 if args.smoke else 3
    mesh, spot_cage = shapes.spot()
    model = np.asarray(mesh.vertices, dtype=np.float64)

    print("QGC vs QMVC bind on a quad cage (same points, same run)")
    if args.smoke:
        quad_points = np.random.default_rng(1).uniform(-0.8, 0.8, (64, 3))
    else:
        quad_points = model
    print_table(qgc_vs_qmvc(cj, quad_points.astype(dtype), repeat, args.smoke))

    print("\nMVC: direct call (self-compiling) vs jax.jit vs bind")
    n_big = 1024 if args.smoke else 26000
    big = _inside_points(cj, spot_cage, n_big, rng).astype(dtype)
    print_table(mvc_call_modes(cj, big, spot_cage, repeat))

    print("\nMVC bind peak memory (a fresh process per size, same warm-up)")
    sizes = (256, 1024) if args.smoke else (8192, 26000, 104000)
    memory_points = _inside_points(cj, spot_cage, max(sizes), np.random.default_rng(2)).astype(dtype)
    print_table(mvc_bind_memory(memory_points, spot_cage, np.dtype(dtype).name, sizes))

    print("\nPMVC directions vs MVC (points of the Spot model, inside its cage)")
    n_pmvc = 32 if args.smoke else 512
    pts = model[rng.choice(len(model), n_pmvc, replace=False)].astype(dtype)
    counts = (96, 384) if args.smoke else (384, 1536, 3456)
    print_table(pmvc_directions(cj, pts, spot_cage, repeat, counts))
    print(f"\ndtype {np.dtype(dtype).name}; timings are noisy (shared machine), ratios are same-run")


if __name__ == "__main__":
    main()
