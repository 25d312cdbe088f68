"""The `view` subcommand: the interactive cage editor in the browser."""

from __future__ import annotations

import sys
import time

from ._core import _add_bind_arguments, _bind, _check_against_binding, _load_rest, parse_method_options


def _cmd_view(args) -> int:
    from .. import BindingError, OptionError, load_binding
    from .._view import view

    if args.port is not None and not 0 < args.port < 65536:
        raise OptionError(f"--port must be in 1..65535, got {args.port}")
    if args.binding is None:  # every input is checked before the server starts
        options = parse_method_options(args.method or "mvc", args.option)
        args.method = args.method or "mvc"
    mesh, cage = _load_rest(args)
    if args.binding:
        binding = load_binding(args.binding, cage=cage)
        _check_against_binding(args, binding)
        if binding.n_points != mesh.vertices.shape[0]:
            n = mesh.vertices.shape[0]
            raise BindingError(f"binding {args.binding} has {binding.n_points} points, the model has {n}")
    else:
        binding = _bind(args, mesh, cage, options)
    viewer = view(mesh, cage, binding=binding, port=args.port, open_browser=not args.no_browser,
                  output_dir=args.output_dir, up=args.up)  # fmt: skip
    print(f"cagejax view: serving {viewer.url} (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("cagejax view: stopped", file=sys.stderr)
    finally:
        viewer.close()
    return 0


def register(sub) -> None:
    p = sub.add_parser("view", help="edit a cage interactively in the browser and see the model deform")
    p.add_argument("model", help="model mesh (OBJ, OFF, PLY, STL, ...)")
    p.add_argument("cage", help="rest cage (OBJ or OFF keep quads)")
    p.add_argument("--binding", "-b", help="reuse a binding file from `cagejax bind`")
    p.add_argument("--port", "-p", type=int, default=None, help="port on 127.0.0.1 (default: a free one)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    p.add_argument(
        "--up", default="+y", choices=["+x", "-x", "+y", "-y", "+z", "-z"], help="up axis of the model"
    )
    p.add_argument("--output-dir", default=".", help="folder for the panel's saved files (default: .)")
    _add_bind_arguments(p, default_method=None)
    p.set_defaults(func=_cmd_view)
