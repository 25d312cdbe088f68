import os

# Tests check results, not speed, and most of their time is XLA compiling small programs: LLVM's
# lowest optimization level about halves that (the compiled code runs slower, which the small
# test inputs hardly notice). CAGEJAX_TEST_OPTIMIZE=1 keeps XLA's default, as the slow set runs in
# CI: at the lowest level, jaxlib 0.10.2 on an AMD EPYC computes a reverse-mode gradient of the QMVC
# kernel that is off by 2e-2 (the values agree to 1e-16; at the default level it matches finite
# differences to 1e-10), so second-order and gradient checks run compiled as users' code is.
if os.environ.get("CAGEJAX_TEST_OPTIMIZE", "0") != "1" and "xla_backend_optimization_level" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import cagejax as cj  # noqa: E402
from cagejax import shapes  # noqa: E402


@pytest.fixture(scope="session")
def cube():
    return shapes.cube()


@pytest.fixture(scope="session")
def l_prism():
    return shapes.l_prism()


@pytest.fixture(scope="session")
def spot():
    return shapes.spot()


def random_inside_box(rng, lo, hi, n, margin=0.05):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    span = hi - lo
    return lo + margin * span + (1 - 2 * margin) * span * rng.random((n, 3))


def random_inside_l(rng, n, margin=0.05):
    """Uniform points in the L-prism, at least `margin` from its boundary."""
    out = []
    while len(out) < n:
        p = rng.uniform([margin, margin, margin], [2 - margin, 2 - margin, 1 - margin], size=(4 * n, 3))
        keep = (p[:, 0] <= 1 - margin) | (p[:, 1] <= 1 - margin)
        out.extend(p[keep])
    return np.asarray(out[:n])


def inside_mask(cage, points):
    """Winding-number inside test (libigl), independent of the coordinates under test."""
    import igl

    w = igl.winding_number(np.asarray(cage.vertices, float), np.asarray(cage.all_triangles, np.int64),
                           np.asarray(points, float))
    return w > 0.5


__all__ = ["cj", "random_inside_box", "random_inside_l", "inside_mask"]


# The default suite runs on two workers, whole files per worker, in collection order: the files
# that take longest (measured) go first, so that the two workers finish together instead of one
# waiting while the other runs a long file last. The order changes no result.
_LONGEST_FIRST = ("test_fit", "test_mvc", "test_lbc", "test_sbc", "test_probabilistic", "test_multicage",
                  "test_embedding", "test_cli", "test_green", "test_somigliana", "test_qgc", "test_cages",
                  "test_qmvc", "test_binding", "test_augment", "test_sharding", "test_skeleton")  # fmt: skip


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: files keep their own order
