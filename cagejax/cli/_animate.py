"""The `animate` subcommand: pose a model along keyframed cages and write a `.glb` or OBJ frames."""

from __future__ import annotations

import sys
import time


def _cmd_animate(args) -> int:
    import numpy as np

    from .._animate import AnimationError, animate, check_animation_output, save_animation
    from .._errors import OptionError
    from ._core import _bind, _load_deformed, _load_rest, parse_method_options

    if args.frames < 1:
        raise OptionError(f"--frames must be a positive integer, got {args.frames}")
    if args.fps <= 0:
        raise OptionError(f"--fps must be positive, got {args.fps}")
    if len(args.keys) < 1:
        raise OptionError("give at least one keyframe cage")
    if args.times is not None:
        try:
            key_times = [float(t) for t in args.times.split(",") if t.strip()]
        except ValueError:
            raise OptionError(f"--times expects comma-separated numbers, got {args.times!r}") from None
        if len(key_times) != len(args.keys):
            raise OptionError(f"--times gives {len(key_times)} times for {len(args.keys)} keyframe cages")
    else:
        key_times = list(range(len(args.keys)))
    output = check_animation_output(args.output)  # before any work
    mesh, cage = _load_rest(args)
    keys = {t: _load_deformed(path, cage) for t, path in zip(key_times, args.keys, strict=True)}
    if len(keys) != len(args.keys):
        raise OptionError("keyframe times must be distinct")
    binding = _bind(args, mesh, cage, parse_method_options(args.method, args.option))
    start = time.perf_counter()
    frames = np.asarray(animate(binding, keys, args.frames, interpolation=args.interpolation))
    elapsed = time.perf_counter() - start
    if not np.all(np.isfinite(frames)):
        raise AnimationError("the animation produced non-finite vertices")
    paths = save_animation(output, frames, mesh.faces, np.arange(len(frames)) / args.fps)
    print(
        f"posed {len(frames)} frames in {elapsed:.2f} s; wrote {output}"
        + (f" ({len(paths)} files)" if len(paths) > 1 else ""),
        file=sys.stderr,
    )
    return 0


def register(sub) -> None:
    from ._core import _add_bind_arguments

    p = sub.add_parser(
        "animate", help="animate a model along keyframe cages (.glb or a folder of OBJ frames)"
    )
    p.add_argument("model", help="model mesh (OBJ, OFF, PLY, STL, ...)")
    p.add_argument("cage", help="rest cage")
    p.add_argument("keys", nargs="+", metavar="KEY", help="keyframe cages (same vertex count and order)")
    p.add_argument("--frames", "-n", type=int, default=48, help="frames to write (default 48)")
    p.add_argument("--times", help="comma-separated keyframe times (default 0, 1, 2, ...)")
    p.add_argument(
        "--interpolation",
        choices=["linear", "catmull-rom"],
        default="catmull-rom",
        help="interpolation of the cage vertices between keyframes (default catmull-rom)",
    )
    p.add_argument("--fps", type=float, default=24.0, help="playback rate of the .glb (default 24)")
    p.add_argument("-o", "--output", required=True, help="output .glb file, or a folder for OBJ frames")
    _add_bind_arguments(p)
    p.set_defaults(func=_cmd_animate)
