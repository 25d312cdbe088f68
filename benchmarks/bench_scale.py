"""Throughput of bind and pose against the number of devices and the model size, with memory.

Every run is its own subprocess, so that its peak resident memory (`ru_maxrss`) is its own and
the forced host device count (`XLA_FLAGS=--xla_force_host_platform_device_count=k`, read by JAX
at start-up) can differ per run:

- devices: MVC on the cube cage, `bind(..., devices=jax.devices()[:k])` and one pose of the
  sharded binding, for k = 1, 2, 4 forced host devices (speed-up against k = 1 of the same run;
  forced host devices share this machine's cores, so they show the overhead of sharding more than
  a gain);
- model size: 1e4 .. 1e7 points on one device, in memory and into a binding folder
  (`bind(..., out=...)`, pose from the memory map in chunks);
- the same on the GPU when JAX finds one.

`bind_peak_mb` is the peak resident memory of the run after binding, `peak_mb` after posing too
(both include JAX's own start-up, about 350 MB; pages of a mapped weights file read while
posing count as resident, though the kernel can drop them). Compilation is outside the timings
(for 1e7 points the per-size steps compile inside, a negligible part).

    python benchmarks/bench_scale.py [--smoke] [--float32]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from _timing import parser, print_table

WORKER = r"""
import json, os, resource, sys, tempfile, time
import numpy as np
cfg = json.loads(sys.argv[1])
import jax
if not cfg["float32"]:
    jax.config.update("jax_enable_x64", True)
sys.path.insert(0, cfg["root"])
import cagejax as cj
from cagejax import shapes

dtype = np.float32 if cfg["float32"] else np.float64
cage = shapes.cube()
cage = cj.Cage(np.asarray(cage.vertices, dtype), cage.triangles)
n = cfg["n"]
pts = np.random.default_rng(0).uniform(-0.9, 0.9, (n, 3)).astype(dtype)
deformed = (np.asarray(cage.vertices) * np.array([1.2, 0.9, 1.0])).astype(dtype)
devices = jax.devices()[: cfg["devices"]]
kw = {"chunk_size": cfg["chunk"]}
if cfg["folder"]:
    kw["out"] = os.path.join(tempfile.mkdtemp(), "b")
elif cfg["devices"] > 1:
    kw["devices"] = devices

def bind():
    return cj.bind(pts, cage, "mvc", **kw)

def pose(b):
    if cfg["folder"]:
        return b.deform(deformed, chunk_size=cfg["pose_chunk"])
    return b.deform(deformed)

warm = {**kw, "out": os.path.join(tempfile.mkdtemp(), "w")} if cfg["folder"] else kw
small = cj.bind(pts[: min(n, cfg["chunk"] * len(devices))], cage, "mvc", **warm)
jax.block_until_ready(pose(small))  # compile the method and the pose outside the timings
if n <= 10**6:  # and the small per-size steps (buffers, trimming): timings without compilation
    jax.block_until_ready(cj.bind(pts, cage, "mvc", **warm))
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t = time.perf_counter(); b = jax.block_until_ready(bind()); t_bind = time.perf_counter() - t
bind_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
jax.block_until_ready(pose(b))  # the pose of the full size compiles once
t = time.perf_counter(); jax.block_until_ready(pose(b)); t_pose = time.perf_counter() - t
print("RESULT", json.dumps({
    "platform": devices[0].platform, "devices": len(devices), "n": n,
    "bind_pts_s": n / t_bind, "pose_pts_s": n / t_pose,
    "bind_peak_mb": bind_mb, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "start_mb": rss0,
    "weights_mb": b.weights.nbytes / 2**20,
}))
"""


def run(cfg: dict, forced_devices: int | None, gpu: bool = False) -> dict | None:
    env = dict(os.environ)
    if gpu:
        env.pop("JAX_PLATFORMS", None)
    else:
        env["JAX_PLATFORMS"] = "cpu"
        if forced_devices:
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={forced_devices}"
    proc = subprocess.run([sys.executable, "-c", WORKER, json.dumps(cfg)], env=env, capture_output=True,
                          text=True, timeout=3600)  # fmt: skip
    if proc.returncode != 0:
        if gpu:
            return None
        raise RuntimeError(proc.stderr[-3000:])
    return json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])


def gpu_available() -> bool:
    env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
    probe = "import jax; print(jax.default_backend())"
    proc = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=300)
    return proc.returncode == 0 and proc.stdout.strip().endswith("gpu")


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--no-gpu", action="store_true", help="skip the GPU runs even when a GPU is present")
    args = p.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    base = {"root": root, "float32": args.float32, "chunk": 8192, "pose_chunk": 2**18, "folder": False}
    device_n = 2**14 if args.smoke else 2**20
    device_counts = (1, 2) if args.smoke else (1, 2, 4)
    sizes = (10_000,) if args.smoke else (10_000, 100_000, 1_000_000, 10_000_000)
    if args.smoke:
        base["chunk"] = 4096

    rows = []
    for k in device_counts:
        r = run({**base, "n": device_n, "devices": k}, forced_devices=k)
        rows.append(r)
    ref = rows[0]
    for r in rows:
        r["bind_vs_1"] = r["bind_pts_s"] / ref["bind_pts_s"]
        r["pose_vs_1"] = r["pose_pts_s"] / ref["pose_pts_s"]
    print(
        f"MVC on the cube cage, {device_n} points, forced host devices "
        f"({'float32' if args.float32 else 'float64'})"
    )
    print_table(rows, ["platform", "devices", "n", "bind_pts_s", "bind_vs_1", "pose_pts_s", "pose_vs_1",
                       "bind_peak_mb", "peak_mb", "weights_mb"])  # fmt: skip

    targets = [("cpu", False)]
    if not args.no_gpu and gpu_available():
        targets.append(("gpu", True))
    for name, gpu in targets:
        rows = []
        for n in sizes:
            for folder in (True,) if args.smoke else (False, True):  # smoke: memory is timed above
                r = run({**base, "n": n, "devices": 1, "folder": folder}, forced_devices=None, gpu=gpu)
                if r is None:
                    break
                r["storage"] = "folder (mmap)" if folder else "memory"
                rows.append(r)
        print(f"\nMVC on the cube cage, one {name} device, against model size")
        print_table(rows, ["platform", "n", "storage", "bind_pts_s", "pose_pts_s", "bind_peak_mb", "peak_mb",
                           "weights_mb"])  # fmt: skip


if __name__ == "__main__":
    main()
