"""Coordinate types as values: `MVC()`, `Green(exterior=True)`, `Somigliana(nu=0.3)`, ...

Each class is an `eqx.Module` whose fields are the options of one registered coordinate type,
with the one default and the one check that its registration declares (`cagejax._registry.Option`):
a bad value fails when the value is made (`OptionError`), not later inside a solver. A value
computes coordinates (`compute(points, cage)`, the registered method's arrays) and binds
(`bind(points, cage)`, the same as `cagejax.bind(points, cage, method=value)`); the string
registry stays for the command line and `bind(points, cage, method="mvc", **options)`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import equinox as eqx
from jaxtyping import Array, ArrayLike, Float

from .._registry import Method, MethodProperties, get_method


class CoordinateType(eqx.Module):
    """Base of the coordinate-type values; subclasses set `method_name` and one field per option."""

    method_name: ClassVar[str] = ""

    def __check_init__(self):
        self.method.check_options(self.options)

    @classmethod
    def registered(cls) -> Method:
        """The registry entry behind this class (formula, posing, declared options)."""
        return get_method(cls.method_name)

    @property
    def method(self) -> Method:
        return self.registered()

    @property
    def properties(self) -> MethodProperties:
        """What the coordinate type guarantees (Table 2 of Ströter et al. 2024)."""
        return self.registered().properties

    @property
    def options(self) -> dict[str, Any]:
        """The option values of this value, by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def compute(self, points: Float[ArrayLike, "n 3"], cage) -> dict[str, Array]:
        """The coordinates of `points` w.r.t. `cage`: `"weights"` `(n, c)` and the method's other
        arrays (face terms, matrices), as `cagejax.bind` stores them."""
        m = self.method
        return dict(m.compute(points, cage, **m.check_options(self.options)))

    def bind(self, points: Float[ArrayLike, "n 3"], cage, **kwargs):
        """`cagejax.bind(points, cage, method=self, **kwargs)`."""
        from .._binding import bind

        return bind(points, cage, method=self, **kwargs)


def _value_class(method_name: str, class_name: str) -> type[CoordinateType]:
    method = get_method(method_name)
    annotations = {name: Any for name in method.options}
    namespace: dict[str, Any] = {
        "__annotations__": annotations,
        "__module__": __name__,
        "__qualname__": class_name,
        "method_name": method_name,
        "__doc__": (
            f"{method.summary} ({method.reference}), as a value: fields are its options "
            f"({', '.join(f'`{k}`' for k in method.options) or 'none'}); "
            f"see `cagejax.methods()[{method_name!r}]` for what each accepts."
        ),
    }
    for name, option in method.options.items():
        namespace[name] = eqx.field(default=option.default, static=True)
    return type(class_name, (CoordinateType,), namespace)
