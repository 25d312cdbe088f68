"""Coordinate types as values: one default and one check per option, the same results as by name."""

import numpy as np
import pytest

import cagejax as cj
from cagejax import coordinates as co


def test_every_registered_method_has_a_value_class():
    classes = {name: cls for name, cls in vars(co).items()
               if isinstance(cls, type) and issubclass(cls, co.CoordinateType) and cls is not co.CoordinateType}
    by_method = {cls.method_name: name for name, cls in classes.items()}
    assert len(by_method) == len(classes) and set(by_method) == set(cj.methods())
    for name, class_name in by_method.items():
        assert class_name.lower() == name and classes[class_name].__name__ == class_name
        value = classes[class_name]()
        registered = cj.methods()[name]
        assert value.options == {k: o.default for k, o in registered.options.items()}  # one default
        assert value.properties == registered.properties


def test_options_are_checked_when_the_value_is_made():
    with pytest.raises(cj.OptionError, match="exterior"):
        co.Green(exterior="no")
    with pytest.raises(cj.OptionError, match="n_directions"):
        co.PMVC(n_directions="abc")
    assert co.Green(exterior=True).exterior is True


def test_bind_by_value_equals_bind_by_name(cube):
    x = np.random.default_rng(0).uniform(-0.8, 0.8, (50, 3))
    by_name = cj.bind(x, cube, method="green", exterior=True)
    by_value = cj.bind(x, cube, method=co.Green(exterior=True))
    assert by_value.method == "green" and by_value.options == by_name.options
    np.testing.assert_array_equal(by_value.weights, by_name.weights)
    for k in by_name.extra:
        np.testing.assert_array_equal(by_value.extra[k], by_name.extra[k])
    np.testing.assert_array_equal(co.MVC().bind(x, cube).weights, cj.bind(x, cube).weights)
    np.testing.assert_allclose(co.MVC().compute(x, cube)["weights"], cj.bind(x, cube).weights, rtol=0, atol=1e-13)
    # keyword options given to bind override the value's fields
    assert dict(cj.bind(x, cube, method=co.Green(), exterior=True).options)["exterior"] is True
