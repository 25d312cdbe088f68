"""Start-up time of one command-line call: without the persistent compilation cache, with an
empty cache (cold: compiles and fills it) and with the filled cache (warm), measured in the
same run, each as a fresh `python -m cagejax deform ...` process. `python -c "import cagejax"`
is the floor no cache can beat.

    python benchmarks/bench_startup.py            # Spot (2930 points), mvc and somigliana
    python benchmarks/bench_startup.py --smoke    # 400 points, mvc, one run each (CI)

Ratios are wall times over the no-cache run of the same method in this run. Measured on the
shared 2-core CPU (busy, float64, Spot, `deform` = bind + pose + write): import alone 9.6 s;
mvc 23.6 s without the cache, 23.4 s cold, 13.0 s warm (0.55x); somigliana 93 s without,
96 s cold, 27 s warm (0.29x).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _timing import parser, print_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def wall(command: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, env=env, cwd=ROOT)
    return time.perf_counter() - start


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=2, help="runs per mode (best is reported)")
    args = p.parse_args()
    import cagejax as cj
    from cagejax import shapes
    from cagejax.cli._core import demo_deformed_cage

    repeat = 1 if args.smoke else args.repeat
    methods = ["mvc"] if args.smoke else ["mvc", "somigliana"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        mesh, cage = shapes.spot()
        n = 400 if args.smoke else len(mesh.vertices)
        faces = mesh.faces if n == len(mesh.vertices) else np.zeros((0, 3), int)  # a point cloud when cut
        cj.save_mesh(d / "model.obj", mesh.vertices[:n], faces)
        cj.save_cage(d / "cage.obj", cage)
        deformed = cage.with_vertices(demo_deformed_cage(np.asarray(cage.vertices)))
        cj.save_cage(d / "deformed.obj", deformed)
        floor = min(wall([sys.executable, "-c", "import cagejax"], env) for _ in range(repeat))
        rows = [{"method": "-", "mode": "import cagejax only", "points": 0, "wall s": floor}]
        for method in methods:
            files = [str(d / name) for name in ("model.obj", "cage.obj", "deformed.obj")]
            out = str(d / "out.obj")
            command = [sys.executable, "-m", "cagejax", "deform", *files, "-o", out, "-m", method, "--no-progress"]
            if args.float32:
                command.append("--float32")
            cache = d / f"cache-{method}"
            off = min(wall(command, {**env, "CAGEJAX_COMPILE_CACHE": "0"}) for _ in range(repeat))
            cold = wall(command, {**env, "CAGEJAX_COMPILE_CACHE": str(cache)})
            warm = min(wall(command, {**env, "CAGEJAX_COMPILE_CACHE": str(cache)}) for _ in range(repeat))
            entries = sum(1 for f in cache.rglob("*") if f.is_file())
            modes = (("no cache", off), ("cold cache (fills it)", cold), (f"warm cache ({entries} entries)", warm))
            for mode, t in modes:
                rows.append({"method": method, "mode": mode, "points": n, "wall s": t, "vs no cache": t / off})
    print_table(rows, ["method", "mode", "points", "wall s", "vs no cache"])


if __name__ == "__main__":
    main()
