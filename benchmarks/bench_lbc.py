"""LBC (local barycentric coordinates) ADMM: time per iteration and to convergence.

Problem: the Spot cage (120 vertices) embedded in a ~3.1k-vertex / ~15k-tet pytetwild mesh,
square locality scheme. References measured in the same run: the same ADMM iteration written
with NumPy/SciPy (sparse gradient operator, the same pre-factored solve), which also checks the
JAX iterates; and the published iteration (box weight 1, rho 10, alpha 1) and CageModeler's
settings (rho 100, alpha 1.65) for their 400-iteration budget, run by this implementation. The
issue quotes the published C++ solver (Eigen + OpenMP) at about 40 s for 400 iterations at this
size on a 2-core CPU; that figure is quoted, not measured here.

"Converged" is the certified relative duality gap (energy above a proven lower bound on the
optimum, see `cagejax._admm`) with the box violation below 1e-4.

    python benchmarks/bench_lbc.py [--smoke] [--max-iter N] [--edge-length F] [--embedding mesh.npz]

Recorded (2-core CPU shared with other jobs, 3117 vertices / 14553 tets, same run for all rows):
- per iteration: JAX dense 162 ms (float64), 78 ms (float32); NumPy/SciPy 581 ms (3.6x); JAX and
  NumPy iterates agree to 4e-15.
- published iteration, 400 its: 37.3 s, energy 6.6% above the converged one, box violation 1.1e-2;
  CageModeler settings, 400 its: 34.2 s, energy +12%.
- cagejax defaults, certified gap 1e-3: 600 its, 64.3 s in float64, 25.4 s in float32 (what bind
  runs), box violation 2.3e-5; gap 1e-2: 270 its, 13.5 s (float32), energy +0.3%.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's cagejax

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from _timing import parser, peak_rss_mb, print_table, setup


def numpy_admm(lbc_setup, config, iters):
    """The same scaled ADMM iteration (fixed rho) in NumPy/SciPy: the reference."""
    p = lbc_setup.problem
    tets = np.asarray(p.tets)
    coef = np.asarray(p.coef, np.float64)
    m, n = len(tets), lbc_setup.n_vertices
    f = p.n_free
    rows = (3 * np.arange(m)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)
    cols = np.broadcast_to(tets[:, :, None], (m, 4, 3))
    g_full = sp.csr_matrix((coef.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * m, n))
    g_free, g_bound = g_full[:, :f], g_full[:, f:]
    g_free_t = g_free.T.tocsr()
    zb = np.asarray(lbc_setup.boundary_values, np.float64)
    weights = np.asarray(lbc_setup.locality, np.float64)
    h = np.asarray(p.particular, np.float64)
    q = np.asarray(p.rowspace, np.float64)
    kinv = (lambda r: np.asarray(p.kinv_dense) @ r) if p.kinv_dense is not None else p.kinv_host.host_solve
    e = g_bound @ zb
    j = g_free @ h + e
    z = np.asarray(lbc_setup.z_init, np.float64)
    x, w = g_free @ z + e, z.copy()
    u1, u2 = np.zeros_like(x), np.zeros_like(w)
    rho, a = float(config.rho), float(config.alpha)
    s2 = float(p.box_weight)
    for _ in range(iters):
        rhs = g_free_t @ (x - u1 - j) + s2 * (w - u2 - h)
        rhs = rhs - (rhs @ q) @ q.T
        z = kinv(rhs) + h
        grad = g_free @ z + e
        xh, wh = a * grad + (1 - a) * x, a * z + (1 - a) * w
        v = (xh + u1).reshape(m, 3, -1)
        norm = np.linalg.norm(v, axis=1)
        scale = np.maximum(0.0, 1.0 - weights / rho / np.where(norm > 0, norm, 1.0))
        x = (v * scale[:, None, :]).reshape(3 * m, -1)
        w = np.clip(wh + u2, 0.0, 1.0)
        u1, u2 = u1 + xh - x, u2 + wh - w
    out = np.zeros((n, zb.shape[1]))
    out[np.asarray(lbc_setup.free)] = z
    out[np.asarray(lbc_setup.bound)] = zb
    return out


def grid_embedding(cells: int):
    """Kuhn tet mesh of the cube [-1, 1]^3 (6 tets per grid cell): a quick embedding for --smoke."""
    axis = np.linspace(-1.0, 1.0, cells + 1)
    x = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(x)).reshape(cells + 1, cells + 1, cells + 1)
    kuhn = [(0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)]
    tets = []
    for i in range(cells):
        for j in range(cells):
            for k in range(cells):
                corners = [idx[i + a, j + b, k + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
                tets += [[corners[q] for q in t] for t in kuhn]
    return x, np.array(tets)


def main():
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--max-iter", type=int, default=3000, help="iteration cap of the converged run")
    ap.add_argument("--edge-length", type=float, default=0.032, help="tetrahedralize edge_length_fac")
    ap.add_argument("--solvers", default="dense,sparse", help="linear solvers to time")
    ap.add_argument("--embedding", help="an .npz with the tet mesh (v, t) to use instead of meshing")
    args = ap.parse_args()
    setup(args)
    from cagejax import embedding, shapes
    from cagejax.coordinates._lbc import LBCConfig, lbc_energy, prepare_lbc, solve_lbc

    dtype = jnp.float32 if args.float32 else jnp.float64
    if args.smoke:
        cage = shapes.cube()
        edge, max_iter, per_iter, numpy_iters = None, 3000, 20, 20
    else:
        cage = shapes.spot()[1]
        edge, max_iter, per_iter, numpy_iters = args.edge_length, args.max_iter, 20, 10
    t0 = time.perf_counter()
    if args.embedding:
        with np.load(args.embedding) as data:
            tv, tt = data["v"], data["t"]
    elif args.smoke:
        tv, tt = grid_embedding(6)
    else:
        tv, tt = embedding.tetrahedralize(cage, edge_length_fac=edge)
    t_mesh = time.perf_counter() - t0
    bidx, bval = embedding.boundary_conditions(tv, tt, cage)
    print(f"cage {cage.n_vertices} vertices; embedding {len(tv)} vertices, {len(tt)} tets, "
          f"{len(bidx)} on the cage (meshing {t_mesh:.1f} s); "
          f"{jax.default_backend()}, {dtype.__name__}")  # fmt: skip

    rows = []
    setups = {}
    for solver in args.solvers.split(","):
        t0 = time.perf_counter()
        s = prepare_lbc(tv, tt, cage.vertices, bidx, bval, scheme="square", linear_solver=solver, dtype=dtype)
        t_prep = time.perf_counter() - t0
        setups[solver] = s
        # fixed number of iterations: a tolerance that cannot be met
        fixed = LBCConfig(max_iter=per_iter, gap_rtol=1e-30)
        t0 = time.perf_counter()
        jax.block_until_ready(solve_lbc(s, config=fixed))
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(solve_lbc(s, config=fixed))
        ms = (time.perf_counter() - t0) / per_iter * 1e3
        rows.append({"what": f"jax ADMM iteration ({solver})", "ms/iter": ms, "setup s": t_prep,
                     "compile+first s": t_first})  # fmt: skip

    s = setups[args.solvers.split(",")[0]]
    # the NumPy reference, checked against the JAX iterates (fixed rho)
    ref_cfg = LBCConfig(rho=0.05, max_iter=numpy_iters, check_every=numpy_iters, gap_rtol=1e-30)
    t0 = time.perf_counter()
    w_np = numpy_admm(s, ref_cfg, numpy_iters)
    ms_np = (time.perf_counter() - t0) / numpy_iters * 1e3
    w_jax = np.asarray(solve_lbc(s, config=ref_cfg)[0], np.float64)
    rows.append({"what": "numpy/scipy ADMM iteration (reference)", "ms/iter": ms_np,
                 "max |w_jax - w_numpy|": float(np.abs(w_jax - w_np).max())})  # fmt: skip

    runs = []
    # the published iteration and CageModeler's settings: box weight 1, fixed rho, 400 iterations
    budget = 40 if args.smoke else 400
    published = prepare_lbc(tv, tt, cage.vertices, bidx, bval, scheme="square", box_weight=1.0, dtype=dtype)
    for name, rho, alpha in (("published iteration (rho 10, alpha 1)", 10.0, 1.0),
                             ("CageModeler settings (rho 100, alpha 1.65)", 100.0, 1.65)):  # fmt: skip
        runs.append((f"{name}, {budget} its", published, LBCConfig(rho=rho, alpha=alpha, max_iter=budget, gap_rtol=1e-30)))
    runs.append(("cagejax, float64 solve, gap 0.001", s, LBCConfig(max_iter=max_iter)))
    s32 = prepare_lbc(tv, tt, cage.vertices, bidx, bval, scheme="square", dtype=jnp.float32)
    for gap in (1e-2, 1e-3):  # the float32 solve is what bind(method="lbc") runs by default
        runs.append((f"cagejax, float32 solve, gap {gap:g}", s32, LBCConfig(gap_rtol=gap, max_iter=max_iter)))
    fixed = LBCConfig(max_iter=per_iter, gap_rtol=1e-30)
    jax.block_until_ready(solve_lbc(s32, config=fixed))
    t0 = time.perf_counter()
    jax.block_until_ready(solve_lbc(s32, config=fixed))
    rows.insert(1, {"what": "jax ADMM iteration (dense, float32)", "ms/iter": (time.perf_counter() - t0) / per_iter * 1e3})
    results = []
    for name, st, cfg in runs:
        # compile first (max_iter is traced: same program)
        jax.block_until_ready(solve_lbc(st, config=dataclasses.replace(cfg, max_iter=cfg.check_every)))
        t0 = time.perf_counter()
        w, r = jax.block_until_ready(solve_lbc(st, config=cfg))
        results.append((name, w, r, time.perf_counter() - t0))
    e_ref = float(lbc_energy(s, results[2][1]))
    for name, w, r, t in results:
        rows.append({
            "what": name, "iterations": int(r.iterations), "seconds": t, "converged": bool(r.converged),
            "gap": float(r.gap), "box viol.": float(r.box_violation),
            "energy / converged": float(lbc_energy(s, jnp.asarray(w, s.z_init.dtype))) / e_ref,
        })  # fmt: skip
    columns = ["what", "ms/iter", "setup s", "compile+first s", "iterations", "seconds", "converged",
               "gap", "box viol.", "energy / converged", "max |w_jax - w_numpy|"]  # fmt: skip
    print_table(rows, columns)
    jax_ms = rows[0]["ms/iter"]
    t_pub, t64, t32 = results[0][3], results[2][3], results[-1][3]
    print(f"ratio numpy/jax time per iteration: {ms_np / jax_ms:.2f}; converged (gap 1e-3) in "
          f"{t64:.1f} s (float64) / {t32:.1f} s (float32) vs {t_pub:.1f} s for {budget} iterations of the "
          f"published iteration here (~40 s quoted for the C++ solver, 2-core CPU); "
          f"peak RSS {peak_rss_mb():.0f} MB")  # fmt: skip
    w_c = np.asarray(results[2][1])
    support = (w_c > 1e-3).sum(0).mean()
    print(f"mean support of a converged weight: {support:.0f} of {len(tv)} vertices (w > 1e-3)")


if __name__ == "__main__":
    main()
