"""The registry of coordinate types: what `bind`, the command line, tests and benchmarks use."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from types import MappingProxyType
from typing import Any


@dataclass(frozen=True)
class MethodProperties:
    """What a coordinate type guarantees (cf. Table 2 of Ströter et al. 2024).

    - `lagrange`: interpolates at cage vertices and is linear (bilinear) on faces, so the model
      surface touching the cage follows it.
    - `linear_precision`: reproduces the identity (`sum_i w_i c_i = x`) inside the cage.
    - `positive`: weights are non-negative everywhere inside the cage.
    - `pointwise`: each point is evaluated independently (closed form or a per-point solve), so
      binding can be chunked and differentiated per point; otherwise a global solve.
    - `closed_form`: no iterative solve and no discretization.
    - `faces`: face types accepted: `"triangles"`, `"tri-quad"` or `"polygons"`.
    - `exterior`: defined (and meaningful) for points outside the cage.
    - `smoothness`: continuity inside the cage (e.g. `"C-inf"`, `"C0"`).
    - `normal_control`: posing also uses face normals / rotations of the deformed cage.
    - `needs_embedding`: solved on a tet mesh of the cage interior.
    - `differentiable`: `jax.grad` flows through binding.
    """

    lagrange: bool
    linear_precision: bool
    positive: bool
    pointwise: bool
    closed_form: bool
    faces: str
    exterior: bool
    smoothness: str
    normal_control: bool = False
    needs_embedding: bool = False
    differentiable: bool = True


@dataclass(frozen=True)
class Method:
    """A registered coordinate type.

    - `compute(points, cage, **options) -> dict[str, Array]` must return `"weights"` `(n, c)`
      and may return more per-point arrays (face terms, matrices) under other names; each has
      the points on axis 0 when `properties.pointwise` (binding then evaluates it in chunks).
    - `pose(binding, deformed_vertices) -> (n, 3)` maps one deformed cage to deformed points;
      the default is `weights @ deformed_vertices` (Eq. 2 of the report).
    - `options`: the keyword options `compute` accepts, with their defaults.
    - `validate(points, cage, **options)`: optional host-side check run by `bind` on concrete
      inputs before the (jitted) `compute`; raises `ValueError` for input the method rejects
      (e.g. non-planar faces), which a traced `compute` cannot inspect.
    - `progress`: `compute` of a global method takes a `progress` keyword (`bool | None`) and
      shows its own progress bar; `bind(progress=...)` passes it on.
    """

    name: str
    summary: str
    reference: str
    properties: MethodProperties
    compute: Callable[..., Mapping[str, Any]]
    pose: Callable[..., Any] | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    validate: Callable[..., None] | None = None
    progress: bool = False

    def describe(self) -> dict[str, Any]:
        """Name, summary, reference, options and properties as plain data."""
        return {
            "name": self.name,
            "summary": self.summary,
            "reference": self.reference,
            "options": dict(self.options),
            **asdict(self.properties),
        }


_METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add a coordinate type to the registry (by its unique `name`)."""
    if method.name in _METHODS and _METHODS[method.name] is not method:
        raise ValueError(f"a coordinate method named {method.name!r} is already registered")
    _METHODS[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The registered method called `name`; `KeyError` listing the known names otherwise."""
    try:
        return _METHODS[name]
    except KeyError:
        known = ", ".join(sorted(_METHODS))
        raise KeyError(f"unknown coordinate method {name!r}; available: {known}") from None


def methods() -> Mapping[str, Method]:
    """All registered coordinate types by name (read-only mapping of `Method`)."""
    return MappingProxyType(dict(sorted(_METHODS.items())))
