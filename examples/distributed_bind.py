"""A sharded bind over two processes with `jax.distributed`, checked against one process.

    python examples/distributed_bind.py [--points N] [--devices-per-process K]

starts two local worker processes (coordinator on 127.0.0.1), each with K forced host CPU
devices and owning half of the points; together they bind the points with
`cagejax.bind(global_points, cage, "mvc", devices=mesh)` over the mesh of all 2 K devices and
pose the binding, and each checks its shards of the weights and posed points against the
one-process binding computed here first. On a cluster, run the worker part on every host with
the coordinator's address instead (see the README's "Scale" section).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's cagejax

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)


def problem(n: int):
    from cagejax import shapes

    cage = shapes.cube()
    points = np.random.default_rng(0).uniform(-0.9, 0.9, (n, 3))
    deformed = np.asarray(cage.vertices) * np.array([1.2, 0.9, 1.0]) + 0.1
    return cage, points, deformed


def worker(args) -> None:
    jax.distributed.initialize(
        coordinator_address=f"127.0.0.1:{args.port}", num_processes=2, process_id=args.process_id
    )
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    import cagejax as cj

    cage, points, deformed = problem(args.points)
    mesh = Mesh(np.array(jax.devices()), ("points",))  # every device of both processes
    half = args.points // 2
    mine = points[args.process_id * half : (args.process_id + 1) * half]  # this process's points only
    global_points = jax.make_array_from_process_local_data(
        NamedSharding(mesh, P("points", None)), mine, (args.points, 3)
    )
    binding = cj.bind(global_points, cage, "mvc", devices=mesh, chunk_size=args.chunk_size)
    posed = binding.deform(deformed)
    ref = np.load(args.reference)
    err_w = max(float(np.max(np.abs(np.asarray(s.data) - ref["weights"][s.index]))) for s in
                binding.weights.addressable_shards)  # fmt: skip
    err_p = max(float(np.max(np.abs(np.asarray(s.data) - ref["posed"][s.index]))) for s in
                posed.addressable_shards)  # fmt: skip
    rows = sorted({(s.index[0].start, s.index[0].stop) for s in binding.weights.addressable_shards})
    print("RESULT", json.dumps({
        "process": jax.process_index(), "processes": jax.process_count(), "devices": len(jax.devices()),
        "local_devices": len(jax.local_devices()), "rows": rows, "weights_err": err_w, "pose_err": err_p,
        "weights_equal": err_w == 0.0,
    }), flush=True)  # fmt: skip
    jax.distributed.shutdown()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--chunk-size", type=int, default=512)
    p.add_argument("--devices-per-process", type=int, default=2)
    p.add_argument("--timeout", type=float, default=600)
    p.add_argument("--process-id", type=int, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--reference", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.process_id is not None:
        worker(args)
        return []

    import cagejax as cj

    shards = 2 * args.devices_per_process
    if args.points % shards:
        raise SystemExit(f"--points must be a multiple of {shards}")
    cage, points, deformed = problem(args.points)
    # one process, one device, the chunks each device of the two processes will bind
    one = cj.bind(points, cage, "mvc", chunk_size=min(args.chunk_size, args.points // shards))
    with tempfile.TemporaryDirectory() as tmp:
        reference = os.path.join(tmp, "reference.npz")
        np.savez(reference, weights=np.asarray(one.weights), posed=np.asarray(one.deform(deformed)))
        port = free_port()
        env = {**os.environ, "JAX_PLATFORMS": "cpu",
               "XLA_FLAGS": f"--xla_force_host_platform_device_count={args.devices_per_process}"}  # fmt: skip
        cmd = [sys.executable, __file__, "--points", str(args.points), "--chunk-size", str(args.chunk_size),
               "--port", str(port), "--reference", reference]  # fmt: skip
        procs = [subprocess.Popen([*cmd, "--process-id", str(i)], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for i in range(2)]  # fmt: skip
        results = []
        try:
            for proc in procs:
                out, err = proc.communicate(timeout=args.timeout)
                if proc.returncode != 0:
                    raise RuntimeError(f"worker failed ({proc.returncode}):\n{err[-3000:]}")
                results.append(
                    json.loads([ln for ln in out.splitlines() if ln.startswith("RESULT ")][-1][7:])
                )
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
    for r in results:
        print(f"process {r['process']} of {r['processes']}: {r['local_devices']} of {r['devices']} devices, "
              f"rows {r['rows']}, max |weights - one process| = {r['weights_err']:.3g}, "
              f"max |posed - one process| = {r['pose_err']:.3g}")  # fmt: skip
    ok = all(r["weights_err"] <= 1e-12 and r["pose_err"] <= 1e-12 for r in results)
    print("equal to the one-process binding" if ok else "MISMATCH with the one-process binding")
    if not ok:
        raise SystemExit(1)
    return results


if __name__ == "__main__":
    main()
