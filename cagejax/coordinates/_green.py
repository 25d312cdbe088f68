"""Green coordinates (Lipman, Levin, Cohen-Or 2008) in the Urago / Ben-Chen et al. closed form.

For a triangle ``t`` with ``e_v = t_v - x`` (indices mod 3), unit outward normal ``n``, solid
angle fraction ``sigma = Omega / (4 pi)`` and signed distance ``h = n . e_0`` (> 0 inside):

    C_v = log((R_v + l_v) / (R_v - l_v)) / (4 pi l_v),   R_v = |e_{v+1}| + |e_{v+2}|
    J_v = e_{v+2} x e_{v+1},    P = -sigma n + sum_v C_v n x (t_{v+1} - t_{v+2})
    phi_{t,v} = P . J_v / (2 A_t),    psi_t = -sigma h - sum_v C_v (J_v . n)

so that inside the cage ``x = sum_i phi_i v_i + sum_t psi_t n_t`` (Ben-Chen, Weber, Gotsman 2009,
appendix; docs/formulas.md §5.1). ``R_v - l_v`` is evaluated without cancellation as
``2 (d_1 d_2 + a . b) / (R_v + l_v)`` with ``d_1 d_2 + a . b = |a x b|^2 / (d_1 d_2 - a . b)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._numerics import safe_div, safe_sqrt, vcross, vdot, vsub
from .._registry import Method, MethodProperties, Option, pointwise_options, register
from ._kernels import (
    TriangleSet,
    closest_on_segment,
    on_cage_mask,
    pointwise,
    pose_inputs,
    signed_solid_angle_fraction,
    triangle_distance_sq,
    triangle_set,
)

_FOUR_PI = 4.0 * np.pi


def edge_log_terms(e, d, faces: TriangleSet, on_edge=None):
    """Per edge ``v``: ``Lambda_v = log((R_v + l_v) / (R_v - l_v))`` (0 where the point is on the
    closed edge segment, where its factors vanish), ``J_v = e_{v+2} x e_{v+1}`` and ``|J_v|^2``.

    ``on_edge`` (3 masks, see `cage_contact`) marks edges whose segment holds the point within
    the on-cage tolerance: there ``J_v``, ``|J_v|^2`` and ``Lambda_v`` are set to their exact
    on-segment values 0 (rounding would leave ``J_v ~ 1e-16`` and ``Lambda_v ~ 70``)."""
    out = []
    for v in range(3):
        a, b = e[(v + 1) % 3], e[(v + 2) % 3]
        da, db = d[(v + 1) % 3], d[(v + 2) % 3]
        jv = vcross(b, a)
        if on_edge is not None:
            jv = tuple(jnp.where(on_edge[v], 0.0, c) for c in jv)
        jj = vdot(jv, jv)
        q = edge_q(a, b, da, db, None if on_edge is None else on_edge[v])
        r_plus = da + db + faces.edge_len[v]
        ok = q > 0
        lam = jnp.where(ok, jnp.log(jnp.where(ok, r_plus * r_plus / (2.0 * jnp.where(ok, q, 1.0)), 1.0)), 0.0)
        out.append((lam, jv, jj))
    return out


def edge_q(a, b, da, db, on_edge=None):
    """``q = |a| |b| + a . b >= 0`` for the offsets ``a, b`` to the ends of an edge, without
    cancellation (``|a x b|^2 / (|a| |b| - a . b)`` where ``a . b < 0``): 0 on the closed segment
    (exactly 0 where ``on_edge``)."""
    jv = vcross(b, a)
    ab = vdot(a, b)
    dd = da * db
    q = jnp.where(ab < 0, safe_div(vdot(jv, jv), dd - ab), dd + ab)
    return q if on_edge is None else jnp.where(on_edge, 0.0, q)


def green_face_terms(e, faces: TriangleSet, sigma_override=None, contact=None):
    """Urago closed form for each triangle: ``(sigma, phi_v (3), psi, h, lam, J, |J|^2, d)``.

    ``e`` are the corner offsets ``t_v - x`` (SoA). ``sigma_override`` replaces the solid angle
    fraction (used for points on the cage). ``contact`` (`cage_contact`) sets the terms that are
    singular or 0/0 for a point on a face, an edge or a vertex to their exact values there
    (``h = 0`` on the face, ``J = Lambda = 0`` on the edge, ``e = 0`` at the vertex); without
    ``sigma_override``, ``sigma`` is then 0 on the faces holding the point (where the solid angle
    is 0/0 on the face's boundary and rounds differently in differently fused copies)."""
    if contact is not None:
        e = snap_offsets(e, contact)
    d = [safe_sqrt(vdot(ev, ev)) for ev in e]
    sigma, det = signed_solid_angle_fraction(e, d)
    if sigma_override is not None:
        sigma = sigma_override
    elif contact is not None:  # 0/0 on a face's own boundary: any consistent value, here 0
        sigma = jnp.where(contact.face, 0.0, sigma)
    n = faces.normal
    h = vdot(n, e[0])
    if contact is not None:
        h = jnp.where(contact.face, 0.0, h)
    logs = edge_log_terms(e, d, faces, None if contact is None else contact.edge)
    coef = [lam / (_FOUR_PI * faces.edge_len[v]) for v, (lam, _, _) in enumerate(logs)]
    p = tuple(-sigma * n[j] + sum(coef[v] * faces.n_cross_edge[v][j] for v in range(3)) for j in range(3))
    phi = [vdot(p, logs[v][1]) / faces.area2 for v in range(3)]
    psi = -sigma * h - sum(coef[v] * vdot(logs[v][1], n) for v in range(3))
    return sigma, phi, psi, h, logs, d, det


class Contact(NamedTuple):
    """Where a point touches each triangle, within the on-cage tolerance (`cage_contact`)."""

    face: Array  # (t,): the closed triangle holds the point
    edge: tuple  # 3 x (t,): edge v (from t_{v+1} to t_{v+2}) holds the point
    vertex: tuple  # 3 x (t,): the point is at corner v
    bary: tuple  # 3 x (t,): barycentric coordinates of the point's projection on the plane

    @property
    def any(self) -> Array:
        return jnp.any(self.face)


def cage_contact(e, faces: TriangleSet, diag, rel_eps) -> Contact:
    """Faces, edges and corners within ``rel_eps * diag`` of the point (``e = t_v - x``, SoA)."""
    tol_sq = (rel_eps * diag) ** 2
    vertex = tuple(vdot(ev, ev) <= tol_sq for ev in e)
    edge = []
    for v in range(3):
        dvec = tuple(-c for c in faces.edge[v])  # t_{v+2} - t_{v+1}
        w, _ = closest_on_segment(e[(v + 1) % 3], dvec, faces.edge_len[v] ** 2)
        edge.append(vdot(w, w) <= tol_sq)
    edge = tuple(edge)
    h = vdot(faces.normal, e[0])
    on_face, bary = on_cage_mask(e, faces, h, diag, rel_eps)
    on_face = on_face | edge[0] | edge[1] | edge[2]
    return Contact(on_face, edge, vertex, tuple(bary))


def snap_offsets(e, contact: Contact):
    """Corner offsets with those of corners at the point set to exactly 0."""
    return tuple(tuple(jnp.where(contact.vertex[k], 0.0, c) for c in e[k]) for k in range(3))


def contact_hats(contact: Contact, incidence) -> Array:
    """Hat functions ``Gamma_i`` of the cage at a point on it: the barycentric coordinates in the
    triangles holding it, averaged over them (they agree up to the tolerance), ``(c,)``."""
    w = contact.face.astype(incidence.dtype)
    bary = jnp.concatenate([b * w for b in contact.bary]) @ incidence
    return safe_div(bary, jnp.sum(w))


def boundary_sigma(e, faces: TriangleSet, diag, rel_eps, on=None):
    """Solid angle fractions with the interior limit on the cage.

    Faces containing ``x`` contribute ``sigma_t * Gamma_i(x)`` to ``phi`` (all with the same hat
    values) and nothing to ``psi`` (``h = 0``), so only their sum matters: it is set to the
    deficit ``1 - sum_{other faces} sigma`` (the limit from inside), shared equally.
    ``on`` (default `on_cage_mask`) marks the faces containing ``x``. Returns ``(sigma, on)``.
    """
    d = [safe_sqrt(vdot(ev, ev)) for ev in e]
    sigma, _ = signed_solid_angle_fraction(e, d)
    if on is None:
        h = vdot(faces.normal, e[0])
        on, _ = on_cage_mask(e, faces, h, diag, rel_eps)
    others = jnp.sum(jnp.where(on, 0.0, sigma))
    count = jnp.sum(on.astype(sigma.dtype))
    share = safe_div(1.0 - others, count)
    return jnp.where(on, share, sigma), on


def _green_point(x, data, tol):
    faces, exterior = data
    diag, rel_eps = faces.diag, tol.rel
    e = tuple(vsub(p, x) for p in faces.corners)
    contact = cage_contact(e, faces, diag, rel_eps)
    sigma, _ = boundary_sigma(e, faces, diag, rel_eps, on=contact.face)
    _, phi_t, psi, h, _, _, _ = green_face_terms(e, faces, sigma_override=sigma, contact=contact)
    phi = jnp.concatenate(phi_t) @ faces.incidence
    if not exterior:
        return phi, psi
    # exterior extension (Lipman et al. 2008): outside, sum phi = 0 and the raw coordinates
    # reproduce 0; adding the prism coordinates (alpha_abc, alpha_4) of an exit face k with
    # x = sum alpha_abc v_abc + alpha_4 n_k restores x and is continuous across face k
    bary = contact.bary
    alpha4 = -h
    dist_sq = triangle_distance_sq(e, faces, h, bary)
    # exit face: the nearest face seen from its outer side (= the face whose prism holds x with
    # the smallest height, when one does); ties (x nearest to an edge) go to the larger height
    key = jnp.where(alpha4 > 0, dist_sq - 1e-9 * alpha4 * diag, jnp.inf)
    key = jnp.where(jnp.any(alpha4 > 0), key, dist_sq)
    k = jnp.argmin(key)
    outside = jnp.sum(phi) < 0.5
    alpha = jnp.stack([b[k] for b in bary])
    add_phi = alpha @ jax.nn.one_hot(faces.triangles[k], phi.shape[0], dtype=phi.dtype)
    add_psi = alpha4[k] * jax.nn.one_hot(k, psi.shape[0], dtype=psi.dtype)
    phi = jnp.where(outside, phi + add_phi, phi)
    psi = jnp.where(outside, psi + add_psi, psi)
    return phi, psi


def _prepare(vertices, triangles, tol, *, exterior: bool):
    faces = triangle_set(vertices, triangles)
    return (faces, exterior), 4 * faces.triangles.shape[0]


def green(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    exterior: bool = False,
    eps: float | None = None,
    batch_size: int | None = None,
) -> tuple[Float[Array, "n c"], Float[Array, "n t"]]:
    """Green coordinates of ``points`` with respect to a closed triangle cage.

    Lipman, Levin, Cohen-Or 2008, evaluated by the closed form of Urago 2000 / Ben-Chen, Weber,
    Gotsman 2009 (docs/formulas.md §5.1). Inside the cage ``phi @ V + psi @ N = x`` and rows of
    ``phi`` sum to 1 (``N`` the unit outward face normals); deform with `green_deform`.

    **Arguments:**

    - `points`: `(n, 3)` query points.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward-oriented triangles.
    - `exterior`: extend the coordinates outside the cage (Lipman et al. 2008, partial cages;
      §5.4): a point outside gets the prism coordinates of an exit face added, so the identity
      is reproduced outside too and the deformation is continuous across that face. The exit
      face is the nearest face seen from its outer side, which is the face whose prism region
      contains the point with the smallest height whenever such a face exists; points outside
      every prism (over convex edges and vertices) use that nearest face's extrapolated
      barycentric coordinates. The extension is discontinuous where the exit face changes.
      Without it, coordinates outside are the raw Green coordinates (``sum phi = 0``).
    - `eps`: on-cage tolerance relative to the cage's bounding-box diagonal: points this close
      to the cage get the interior limit (``sum phi = 1``). Default `1e3 * machine epsilon`.
    - `batch_size`: points evaluated at once (`jax.lax.map`); memory is `O(batch_size * t)`.

    **Returns:** `(phi, psi)`: vertex coordinates `(n, c)` and face coordinates `(n, t)`.
    """
    return pointwise(_green_point, _prepare, points, cage_vertices, triangles, eps=eps, batch_size=batch_size,
                     whole_batches=True, exterior=bool(exterior))  # fmt: skip


def lipman_stretch(rest: Float[Array, "c 3"], deformed: Float[Array, "c 3"], triangles) -> Float[Array, " t"]:
    """Per-face stretch ``s_j`` of Lipman et al. 2008 (§5.3): 1 for rigid motions, ``c`` for a
    uniform scale by ``c``."""
    u = rest[triangles[:, 1]] - rest[triangles[:, 0]]
    v = rest[triangles[:, 2]] - rest[triangles[:, 0]]
    up = deformed[triangles[:, 1]] - deformed[triangles[:, 0]]
    vp = deformed[triangles[:, 2]] - deformed[triangles[:, 0]]

    def d(a, b):
        return jnp.sum(a * b, axis=1)

    num = d(up, up) * d(v, v) - 2.0 * d(up, vp) * d(u, v) + d(vp, vp) * d(u, u)
    cr = jnp.cross(u, v)
    area = 0.5 * safe_sqrt(d(cr, cr))
    return safe_sqrt(num) / (np.sqrt(8.0) * area)


def unit_normals(vertices: Float[Array, "c 3"], triangles) -> Float[Array, "t 3"]:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    nrm = jnp.cross(b - a, c - a)
    length = safe_sqrt(jnp.sum(nrm * nrm, axis=1))
    return nrm / jnp.where(length > 0, length, 1.0)[:, None]


def green_deform(
    phi: Float[ArrayLike, "n c"],
    psi: Float[ArrayLike, "n t"],
    rest_vertices: Float[ArrayLike, "c 3"],
    deformed_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
) -> Float[Array, "n 3"]:
    """``x' = sum_i phi_i v'_i + sum_j psi_j s_j n'_j`` (Lipman et al. 2008, Eq. 8, with the
    stretch factors ``s_j`` of its Sec. 4.1 and the deformed unit normals ``n'_j``)."""
    (phi, psi), rest, deformed = pose_inputs((phi, psi), rest_vertices, deformed_vertices)
    triangles = jnp.asarray(triangles, dtype=jnp.int32)
    scaled = lipman_stretch(rest, deformed, triangles)[:, None] * unit_normals(deformed, triangles)
    return phi @ deformed + psi @ scaled


def _pose(binding, deformed_vertices):
    return green_deform(
        binding.weights,
        binding.extra["psi"],
        binding.cage.vertices,
        deformed_vertices,
        binding.cage.all_triangles,
    )


register(Method.of(
    green, "green", "Green coordinates: vertex and face-normal terms, quasi-conformal, exact for similarities",
    "Lipman, Levin, Cohen-Or 2008; closed form of Urago 2000 / Ben-Chen, Weber, Gotsman 2009",
    MethodProperties.of("linear_precision pointwise closed_form exterior normal_control", "triangles", "C-inf"),
    outputs=("weights", "psi"), pose=_pose, options=pointwise_options(exterior=Option(False, bool)),
))  # fmt: skip
