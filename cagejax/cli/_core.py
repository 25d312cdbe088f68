"""Core subcommands: `methods`, `bind`, `deform`, `demo`."""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def parse_method_options(method: str, pairs: list[str] | None) -> dict:
    """`-O KEY=VALUE` options of `method`, each parsed by its declared type (`OptionError`
    naming the option, the value and what is allowed). Also checks that `method` exists."""
    from .. import OptionError, get_method

    m = get_method(method)
    texts = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise OptionError(f"--option expects KEY=VALUE, got {pair!r}")
        key, value = pair.split("=", 1)
        texts[key.strip().replace("-", "_")] = value
    return m.parse_options(texts)


def _parse_options(pairs: list[str] | None, method: str = "mvc") -> dict:
    return parse_method_options(method, pairs)


def _add_bind_arguments(p, *, default_method: str | None = "mvc"):
    help_text = "coordinate type (see `cagejax methods`; default mvc" + (
        ", or the binding's with --binding)" if default_method is None else ")"
    )
    p.add_argument("--method", "-m", default=default_method, help=help_text)
    p.add_argument(
        "--option", "-O", action="append", metavar="KEY=VALUE",
        help="method option, parsed by its declared type (repeatable; see `cagejax methods`)",
    )  # fmt: skip
    p.add_argument("--fix-orientation", action="store_true", help="re-orient the cage's faces outward")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _load_rest(args):
    from .. import load_cage, load_mesh

    mesh = load_mesh(args.model)
    cage = load_cage(args.cage, fix_orientation=args.fix_orientation)
    return mesh, cage


def _bind(args, mesh, cage, options):
    from .. import bind
    from .._interrupt import checkpoint

    start = time.perf_counter()
    binding = bind(
        mesh.vertices, cage, method=args.method, progress=False if args.no_progress else None, **options
    )
    binding.weights.block_until_ready()
    checkpoint()  # an interrupt that library code swallowed during the bind
    elapsed = time.perf_counter() - start
    print(
        f"bound {mesh.vertices.shape[0]} points to a {cage.n_vertices}-vertex cage with "
        f"{args.method} in {elapsed:.2f} s",
        file=sys.stderr,
    )
    return binding


def _cmd_methods(args) -> int:
    from .. import methods

    rows = [m.describe() for m in methods().values()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    columns = ["name", "faces", "lagrange", "linear_precision", "positive", "pointwise", "closed_form",
               "exterior", "smoothness", "normal_control", "needs_embedding"]  # fmt: skip
    short = {"linear_precision": "lin.prec.", "closed_form": "closed", "normal_control": "normals",
             "needs_embedding": "embedding"}  # fmt: skip

    def cell(v):
        return "yes" if v is True else "no" if v is False else str(v)

    header = [short.get(c, c) for c in columns]
    table = [[cell(r[c]) for c in columns] for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    for t in table:
        print("  ".join(v.ljust(w) for v, w in zip(t, widths, strict=True)))
    print()
    for r in rows:
        print(f"{r['name']:>12}: {r['summary']} [{r['reference']}]")
        options = ", ".join(f"{k}={v['default']}" for k, v in r["options"].items())
        print(f"{'':>12}  options (-O KEY=VALUE): {options or 'none'}")
    print("\nallowed option values: cagejax methods --json")
    return 0


def _cmd_bind(args) -> int:
    from .._io import check_output_path

    check_output_path(args.output)
    options = parse_method_options(args.method, args.option)
    mesh, cage = _load_rest(args)
    binding = _bind(args, mesh, cage, options)
    binding.save(args.output)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def _load_deformed(path, rest):
    from .. import CageError
    from .._io import read_polygons as _read_polygons
    from .._io import split_faces

    vertices, faces = _read_polygons(path)
    if vertices.shape != tuple(rest.vertices.shape):
        raise CageError(
            f"{path}: deformed cage has {vertices.shape[0]} vertices, the rest cage has {rest.n_vertices}"
        )
    tris, quads = split_faces(faces, path, keep_quads=True)
    same = (
        tris.shape == tuple(rest.triangles.shape)
        and quads.shape == tuple(rest.quads.shape)
        and np.array_equal(tris, np.asarray(rest.triangles))
        and np.array_equal(quads, np.asarray(rest.quads))
    )
    if not same:
        print(f"warning: {path} has different faces than the rest cage; using its vertices only", file=sys.stderr)
    return vertices


def _check_against_binding(args, binding) -> None:
    """`--method` and `-O` given with `--binding` must agree with how the binding was made."""
    from .. import BindingError

    if args.method is not None and args.method != binding.method:
        raise BindingError(
            f"--method {args.method} contradicts the binding {args.binding}, made with {binding.method} "
            "(leave out --method, or bind again)"
        )
    from .._binding import json_safe

    stored = {k: json_safe(v) for k, v in binding.options_dict.items()}
    for key, value in parse_method_options(binding.method, args.option).items():
        if stored.get(key) != json_safe(value):
            raise BindingError(
                f"-O {key}={value} contradicts the binding {args.binding}, made with "
                f"{key}={stored.get(key)!r} (leave out -O, or bind again)"
            )


def _cmd_deform(args) -> int:
    from .. import BindingError, SolverError, load_binding, save_mesh
    from .._io import check_output_path

    check_output_path(args.output)
    if args.binding is None:
        args.method = args.method or "mvc"
        options = parse_method_options(args.method, args.option)
    mesh, cage = _load_rest(args)
    deformed = _load_deformed(args.deformed_cage, cage)
    if args.binding:
        binding = load_binding(args.binding, cage=cage)
        _check_against_binding(args, binding)
        if binding.n_points != mesh.vertices.shape[0]:
            raise BindingError(
                f"binding {args.binding} has {binding.n_points} points, "
                f"the model has {mesh.vertices.shape[0]}"
            )
        if not args.allow_other_points:
            binding.check_points(mesh.vertices)
    else:
        binding = _bind(args, mesh, cage, options)
    out = np.asarray(binding.deform(deformed))
    if not np.all(np.isfinite(out)):
        bad = np.flatnonzero(~np.all(np.isfinite(out), axis=1))
        raise SolverError(f"deformation produced non-finite vertices (e.g. {bad[:10].tolist()})")
    save_mesh(args.output, out, mesh.faces)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def demo_deformed_cage(rest_vertices: np.ndarray) -> np.ndarray:
    """A smooth, large deformation of the bundled Spot cage: the head is raised and turned,
    the body bends and the back end is twisted."""
    v = np.asarray(rest_vertices, dtype=np.float64) * np.array([1.0, 1.0, -1.0])  # Spot faces -z
    lo, hi = v.min(axis=0), v.max(axis=0)
    center = 0.5 * (lo + hi)
    # s in [0, 1] from tail to nose
    s = (v[:, 2] - lo[2]) / (hi[2] - lo[2])
    out = v.copy()
    # bend about the x axis, growing towards the head
    angle = 0.9 * np.clip((s - 0.45) / 0.55, 0.0, 1.0) ** 2
    y, z = v[:, 1] - center[1], v[:, 2] - (lo[2] + 0.45 * (hi[2] - lo[2]))
    out[:, 1] = center[1] + np.cos(angle) * y + np.sin(angle) * z
    out[:, 2] = lo[2] + 0.45 * (hi[2] - lo[2]) - np.sin(angle) * y + np.cos(angle) * z
    # turn the head about the vertical axis
    head = np.clip((s - 0.7) / 0.3, 0.0, 1.0)
    yaw = 0.8 * head
    x, z = out[:, 0] - center[0], out[:, 2] - (lo[2] + 0.7 * (hi[2] - lo[2]))
    out[:, 0] = center[0] + np.cos(yaw) * x + np.sin(yaw) * z
    out[:, 2] = lo[2] + 0.7 * (hi[2] - lo[2]) - np.sin(yaw) * x + np.cos(yaw) * z
    # twist the back end about the body axis
    twist = 0.5 * np.clip((0.3 - s) / 0.3, 0.0, 1.0)
    x, y = out[:, 0] - center[0], out[:, 1] - center[1]
    out[:, 0] = center[0] + np.cos(twist) * x - np.sin(twist) * y
    out[:, 1] = center[1] + np.sin(twist) * x + np.cos(twist) * y
    return out * np.array([1.0, 1.0, -1.0])


def _cmd_demo(args) -> int:
    from .. import SolverError, bind, save_cage, save_mesh, shapes
    from .._io import atomic_output, check_output_path

    out_dir = check_output_path(args.output, folder=True)
    options = parse_method_options(args.method, args.option)  # before anything is computed or written
    mesh, cage = shapes.spot()
    deformed = demo_deformed_cage(np.asarray(cage.vertices))
    start = time.perf_counter()
    binding = bind(mesh.vertices, cage, method=args.method, **options)
    bind_s = time.perf_counter() - start
    posed = np.asarray(binding.deform(deformed))
    if not np.all(np.isfinite(posed)):
        raise SolverError("deformation produced non-finite vertices")
    rest_err = float(np.abs(np.asarray(binding.deform(cage.vertices)) - mesh.vertices).max())
    from ..viz import render_deformation

    out_dir.mkdir(parents=True, exist_ok=True)  # only now that everything is computed
    save_mesh(out_dir / "spot_deformed.obj", posed, mesh.faces)
    save_cage(out_dir / "spot_cage_deformed.obj", cage.with_vertices(deformed))
    binding.save(out_dir / f"spot_{args.method}.npz")
    png = out_dir / "spot_deformation.png"
    with atomic_output(png) as tmp:
        render_deformation(
            mesh.vertices, mesh.faces, cage, posed, cage.with_vertices(deformed), tmp,
            title=f"Spot deformed with {args.method} coordinates",
        )  # fmt: skip
    print(
        f"bound {len(mesh.vertices)} vertices to the {cage.n_vertices}-vertex cage with {args.method} "
        f"in {bind_s:.2f} s (rest pose reproduced to {rest_err:.1e})\n"
        f"wrote {out_dir / 'spot_deformed.obj'}, {out_dir / 'spot_cage_deformed.obj'}, "
        f"{out_dir / f'spot_{args.method}.npz'} and {png}"
    )
    return 0


def register(sub) -> None:
    p = sub.add_parser("methods", help="list the coordinate types and their properties")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_methods)

    p = sub.add_parser("bind", help="compute coordinates of a model w.r.t. a cage and save them")
    p.add_argument("model", help="model mesh (OBJ, OFF, PLY, STL, ...)")
    p.add_argument("cage", help="rest cage (OBJ or OFF keep quads)")
    p.add_argument("-o", "--output", required=True, help="binding file to write (.npz)")
    _add_bind_arguments(p)
    p.set_defaults(func=_cmd_bind)

    p = sub.add_parser("deform", help="deform a model with a deformed cage")
    p.add_argument("model", help="model mesh")
    p.add_argument("cage", help="rest cage")
    p.add_argument("deformed_cage", help="deformed cage (same vertex count and order)")
    p.add_argument("-o", "--output", required=True, help="deformed model to write")
    p.add_argument("--binding", "-b", help="reuse a binding file from `cagejax bind` (checked against the "
                   "cage and the model's points; --method and -O must agree with it)")
    p.add_argument("--allow-other-points", action="store_true",
                   help="with --binding: pose even if the model's points differ from the bound ones")
    _add_bind_arguments(p, default_method=None)
    p.set_defaults(func=_cmd_deform)

    p = sub.add_parser("demo", help="deform the bundled Spot model and render a picture")
    p.add_argument("-o", "--output", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--method", "-m", default="mvc", help="coordinate type")
    p.add_argument("--option", "-O", action="append", metavar="KEY=VALUE", help="method option (repeatable)")
    p.set_defaults(func=_cmd_demo)
