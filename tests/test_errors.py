"""One failure type: every exception class cagejax defines derives from `cagejax.CagejaxError`."""

import importlib
import inspect
import pkgutil

import cagejax as cj


def _modules():
    yield cj
    for info in pkgutil.walk_packages(cj.__path__, "cagejax."):
        if info.name.startswith("cagejax._view") or info.name == "cagejax.__main__":
            continue  # the editor imports viser lazily; __main__ runs the CLI
        yield importlib.import_module(info.name)


def test_every_library_exception_is_a_cagejax_error():
    found = {}
    for module in _modules():
        for name, obj in vars(module).items():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__.startswith("cagejax"):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    assert len(found) >= 10
    offenders = sorted(name for name, cls in found.items() if not issubclass(cls, cj.CagejaxError))
    assert not offenders, offenders
    assert issubclass(cj.CagejaxError, ValueError)


def test_errors_are_exported():
    for name in ("CagejaxError", "OptionError", "SolverError", "CageError", "BindingError", "MeshFormatError",
                 "OutputPathError", "EmbeddingError", "OutsideCageError", "NonPlanarFaceError", "LBCError",
                 "TetMeshFormatError", "MultiCageError", "SkeletonError", "AnimationError"):  # fmt: skip
        assert issubclass(getattr(cj, name), cj.CagejaxError), name
