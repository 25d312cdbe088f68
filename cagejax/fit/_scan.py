"""The scan solver of `fit_cage`: fit a cage to an unordered point cloud or a scan, from the rest
cage, under large deformations.

1. **Pre-alignment**: a similarity (or rigid, or translation) transform of the model onto the
   target by trimmed ICP (Besl & McKay 1992) with Umeyama's closed form (Umeyama 1991, Eq. 40-42).
   Posing with a similarity-transformed cage moves the model by the same similarity (affine
   reproduction of barycentric coordinates), so the aligned cage is exact for that part of the
   motion; it becomes the reference of the cage priors.
2. **Stages**, coarse to fine: a random subset of the model points (all of them in the last
   stages) and an as-rigid-as-possible cage prior (Sorkine & Alexa 2007) whose weight decreases
   stage by stage, ending with free vertices. Within a stage, `iterations` times: match nearest
   neighbours on the host (a KD-tree over the target built once, one over the posed points, or
   libigl's AABB tree over the target triangles, or over the posed ones with `model_faces`), then
   `inner_steps` L-BFGS steps on the loss with those matches fixed (one jitted `lax.scan`; the
   matched distances are differentiated).

The stiff prior first recovers the large, smooth part of the deformation, where nearest neighbours
are still far from their true partners and a free descent falls into a wrong local minimum; the
weaker priors then let the cage fit details. The last stage keeps a weak prior rather than freeing
the vertices: a cloud does not determine the cage directions that barely move the model (a vertex
whose largest weight on it is 0.006 moves it about 170 times less than itself), and free vertices
drift along them. Point-to-plane terms (both ways) let the matches slide along the surface; the
last stage weighs them less, so that the plain distances stop the model sliding. Robust penalties
rescale with the residuals at each matching: `robust_scale` is `max(floor, factor * median
residual)`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from .._errors import OptionError
from .._registry import get_method
from ._losses import Matches
from ._neighbours import MovingCloudNormals, PointIndex, SurfaceIndex, cloud_normals, nearest_on_triangles
from ._optimize import make_optimizer, optimize

ALIGNMENTS = ("similarity", "rigid", "translation", "none")


class ScanSchedule(eqx.Module):
    """Settings of the scan solver of `fit_cage` (see the module docstring).

    **Fields:**

    - `align`: `"similarity"` (default), `"rigid"`, `"translation"` or `"none"`: the
      pre-alignment (skipped when `fit_cage` gets `init` or `symmetry`).
    - `align_iterations`: trimmed-ICP iterations of the pre-alignment; `align_trim`: the
      fraction of worst matches it ignores.
    - `rigidity`: the ARAP weight of each stage (added to `fit_cage`'s `rigidity`). Default
      `(1, 0.1, 0.01, 1e-3, 1e-3, 1e-4)`: from nearly rigid one-rings to a weak prior. Over five
      Spot deformations (`bench_fitting.py`) it meets the goal on four, against two when the
      last two stages were `(1e-4, 0)` (free vertices at the end): there the model ended at
      0.0051-0.0078 of the diagonal, now 0.0022-0.0043 on the four; a last weight of 3e-4
      (or 1e-3 in all three last stages) biases the fit toward the rest shape and loses one (all).
    - `samples`: model points per stage (`None`: all), coarse to fine.
    - `plane`: weight per stage of a point-to-plane term (Chen & Medioni 1992) added to each
      squared residual of `chamfer`, `|d|^2 + plane (d . n)^2`: for the model-to-target
      matches `n` is the normal of the target cloud, for the target-to-model matches that of the
      posed model (both by local PCA, Hoppe et al. 1992; with `model_faces`, that of the matched
      posed triangle). One-sided fits have the target-to-model term alone: on the half scans of
      `bench_fitting.py` its point-to-plane part took the seen half of Spot from 0.0078 of the
      diagonal to 0.0039 and that of the creature from 0.087 to 0.013. A large weight lets ICP
      converge along the surface but leaves the model free to slide within it; the last stage
      lowers it so that the plain distances pin that sliding down. Default
      `(1000, 1000, 1000, 100, 1000, 10)`: on Spot with a 5,000-point cloud (`bench_fitting.py`,
      deformation 2) the posed model ends 0.0022 of the diagonal from the true one (largest
      cage-vertex error 0.0052); a last stage
      at 1000 left 0.0076 (0.023), almost all of it sliding along the surface; at 0 (the
      Chamfer distance itself) 0.0071 (0.018).
    - `iterations`: nearest-neighbour matchings per stage (default 20); `inner_steps`: L-BFGS
      steps between matchings. On a second model with features (a four-legged creature in an
      80-vertex cage, `bench_fitting.py`) 10 matchings per stage met the goal on two of five
      deformations, the other three local minima (1.04-1.34 times the true model's Chamfer
      distance to the cloud), 15 on four (the fifth at 1.03), 20 on all five; on Spot 10, 15
      and 20 all met it on four with the restart on the plain run's subsets, 20 meets it on five
      with the restart on other subsets (below). The posed model's normals of the point-to-plane
      terms keep the neighbours of each stage's first matching (on Spot's 11,714 points the host
      side of a matching takes 43 ms instead of 69).
    - `robust_factor`: robust scale over the median residual, per direction of the matches
      (default 10: a smaller scale also
      discounts the parts of the model that are still far from their targets early on, and the
      fit stalls; measured on Spot with 5% outliers, 3 gave a model error 4x larger);
      `seed`: of the subsets.
    - `robust_restart` (default `True`): when `fit_cage`'s `robust` is off, run the stages a
      second time with Geman-McClure residuals (scale as above) and keep whichever cage has
      the lower final value of the loss asked for (evaluated the same way for both, at fresh
      matches). Early on, the nearest neighbours of a limb that is still far from its place are
      wrong, and in plain least squares they can drag it into a wrong local minimum; the robust
      run discounts them. The restart draws its coarse-stage subsets from `seed + 2` (the plain
      run from `seed + 1`), so that a local minimum owed to one draw of the subsets is not met
      twice. Measured on Spot over five deformations (`bench_fitting.py`): plain alone ended
      with a cage error of 0.20 and 0.29 on two of them, the restart at most 0.035; restarting
      on the plain run's own subsets left a third (model 0.0072, Chamfer distance 1.003 times
      the true model's), other subsets bring it to 0.0047. On the other deformations the plain
      run has the lower loss and is kept. It doubles the time.
    """

    align: str = eqx.field(static=True, default="similarity")
    align_iterations: int = eqx.field(static=True, default=30)
    align_trim: float = eqx.field(static=True, default=0.1)
    rigidity: tuple[float, ...] = eqx.field(static=True, default=(1.0, 0.1, 0.01, 1e-3, 1e-3, 1e-4))
    samples: tuple[int | None, ...] = eqx.field(static=True, default=(1000, 1000, 2000, None, None, None))
    plane: tuple[float, ...] = eqx.field(static=True, default=(1000.0, 1000.0, 1000.0, 100.0, 1000.0, 10.0))
    iterations: int = eqx.field(static=True, default=20)
    inner_steps: int = eqx.field(static=True, default=10)
    robust_factor: float = eqx.field(static=True, default=10.0)
    robust_restart: bool = eqx.field(static=True, default=True)
    seed: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        if self.align not in ALIGNMENTS:
            raise OptionError(f"align must be one of {ALIGNMENTS}, got {self.align!r}")
        if len(self.rigidity) == 0 or not len(self.rigidity) == len(self.samples) == len(self.plane):
            raise OptionError(f"rigidity, samples and plane give one value per stage: got {len(self.rigidity)}, "
                              f"{len(self.samples)} and {len(self.plane)}")
        if any(not np.isfinite(w) or w < 0 for w in self.plane):
            raise OptionError(f"stage plane weights must be non-negative numbers, got {self.plane}")
        if any(not np.isfinite(w) or w < 0 for w in self.rigidity):
            raise OptionError(f"stage rigidity weights must be non-negative numbers, got {self.rigidity}")
        if any(s is not None and s < 1 for s in self.samples):
            raise OptionError(f"stage samples must be positive or None (all points), got {self.samples}")
        for name in ("align_iterations", "iterations", "inner_steps"):
            if getattr(self, name) < (0 if name == "align_iterations" else 1):
                raise OptionError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not 0 <= self.align_trim < 1:
            raise OptionError(f"align_trim must be a fraction in [0, 1), got {self.align_trim}")
        if not self.robust_factor > 0:
            raise OptionError(f"robust_factor must be positive, got {self.robust_factor}")


def similarity_transform(a: np.ndarray, b: np.ndarray, kind: str = "similarity"):
    """`(s, R, t)` minimizing `sum_i |s R a_i + t - b_i|^2` (Umeyama 1991, Eq. 40-42), reflections
    excluded; `kind="rigid"` fixes `s = 1`, `"translation"` also `R = I`."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    if kind == "translation":
        return 1.0, np.eye(3), mb - ma
    da, db = a - ma, b - mb
    u, sig, vt = np.linalg.svd(db.T @ da / len(a))
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = (u * d) @ vt
    var = np.mean(np.sum(da * da, axis=1))
    s = float(np.sum(sig * d) / var) if kind == "similarity" and var > 0 else 1.0
    return s, rot, mb - s * rot @ ma


def align_to_scan(points: np.ndarray, target: np.ndarray, *, kind: str = "similarity", iterations: int = 30,
                  trim: float = 0.1, one_sided: bool = False):
    """Trimmed ICP (Besl & McKay 1992; Chetverikov et al. 2002): the transform `(s, R, t)` of
    `points` onto the unordered `target`, with matches both ways (target to points only when
    `one_sided`) and the worst `trim` fraction of each set of matches ignored."""
    s, rot, t = 1.0, np.eye(3), np.zeros(3)
    tree = cKDTree(target)
    for _ in range(iterations):
        moved = s * points @ rot.T + t
        src, dst = [], []
        d, j = cKDTree(moved).query(target, workers=1)
        keep = d <= np.quantile(d, 1.0 - trim)
        src.append(points[j[keep]])
        dst.append(target[keep])
        if not one_sided:
            d, j = tree.query(moved, workers=1)
            keep = d <= np.quantile(d, 1.0 - trim)
            src.append(points[keep])
            dst.append(target[j[keep]])
        s, rot, t = similarity_transform(np.concatenate(src), np.concatenate(dst), kind)
    return s, rot, t


@eqx.filter_jit
def _deform(binding, x):
    return binding.deform(x)


def _subset(binding, index):
    """A binding of a subset of the points: for linear poses the weight rows suffice."""
    return eqx.tree_at(lambda b: (b.points, b.weights), binding, (binding.points[index], binding.weights[index]))


def scan_fit(data, schedule: ScanSchedule, *, kind: str, robust: str, one_sided: bool, init, target_faces):
    """Run the scan solver on prepared `_FitData`: `(x, history, terms, final, final_terms)`."""
    from ._fit_cage import _cage_from_params, _fit_loss_fn

    binding = data.binding
    dtype = data.rest.dtype
    scale = float(data.scale)
    target = np.asarray(data.target, dtype=np.float64)
    rest = np.asarray(data.rest, dtype=np.float64)
    if init is not None:
        u = (init - data.rest) / data.scale
    else:
        u = jnp.zeros_like(data.rest)
        if schedule.align != "none" and data.symmetry is None and schedule.align_iterations > 0:
            rng = np.random.default_rng(schedule.seed)
            pts = np.asarray(binding.points, dtype=np.float64)
            sub = rng.choice(len(pts), min(len(pts), 2000), replace=False)
            tsub = target[rng.choice(len(target), min(len(target), 2000), replace=False)]
            s, rot, t = align_to_scan(pts[sub], tsub, kind=schedule.align, iterations=schedule.align_iterations,
                                      trim=schedule.align_trim, one_sided=one_sided)
            data = eqx.tree_at(lambda d: d.rest, data, jnp.asarray(s * rest @ rot.T + t, dtype=dtype))
    loss_fn = _fit_loss_fn(kind, robust, one_sided)
    # plain least squares is Geman-McClure with infinite scales (`robust_mean`): the plain run and
    # the robust restart share one compilation per stage, and so do fits with and without `robust=True`
    stage_loss_fn = _fit_loss_fn(kind, "geman_mcclure" if robust == "none" else robust, one_sided)
    lbfgs = make_optimizer("lbfgs", 1.0)
    to_target = SurfaceIndex(target, target_faces) if kind == "point_to_surface" else PointIndex(target)
    normals = cloud_normals(target) if kind == "chamfer" and not one_sided else None  # of the target cloud
    linear = get_method(binding.method).pose is None and data.constraint_index is None
    floor = float(data.robust_scale)
    u0 = u
    model_faces = None if data.model_faces is None else np.asarray(data.model_faces)

    def match(d, u, plane, robust_scales=True, model_normals=cloud_normals):
        if kind != "chamfer":
            plane = 0.0
        # the posed surface in the stages that pose all the model's points
        faces = model_faces if d.binding.n_points == binding.n_points else None
        return _match(d, u, to_target, target, scale, schedule, floor, one_sided, _cage_from_params, normals,
                      plane, robust_scales, model_normals, faces)

    def run_stages(robust_scales: bool, subset_seed: int = 1):
        rng = np.random.default_rng(schedule.seed + subset_seed)
        u = u0
        histories, term_histories = [], []
        for stage_rigidity, n_samples, plane in zip(schedule.rigidity, schedule.samples, schedule.plane,
                                                    strict=True):
            n = binding.n_points
            if linear and n_samples is not None and n_samples < n:
                stage_binding = _subset(binding, jnp.asarray(np.sort(rng.choice(n, n_samples, replace=False))))
            else:
                stage_binding = binding
            weights = dict(data.weights, rigidity=base_rigidity + jnp.asarray(stage_rigidity, dtype=dtype))
            stage = eqx.tree_at(lambda d: (d.binding, d.weights), data, (stage_binding, weights))
            model_normals = MovingCloudNormals()  # the neighbours of the stage's first matching
            for _ in range(schedule.iterations):
                stage = match(stage, u, plane, robust_scales, model_normals)
                u, history, terms, _, _ = optimize(stage_loss_fn, u, stage, lbfgs, schedule.inner_steps)
                histories.append(history)
                term_histories.append(terms)
        # the loss asked for, at fresh matches without the stages' point-to-plane terms
        final_data = match(final_base, u, 0.0)
        final, final_terms = loss_fn(u, final_data)
        history = jnp.concatenate(histories)
        terms = {k: jnp.concatenate([t[k] for t in term_histories]) for k in term_histories[0]}
        return u, final_data, history, terms, final, final_terms

    base_rigidity = data.weights["rigidity"]
    final_base = eqx.tree_at(lambda d: d.weights, data, dict(data.weights, rigidity=base_rigidity))
    best = run_stages(robust != "none")
    if schedule.robust_restart and robust == "none":
        other = run_stages(True, 2)
        if float(other[4]) < float(best[4]):
            best = other
    u, data, history, terms, final, final_terms = best
    return _cage_from_params(u, data), history, terms, final, final_terms


def _match(data, u, to_target, target, scale, schedule, floor, one_sided, cage_from_params, normals, plane,
           robust_scales, estimate_normals, model_faces=None):
    """Nearest neighbours both ways at the current cage (of the target points on the posed
    `model_faces`, when given), the normals of the point-to-plane terms (the target cloud's
    `normals`; the posed model's by `estimate_normals`, e.g. a `MovingCloudNormals`, or its
    triangles'), and the robust scale of each direction from its own residuals (infinite, for
    plain least squares, unless `robust_scales`)."""
    dtype = data.rest.dtype
    x = cage_from_params(u, data)
    posed = np.asarray(_deform(data.binding, x), dtype=np.float64)
    use_plane = plane > 0
    weights = None
    if model_faces is not None:
        d_back, tm, weights, model_normals = nearest_on_triangles(target, posed, model_faces)
        matched = np.einsum("mk,mki->mi", weights, posed[tm])
    else:
        d_back, tm = PointIndex(posed).query(target)
        matched = posed[tm]
        if use_plane:
            model_normals = estimate_normals(posed)[tm]
    if use_plane:
        d_back = d_back + plane * np.sum((target - matched) * model_normals, axis=1) ** 2
    r_back = np.sqrt(d_back) / scale
    sigmas = [max(floor, schedule.robust_factor * float(np.median(r_back)))] * 2
    mt = np.zeros(len(posed), dtype=np.int32)
    if not one_sided:
        d_fwd, mt = to_target.query(posed)
        if use_plane and normals is not None:
            d_fwd = d_fwd + plane * np.sum((posed - target[mt]) * normals[mt], axis=1) ** 2
        sigmas[0] = max(floor, schedule.robust_factor * float(np.median(np.sqrt(d_fwd) / scale)))
    match_scales = sigmas if robust_scales else [np.inf, np.inf]
    matches = Matches(jnp.asarray(mt), jnp.asarray(tm), scales=jnp.asarray(match_scales, dtype=dtype),
                      target_weights=None if weights is None else jnp.asarray(weights, dtype=dtype))
    if use_plane:
        matches = eqx.tree_at(lambda m: (m.normals, m.plane, m.model_normals), matches,
                              (None if normals is None else jnp.asarray(normals[mt], dtype=dtype),
                               jnp.asarray(plane, dtype=dtype), jnp.asarray(model_normals, dtype=dtype)),
                              is_leaf=lambda v: v is None)
    return eqx.tree_at(lambda d: (d.matches, d.robust_scale), data, (matches, jnp.asarray(sigmas[0], dtype=dtype)),
                       is_leaf=lambda v: v is None)
