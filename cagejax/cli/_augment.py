"""The `augment` subcommand: write a folder of randomly deformed versions of a model."""

from __future__ import annotations

import sys
import time
from pathlib import Path


def _cmd_augment(args) -> int:
    import jax

    from .. import OptionError, bind, load_cage, load_mesh
    from .._io import check_output_path
    from ..augment import KINDS, write_augmented
    from ._core import parse_method_options

    if args.n < 1:
        raise OptionError(f"-n must be a positive integer, got {args.n}")
    if args.batch_size < 1:
        raise OptionError(f"--batch-size must be a positive integer, got {args.batch_size}")
    if not args.magnitude >= 0 or args.magnitude == float("inf"):
        raise OptionError(f"--magnitude must be a non-negative number, got {args.magnitude}")
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip()) if args.kinds else KINDS
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown or not kinds:
        raise OptionError(f"--kinds: unknown kind(s) {unknown}; choose from {', '.join(KINDS)}")
    check_output_path(args.output, folder=True)
    options = parse_method_options(args.method, args.option)
    mesh = load_mesh(args.model)
    cage = load_cage(args.cage, fix_orientation=args.fix_orientation)
    start = time.perf_counter()
    binding = bind(mesh.vertices, cage, method=args.method, progress=False if args.no_progress else None,
                   **options)
    print(f"bound {mesh.vertices.shape[0]} points with {args.method} in {time.perf_counter() - start:.2f} s",
          file=sys.stderr)
    suffix = Path(args.model).suffix.lower()
    suffix = suffix if suffix in (".obj", ".off", ".ply", ".stl") else ".obj"
    start = time.perf_counter()
    paths = write_augmented(
        jax.random.PRNGKey(args.seed), binding, mesh.faces, args.n, args.output, batch_size=args.batch_size,
        prefix=Path(args.model).stem, suffix=suffix, save_cages=args.save_cages, progress=not args.no_progress,
        magnitude=args.magnitude, kinds=kinds,
    )
    elapsed = time.perf_counter() - start
    print(f"wrote {len(paths)} meshes to {args.output} in {elapsed:.2f} s", file=sys.stderr)
    return 0


def register(sub) -> None:
    p = sub.add_parser("augment", help="write randomly deformed versions of a model (data augmentation)")
    p.add_argument("model", help="model mesh (OBJ, OFF, PLY, STL, ...)")
    p.add_argument("cage", help="rest cage")
    p.add_argument("-n", type=int, required=True, help="number of meshes to write")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--method", "-m", default="mvc", help="coordinate type (see `cagejax methods`)")
    p.add_argument("--option", "-O", action="append", metavar="KEY=VALUE", help="method option (repeatable)")
    p.add_argument("--magnitude", type=float, default=0.1, help="deformation strength relative to the cage size")
    p.add_argument("--kinds", default=None, help="comma-separated subset of affine,noise,bend,twist (default all)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same meshes)")
    p.add_argument("--batch-size", type=int, default=16, help="meshes posed per compiled call")
    p.add_argument("--save-cages", action="store_true", help="also write each deformed cage")
    p.add_argument("--fix-orientation", action="store_true", help="re-orient the cage's faces outward")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_augment)
