"""Systems: multicage posing, keyframed animation and skeleton posing, each next to a plain
`Binding.deform` reference timed in the same run.

    python benchmarks/bench_systems.py [--smoke] [--frames 48]

On Spot (2930 vertices, 120-vertex cage; `--smoke`: a 400-vertex subset):

- multicage: the cage split at the neck, Green coordinates for the head and MVC for the body,
  blended over 5% of the diagonal; `deform` (jitted, one pose and a batch of 8) against single-cage
  MVC and single-cage Green posing of the same points;
- animate: `cagejax.animate` of F frames (one vmap) against a Python loop of F jitted
  `Binding.deform` calls on the same interpolated cages;
- skeleton: `SkeletonRig.pose` (jitted: forward kinematics, LBS, the pre-factored cage fit, posing)
  against one jitted MVC `deform`; and the Levenberg-Marquardt fit through Green posing.

Timings on a shared machine are noisy: compare the ratios within one run.

Recorded 2026-12-15 on the shared 2-core dev machine (heavily loaded, so single numbers are
noisy; the deform rows come from interleaved rounds), float64, `--frames 24`:

    2930 points, 687 in the blend zone
    task                                  x1_ms   x8_ms   x1_vs_mvc
    deform: single MVC                    0.4295  0.8925  1
    deform: single Green                  0.9528  2.563   2.219
    deform: multicage GC head + MVC body  0.7431  1.565   1.73
    method  frames  animate_ms  loop_of_deform_ms  ratio
    mvc     24      3.72        21.91              0.1698
    green   24      16.25       49.66              0.3273

and, from an earlier run of the same script (before interleaving):

    method  pose_ms   deform_ms  ratio
    mvc     0.9859    3.975      0.248
    green   3.54e+04  0.7208     4.911e+04

The multicage poses for 1.7x a single-cage MVC deform (three sub-bindings and the blend), 24
animation frames in one vmap take 0.17-0.33x a loop of 24 jitted `deform` calls, the linear
skeleton fit is of the order of one `deform` (the 0.25 ratio is load noise: the pose includes a
deform), and the Levenberg-Marquardt fit through Green posing is slow on the full model (35 s
per pose: a dense 8790 x 360 Jacobian per step and a 360 x 360 Hessian for the implicit
derivative).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cagejax
from _timing import best_time, parser, print_table, setup  # noqa: E402


def main(argv=None):
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=48)
    args = p.parse_args(argv)
    setup(args)
    import jax
    import jax.numpy as jnp

    import cagejax as cj
    from cagejax import multicage, shapes, skeleton
    from cagejax._animate import interpolate_keyframes

    mesh, cage = shapes.spot()
    points = mesh.vertices[::7] if args.smoke else mesh.vertices
    frames = 8 if args.smoke else args.frames
    repeat = 3 if args.smoke else 7
    dtype = np.float32 if args.float32 else np.float64
    v = np.asarray(cage.vertices)
    rng = np.random.default_rng(0)
    rows = []

    def deform_fn(_):
        return jax.jit(lambda b, c: b.deform(c))

    # multicage vs single cages
    mc = multicage.split_by_plane(cage, [0.0, 0.0, 1.0], -0.35)
    mb = multicage.bind(points, mc, ["green", "mvc"], blend_width=0.05, dtype=dtype)
    mvc = cj.bind(points, cage, "mvc", dtype=dtype)
    green = cj.bind(points, cage, "green", dtype=dtype)
    shared = (mc.vertices + 0.02 * rng.normal(size=mc.vertices.shape)).astype(dtype)
    deformed = (v + 0.02 * rng.normal(size=v.shape)).astype(dtype)
    cases = (("single MVC", mvc, deformed), ("single Green", green, deformed),
             ("multicage GC head + MVC body", mb, shared))  # fmt: skip
    # interleaved rounds (each case once per round, best over rounds): load drifts hit all alike
    calls = [(deform_fn(b), b, c) for _, b, c in cases] + [
        (deform_fn(b), b, np.stack([c] * 8)) for _, b, c in cases
    ]
    best = [best_time(fn, b, c, repeat=1) for fn, b, c in calls]
    for _ in range(repeat - 1):
        best = [
            min(t, best_time(fn, b, c, repeat=1, warmup=0)) for t, (fn, b, c) in zip(best, calls, strict=True)
        ]
    for k, (name, _, _) in enumerate(cases):
        rows.append({"task": f"deform: {name}", "x1_ms": 1e3 * best[k], "x8_ms": 1e3 * best[k + len(cases)]})
    for r in rows:
        r["x1_vs_mvc"] = r["x1_ms"] / rows[0]["x1_ms"]
    precision = "float32" if args.float32 else "float64"
    print(f"{len(points)} points, {len(mb.blend_point_ids)} in the blend zone, {precision}")
    print_table(rows)

    # animate: one vmap vs a loop of deform calls
    keys = {0.0: v, 1.0: v * [1.1, 0.9, 1.0], 2.0: v + 0.05 * rng.normal(size=v.shape)}
    keys = {t: c.astype(dtype) for t, c in keys.items()}
    times = np.linspace(0.0, 2.0, frames)
    rows = []
    for name, b in (("mvc", mvc), ("green", green)):
        anim = jax.jit(lambda b, k: cj.animate(b, k, times, interpolation="catmull-rom"))
        t_anim = best_time(anim, b, keys, repeat=repeat)
        key_times = np.array(sorted(keys))
        cages = np.asarray(interpolate_keyframes(key_times, np.stack([keys[t] for t in key_times]), times,
                                                 "catmull-rom"))  # fmt: skip
        one = deform_fn(b)

        def loop(b=b, one=one, cages=cages):
            return [one(b, c) for c in cages]

        t_loop = best_time(loop, repeat=repeat)  # the same frames, one deform call each
        rows.append({"method": name, "frames": frames, "animate_ms": 1e3 * t_anim})
        rows[-1].update({"loop_of_deform_ms": 1e3 * t_loop, "ratio": t_anim / t_loop})
    print_table(rows)

    # skeleton posing vs one deform
    c0 = 0.5 * (v.min(axis=0) + v.max(axis=0))
    joints = np.array(
        [[c0[0], c0[1], 0.6], [c0[0], c0[1], 0.0], [c0[0], c0[1], -0.4], [c0[0], c0[1] + 0.3, -0.6]]
    )
    bones = [(0, 1), (1, 2), (2, 3)]
    angles = jnp.asarray([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0], [-0.4, 0.6, 0.0]], dtype=dtype)
    rows = []
    # --smoke: the linear fit only (the Levenberg-Marquardt fit through Green posing compiles for minutes)
    for name, b in (("mvc", mvc),) + ((("green", green),) if not args.smoke else ()):
        rig = skeleton.bind_skeleton(b, joints, bones)
        pose = jax.jit(lambda r, a: r.pose(rotations=skeleton.rotation_matrix(a)))
        t_pose = best_time(pose, rig, angles, repeat=repeat)
        t_deform = best_time(deform_fn(b), b, deformed, repeat=repeat)
        rows.append(
            {"method": name, "pose_ms": 1e3 * t_pose, "deform_ms": 1e3 * t_deform, "ratio": t_pose / t_deform}
        )
    print_table(rows)


if __name__ == "__main__":
    main()
