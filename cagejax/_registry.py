"""The registry of coordinate types: what `bind`, the command line, tests and benchmarks use."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from numbers import Integral, Real
from types import MappingProxyType
from typing import Any

import numpy as np

from ._errors import OptionError

_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")
_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}


def _is_tracer(value) -> bool:
    import jax

    return isinstance(value, jax.core.Tracer)


@dataclass(frozen=True)
class Option:
    """One option of a coordinate type: its one default, its declared type and allowed values.

    - `default`: the value used when the option is not given.
    - `type`: `bool`, `int`, `float`, `str`, or a class (or tuple of classes) for structured
      values (e.g. `NewtonConfig`); `object` accepts anything `check` accepts.
    - `check`: optional predicate on the converted value (a range, a shape).
    - `allowed`: what `check` allows, in words (used in messages and `cagejax methods`).
    - `choices`: the allowed strings of a `str` option.
    - `nullable`: whether `None` is allowed (by default: when the default is `None`).

    `convert` checks a Python value (as given to `bind`), `parse` a command-line string; both
    return the value to use or raise `OptionError` naming the option, the value and what is
    allowed.
    """

    default: Any
    type: Any
    check: Callable[[Any], bool] | None = None
    allowed: str = ""
    choices: tuple[str, ...] = ()
    nullable: bool | None = None

    @property
    def accepts_none(self) -> bool:
        return self.default is None if self.nullable is None else self.nullable

    def describe(self) -> str:
        """What the option accepts, in words (e.g. `"an integer >= 6"`)."""
        if self.choices:
            text = "one of " + ", ".join(repr(c) for c in self.choices)
        else:
            types = self.type if isinstance(self.type, tuple) else (self.type,)
            text = _TYPE_WORDS.get(self.type) or (
                "a value" if self.type is object else "a " + " or ".join(t.__name__ for t in types)
            )
            if self.allowed:
                text = f"{text} {self.allowed}"
        return f"{text}, or none" if self.accepts_none else text

    def _fail(self, name: str, value, method: str | None, why: str = ""):
        where = f"option {name!r}" + (f" of method {method!r}" if method else "")
        value_text = repr(value) if not hasattr(value, "shape") else f"an array of shape {tuple(value.shape)}"
        raise OptionError(f"{where}: got {value_text}{why}; expected {self.describe()}")

    def convert(self, name: str, value, method: str | None = None):
        """The checked value of a Python `value` for this option (tracers pass unchecked)."""
        if value is None:
            if self.accepts_none:
                return None
            self._fail(name, value, method)
        if _is_tracer(value):
            return value
        t = self.type
        if t in (bool, int, float) and getattr(value, "shape", None) == ():
            value = np.asarray(value)[()]  # a 0-d NumPy or JAX array: its scalar
        if t is bool:
            if not isinstance(value, bool | np.bool_):
                self._fail(name, value, method)
            value = bool(value)
        elif t is int:
            if isinstance(value, bool | np.bool_) or not isinstance(value, Integral):
                self._fail(name, value, method)
            value = int(value)
        elif t is float:
            if isinstance(value, bool | np.bool_) or not isinstance(value, Real):
                self._fail(name, value, method)
            value = float(value)
            if not math.isfinite(value):
                self._fail(name, value, method)
        elif t is str:
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                self._fail(name, value, method)
        elif t is not object and not isinstance(value, t):
            self._fail(name, value, method)
        if self.check is not None:
            try:
                ok = bool(self.check(value))
            except (TypeError, ValueError, IndexError, AttributeError):
                ok = False
            if not ok:
                self._fail(name, value, method)
        return value

    def parse(self, name: str, text: str, method: str | None = None):
        """The checked value of a command-line string (`-O name=text`)."""
        lowered = text.strip().lower()
        if lowered in ("none", "null") and self.accepts_none:
            return None
        t = self.type
        if t is bool:
            if lowered not in _TRUE + _FALSE:
                self._fail(name, text, method, " (write true/false, yes/no, on/off or 1/0)")
            return lowered in _TRUE
        if t in (int, float):
            try:
                value = t(text.strip())
            except ValueError:
                self._fail(name, text, method)
            return self.convert(name, value, method)
        if t is str:
            return self.convert(name, text.strip(), method)
        self._fail(name, text, method, f" (set its fields instead: {name}.FIELD=VALUE)"
                   if _config_fields(t) else " (this option cannot be set from the command line)")

    def parse_fields(self, name: str, texts: Mapping[str, str], method: str | None = None):
        """A structured option built from command-line field values (`name.field=text`), each
        parsed by the type of that field's default."""
        defaults = _config_fields(self.type)
        where = f"option {name!r}" + (f" of method {method!r}" if method else "")
        if not defaults:
            raise OptionError(f"{where} has no fields to set")
        unknown = sorted(set(texts) - set(defaults))
        if unknown:
            raise OptionError(f"{where}: unknown field(s) {unknown}; allowed: {', '.join(defaults)}")
        values = {}
        for field_name, text in texts.items():
            default = defaults[field_name]
            field_option = Option(default, float if default is None else option_from_default(default).type)
            values[field_name] = field_option.parse(f"{name}.{field_name}", text, method)
        try:
            return self.convert(name, self.type(**values), method)
        except (TypeError, ValueError) as e:
            if isinstance(e, OptionError):
                raise
            raise OptionError(f"{where}: {e}") from None


def _config_fields(cls) -> dict[str, Any]:
    """`field name -> default` of a config class (a dataclass or `eqx.Module`) whose fields are
    all plain scalars with defaults; empty for anything else."""
    import dataclasses

    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        return {}
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is dataclasses.MISSING or not (f.default is None or type(f.default) in (bool, int, float, str)):
            return {}
        out[f.name] = f.default
    return out


def option_from_default(default) -> Option:
    """An `Option` whose type is inferred from a plain default (for registrations that give one)."""
    if isinstance(default, Option):
        return default
    for t in (bool, int, float, str):
        if type(default) is t:
            return Option(default, t)
    return Option(default, object)


def _positive(v) -> bool:
    return v > 0


#: Options shared by the pointwise coordinate types (one default, one check, in one place).
EPS = Option(None, float, _positive, "> 0 (relative snapping tolerance; none: the dtype's default)")
BATCH_SIZE = Option(None, int, _positive, ">= 1 (points per vmapped batch; none: automatic)")


def pointwise_options(**options: Option) -> dict[str, Option]:
    """The options of a pointwise coordinate type: its own, then the shared `eps` and `batch_size`."""
    return {**options, "eps": EPS, "batch_size": BATCH_SIZE}


def positive_int(default: int, low: int = 1) -> Option:
    """An integer option `>= low`."""
    return Option(default, int, lambda v: v >= low, f">= {low}")


def real(default: float | None, low: float | None = None, high: float | None = None, *,
         open_low: bool = False, open_high: bool = False) -> Option:  # fmt: skip
    """A finite float option in `[low, high]` (open ends where asked)."""

    def check(v) -> bool:
        ok_low = low is None or (v > low if open_low else v >= low)
        ok_high = high is None or (v < high if open_high else v <= high)
        return ok_low and ok_high

    parts = []
    if low is not None:
        parts.append(f"{'>' if open_low else '>='} {low:g}")
    if high is not None:
        parts.append(f"{'<' if open_high else '<='} {high:g}")
    return Option(default, float, check, " and ".join(parts))


def choice(default: str, choices) -> Option:
    """A string option with a fixed set of values."""
    return Option(default, str, choices=tuple(choices))


@dataclass(frozen=True, kw_only=True)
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

    lagrange: bool = False
    linear_precision: bool = False
    positive: bool = False
    pointwise: bool = False
    closed_form: bool = False
    faces: str
    exterior: bool = False
    smoothness: str
    normal_control: bool = False
    needs_embedding: bool = False
    differentiable: bool = True

    @classmethod
    def of(cls, flags: str, faces: str, smoothness: str, **fields) -> MethodProperties:
        """Properties from a short spec: the names of the flags that hold (space-separated; the
        others are false, except `differentiable`), the face types and the smoothness."""
        names = flags.split()
        known = {f for f, t in cls.__annotations__.items() if t == "bool"}
        unknown = sorted(set(names) - known)
        if unknown:
            raise OptionError(f"unknown property flag(s) {unknown}; known: {', '.join(sorted(known))}")
        return cls(faces=faces, smoothness=smoothness, **dict.fromkeys(names, True), **fields)


@dataclass(frozen=True)
class Method:
    """A registered coordinate type.

    - `compute(points, cage, **options) -> dict[str, Array]` must return `"weights"` `(n, c)`
      and may return more per-point arrays (face terms, matrices) under other names; each has
      the points on axis 0 when `properties.pointwise` (binding then evaluates it in chunks).
    - `pose(binding, deformed_vertices) -> (n, 3)` maps one deformed cage to deformed points;
      the default is `weights @ deformed_vertices` (Eq. 2 of the report).
    - `options`: the keyword options `compute` accepts: name -> `Option` (default, type and
      allowed values; a plain default is wrapped with its inferred type). `check_options`
      validates a set of options once, `defaults` lists the defaults.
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
    options: Mapping[str, Option] = field(default_factory=dict)
    validate: Callable[..., None] | None = None
    progress: bool = False

    def __post_init__(self):
        wrapped = {k: option_from_default(v) for k, v in self.options.items()}
        object.__setattr__(self, "options", MappingProxyType(wrapped))

    @classmethod
    def of(cls, function: Callable[..., Any], name: str, summary: str, reference: str,
           properties: MethodProperties, *, outputs: tuple[str, ...] = ("weights",),
           faces: Callable[[Any], tuple] | None = None, **fields) -> Method:  # fmt: skip
        """A method whose `compute` is the array function ``function(points, vertices, *faces,
        **options)``, its outputs stored under the names ``outputs``.

        ``faces(cage)`` gives the face arguments; by default those of `properties.faces`:
        `(cage.all_triangles,)` for `"triangles"`, `(cage.triangles, cage.quads)` for `"tri-quad"`.
        """
        faces = faces or _CAGE_FACES[properties.faces]

        def compute(points, cage, **options):
            out = function(points, cage.vertices, *faces(cage), **options)
            return dict(zip(outputs, out if isinstance(out, tuple) else (out,), strict=True))

        compute.__doc__ = f"`{function.__name__}` on a `Cage`: {', '.join(outputs)}."
        return cls(name=name, summary=summary, reference=reference, properties=properties, compute=compute,
                   **fields)  # fmt: skip

    @property
    def defaults(self) -> dict[str, Any]:
        """Each option's default."""
        return {k: o.default for k, o in self.options.items()}

    def check_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        """All options with their defaults filled in, each value checked against its declared
        type and range; `OptionError` names an unknown option or a bad value."""
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            allowed = ", ".join(sorted(self.options)) or "none"
            raise OptionError(f"unknown option(s) {unknown} for method {self.name!r}; allowed: {allowed}")
        return {
            k: o.convert(k, options[k], self.name) if k in options else o.default for k, o in self.options.items()
        }

    def parse_options(self, pairs: Mapping[str, str]) -> dict[str, Any]:
        """Command-line `name -> text` options parsed by their declared types (not defaulted).

        A structured option (a config class such as `NewtonConfig`) is set field by field with
        dotted names: `config.max_steps=20` gives `config=NewtonConfig(max_steps=20)`."""
        plain = {k: v for k, v in pairs.items() if "." not in k}
        fields: dict[str, dict[str, str]] = {}
        for key, text in pairs.items():
            if "." in key:
                head, _, tail = key.partition(".")
                fields.setdefault(head, {})[tail] = text
        unknown = sorted(set(plain) - set(self.options))
        unknown += sorted(f"{h}.{f}" for h, fs in fields.items() if h not in self.options for f in fs)
        if unknown:
            allowed = ", ".join(sorted(self.options)) or "none"
            raise OptionError(f"unknown option(s) {unknown} for method {self.name!r}; allowed: {allowed}")
        out = {k: self.options[k].parse(k, text, self.name) for k, text in plain.items()}
        for head, texts in fields.items():
            if head in out:
                raise OptionError(f"option {head!r} of method {self.name!r} given both whole and by field")
            out[head] = self.options[head].parse_fields(head, texts, self.name)
        return out

    def describe(self) -> dict[str, Any]:
        """Name, summary, reference, options (default and what is allowed) and properties as plain data."""
        return {
            "name": self.name,
            "summary": self.summary,
            "reference": self.reference,
            "options": {
                k: {"default": _plain(o.default), "allowed": o.describe()} for k, o in self.options.items()
            },
            **asdict(self.properties),
        }


_CAGE_FACES = {
    "triangles": lambda cage: (cage.all_triangles,),
    "tri-quad": lambda cage: (cage.triangles, cage.quads),
}


def _plain(value):
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


_METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add a coordinate type to the registry (by its unique `name`)."""
    if method.name in _METHODS and _METHODS[method.name] is not method:
        raise OptionError(f"a coordinate method named {method.name!r} is already registered")
    _METHODS[method.name] = method
    return method


def _builtin_methods() -> None:
    """Register the built-in coordinate types (importing `cagejax.coordinates` registers them)."""
    import cagejax.coordinates  # noqa: F401


def get_method(name: str) -> Method:
    """The registered method called `name`; `OptionError` listing the known names otherwise."""
    _builtin_methods()
    try:
        return _METHODS[name]
    except (KeyError, TypeError):
        known = ", ".join(sorted(_METHODS))
        raise OptionError(f"unknown coordinate method {name!r}; available: {known}") from None


def methods() -> Mapping[str, Method]:
    """All registered coordinate types by name (read-only mapping of `Method`)."""
    _builtin_methods()
    return MappingProxyType(dict(sorted(_METHODS.items())))
