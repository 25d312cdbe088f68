"""The `cage` subcommand: generate an enclosing cage for a model and report its quality."""

from __future__ import annotations

import json
import sys
import time


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "cage",
        help="generate an enclosing cage for a model",
        description="Generate a closed, outward-oriented cage that strictly encloses MODEL "
        "(voxel-based or offset-surface simplification), save it and print its quality metrics.",
    )
    p.add_argument("model", metavar="MODEL", help="model mesh (OBJ, OFF, PLY, STL, ...)")
    p.add_argument("-o", "--output", required=True, metavar="CAGE.obj", help="where to write the cage")
    p.add_argument("--vertices", "-n", type=int, default=200, metavar="N", help="vertex budget (default 200)")
    p.add_argument("--method", choices=("voxel", "offset"), default="voxel", help="starting surface")
    p.add_argument("--resolution", type=int, default=None, help="grid cells along the longest side")
    p.add_argument("--scale", type=int, default=1, help="closing radius in cells (voxel method)")
    p.add_argument("--offset", type=float, default=None, help="offset distance (offset method)")
    p.add_argument("--tighten", type=int, default=3, help="shrink-wrap iterations (0: none)")
    p.add_argument("--quads", action="store_true", help="merge coplanar triangle pairs into quads")
    p.add_argument("--json", metavar="REPORT.json", default=None, help="also write the metrics as JSON")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _format(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(f"{x:.3g}" for x in value) + "]"
    return str(value)


def run(args) -> int:
    from .. import OptionError, load_mesh, save_cage
    from .._io import check_output_path, write_text_atomic
    from ..cages import generate, quality

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    if args.vertices < 4:
        raise OptionError(f"--vertices must be at least 4, got {args.vertices}")
    if args.resolution is not None and args.resolution < 2:
        raise OptionError(f"--resolution must be at least 2 cells, got {args.resolution}")
    if args.scale < 0 or args.tighten < 0:
        raise OptionError(f"--scale and --tighten must be >= 0, got {args.scale} and {args.tighten}")
    if args.offset is not None and not args.offset > 0:
        raise OptionError(f"--offset must be a positive distance, got {args.offset}")
    check_output_path(args.output)
    if args.json:
        check_output_path(args.json)
    mesh = load_mesh(args.model)
    say(f"model {args.model}: {len(mesh.vertices)} vertices, {len(mesh.faces)} triangles")
    start = time.perf_counter()
    cage = generate(
        mesh.vertices,
        mesh.faces,
        args.vertices,
        args.method,
        resolution=args.resolution,
        scale=args.scale,
        offset=args.offset,
        tighten=args.tighten,
        quads=args.quads,
        progress=say,
    )
    elapsed = time.perf_counter() - start
    save_cage(args.output, cage)
    say(f"cage with {cage.n_vertices} vertices, {cage.n_faces} faces written to {args.output} "
        f"({elapsed:.1f} s)")
    report = quality(cage, mesh.vertices, mesh.faces)
    report["seconds"] = elapsed
    width = max(len(k) for k in report)
    for key, value in report.items():
        print(f"{key.ljust(width)}  {_format(value)}")
    if args.json:
        write_text_atomic(args.json, json.dumps(report, indent=2))
    return 0 if report["enclosed"] and report["self_intersections"] == 0 else 1
