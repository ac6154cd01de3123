"""The dynamic kinesthetic boundary: eq. 4-7 of the paper and the strict projection.

paper mode: eq. 5-7 verbatim, lambda taken along the one bearing concerned.
strict mode: the admissible velocities are
    C = { v : |v| <= v_max,  <v, n_j> <= b_j = v_max (lambda_j - d_sf) / d_th  for all j },
with n_j the bearings of the locally nearest returns (Segment.local_minima). The set point is
the Euclidean projection of k1 f_user onto C; the servo reference is k2 times the projection of
the vehicle velocity onto C (the god-object). This keeps inequality (11) of Lemma 2.1 at the
nearest obstacle point whatever the approach direction.

Unobserved bearings (both modes): only the unobserved part of a velocity is limited, and
continuously. Its horizontal part blends into params.unobserved_limit_m_s (0 for "blocked",
unlimited for "free") over unobserved_margin_rad inside the observed azimuths; its vertical
part is clipped to the up / down limit when +z / -z is unobserved (docs/boundary.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from dkb_common.core.field import RangeField
from dkb_common.core.params import DKBParams

FloatArray = npt.NDArray[np.float64]
Vec = tuple[float, float, float]
Row = tuple[float, float, float, float]

_FEAS_TOL = 1e-9
_ETA_ZERO: Vec = (1.0, 0.0, 0.0)  # eta(0, 0): the paper's bearing of a zero vector


# -- eq. 4 ----------------------------------------------------------------------------------


def eta(theta: float, phi: float) -> FloatArray:
    """Eq. 4: unit bearing for azimuth theta and elevation phi (radians, body frame)."""
    ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    return np.array([ct * cp, st * cp, sp])


def bearing_angles(v: npt.ArrayLike) -> tuple[float, float]:
    """Inverse of eq. 4: (theta, phi) of a vector; (0, 0) for a zero vector, as in the paper."""
    x, y, z = _vec3(v, "v")
    r = math.sqrt(x * x + y * y + z * z)
    if r == 0.0:
        return 0.0, 0.0
    return math.atan2(y, x), math.asin(max(-1.0, min(1.0, z / r)))


_F64 = np.dtype(np.float64)


def _vec3(v: npt.ArrayLike, name: str) -> Vec:
    if type(v) is np.ndarray and v.dtype is _F64 and v.shape == (3,):  # the tick's case
        x, y, z = v.tolist()
        if x - x == 0.0 and y - y == 0.0 and z - z == 0.0:  # finite (nan or inf give nan)
            return x, y, z
        raise ValueError(f"{name}: must be finite, got {[x, y, z]}")
    try:
        a = v if isinstance(v, np.ndarray) else np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a 3-vector of numbers, got {v!r}") from exc
    if a.shape != (3,):
        raise ValueError(f"{name}: expected a 3-vector, got shape {a.shape}")
    if a.dtype != np.float64:
        try:
            a = a.astype(np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}: expected numbers, got {a.tolist()}") from exc
    x, y, z = a.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name}: must be finite, got {[x, y, z]}")
    return x, y, z


def _unit(v: Vec) -> tuple[Vec, float]:
    r = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if r == 0.0:
        return _ETA_ZERO, 0.0
    return (v[0] / r, v[1] / r, v[2] / r), r


# -- eq. 5 ----------------------------------------------------------------------------------


def _lambda_or_policy(field: RangeField, e: Vec, params: DKBParams) -> float:
    lam = field.lambda_along(np.array(e))
    if math.isnan(lam):  # unobserved: the policy's equivalent range
        limit = params.unobserved_limit_m_s
        if math.isinf(limit):
            return math.inf
        return params.d_sf + params.d_th * limit / params.v_max
    return lam


def boundary(field: RangeField, bearing: npt.ArrayLike, params: DKBParams) -> float:
    """Eq. 5: beta along a unit bearing (joystick units, k2 * m/s); negative inside d_sf."""
    e, r = _unit(_vec3(bearing, "bearing"))
    if r == 0.0:
        raise ValueError("bearing: must be a non-zero vector")
    lam = _lambda_or_policy(field, e, params)
    return params.k2 * params.speed_limit(lam)


# -- eq. 6 and 7 ----------------------------------------------------------------------------


def _paper_limit(u: Vec, field: RangeField, params: DKBParams) -> Vec:
    """Eq. 7 (and eq. 6 up to the factor k2): u if |u| <= beta/k2, else beta/k2 along u.

    Where the bearing of u is unobserved, lambda is taken along its horizontal bearing (a
    planar scan's returns stand for vertical edges), and +inf if that too is unobserved: the
    unobserved part is then limited by the blend, as in strict mode.
    """
    e, r = _unit(u)
    lam = field.lambda_along(np.array(e))
    if math.isnan(lam):
        h, rh = _unit((u[0], u[1], 0.0))
        lam = field.lambda_along(np.array(h)) if rh > 0.0 else math.nan
        if math.isnan(lam):
            lam = math.inf
    limit = params.speed_limit(lam)
    if r <= limit:
        return u
    return (limit * e[0], limit * e[1], limit * e[2])


def _unobserved_part(v: Vec, field: RangeField, params: DKBParams) -> Vec:
    """Limit only the unobserved part of v, continuously (docs/boundary.md).

    Horizontal part v_h scaled by s = w + (1 - w) min(1, limit / |v_h|), w the weight of its
    azimuth (1 deeper than the margin inside the observed arcs, 0 outside them); vertical part
    clipped to the up / down limit when +z / -z is unobserved (a field without a single
    valid ray, the fail-safe one, gets the policy's limit upwards too).
    """
    limit = params.unobserved_limit_m_s
    vx, vy, vz = v
    cov = field.coverage()
    if vz > 0.0:
        if not cov.up:  # with no valid ray at all (fail safe) the climb cap does not apply
            up = limit if cov.blind else params.unobserved_up_limit_m_s
            if vz > up:
                vz = up
    elif vz < 0.0 and not cov.down and vz < -limit:
        vz = -limit
    if not cov.all_round:
        rh2 = vx * vx + vy * vy
        if rh2 > limit * limit:
            w = cov.weight(math.atan2(vy, vx), params.unobserved_margin_rad)
            if w < 1.0:
                s = w + (1.0 - w) * (limit / math.sqrt(rh2))
                vx, vy = vx * s, vy * s
    return (vx, vy, vz)


def _strict_limit(u: Vec, field: RangeField, params: DKBParams, scale: float) -> Vec:
    """P_C+(B(P_C(u))): the projection, the unobserved blend B, and into C+ if B left it.

    C+ is C with every negative b_j raised to 0 (it holds v = 0). Where every constraint is
    horizontal or vertical (planar scans as columns, vertical rangefinders) the blend only
    slows each part and stays in C+; the outer projection acts only for tilted constraints (a
    3-D sensor), never towards a return, and is the identity on C+. All scaled by `scale`.
    """
    cons = field.constraints_for(params)
    v_max = params.v_max
    if scale == 1.0:
        v = _project(u, cons.rows, v_max)
    else:
        p = _project((u[0] / scale, u[1] / scale, u[2] / scale), cons.rows, v_max)
        v = (p[0] * scale, p[1] * scale, p[2] * scale)
    b = _unobserved_part(v, field, params)
    if b == v:
        return v
    rows = cons.rows_nonneg
    if _feasible(b, rows, v_max, _FEAS_TOL, scale):
        return b
    p = _project((b[0] / scale, b[1] / scale, b[2] / scale), rows, v_max)
    return (p[0] * scale, p[1] * scale, p[2] * scale)


def _scale(params: DKBParams, v_max_m_s: float | None) -> float:
    """v_max_m_s / params.v_max, checked: the factor the whole boundary shrinks by."""
    if v_max_m_s is None:
        return 1.0
    vm = v_max_m_s
    if isinstance(vm, bool) or not isinstance(vm, (int, float)) or not math.isfinite(vm):
        raise ValueError(f"v_max_m_s: expected a finite number, got {vm!r}")
    if not 0.0 <= vm <= params.v_max:
        raise ValueError(f"v_max_m_s: must be in [0, v_max {params.v_max!r}], got {vm!r}")
    return float(vm) / params.v_max


def _limited(u: Vec, field: RangeField, params: DKBParams, scale: float, strict: bool) -> Vec:
    """The mode's limit of a velocity u with the boundary shrunk by `scale`."""
    if scale == 0.0:
        return (0.0, 0.0, 0.0)
    if strict:
        return _strict_limit(u, field, params, scale)
    if scale == 1.0:
        p = _paper_limit(u, field, params)
    else:  # eq. 7 with v_max * scale: every limit scales
        q = _paper_limit((u[0] / scale, u[1] / scale, u[2] / scale), field, params)
        p = (q[0] * scale, q[1] * scale, q[2] * scale)
    return _unobserved_part(p, field, params)


def command_velocity(
    f_user: npt.ArrayLike,
    field: RangeField,
    params: DKBParams,
    *,
    v_max_m_s: float | None = None,
) -> FloatArray:
    """Eq. 7 in paper mode; in strict mode the projection of k1 f_user onto C (m/s, body frame).

    `v_max_m_s`: a smaller v_max for this call; the whole boundary shrinks with it (the ball
    and every b_j), without rebuilding the prepared constraints.
    """
    x, y, z = _vec3(f_user, "f_user")
    k1 = params.k1
    scale = 1.0 if v_max_m_s is None else _scale(params, v_max_m_s)
    return np.array(_limited((k1 * x, k1 * y, k1 * z), field, params, scale,
                             params.mode != "paper"))


def servo_reference(
    v: npt.ArrayLike,
    field: RangeField,
    params: DKBParams,
    *,
    v_max_m_s: float | None = None,
) -> FloatArray:
    """Eq. 6 in paper mode; in strict mode k2 times the projection of v onto C (joystick, m)."""
    scale = 1.0 if v_max_m_s is None else _scale(params, v_max_m_s)
    wx, wy, wz = _limited(_vec3(v, "v"), field, params, scale, params.mode != "paper")
    k2 = params.k2
    return np.array((k2 * wx, k2 * wy, k2 * wz))


def admissible_velocity(
    v: npt.ArrayLike,
    field: RangeField,
    params: DKBParams,
    *,
    v_max_m_s: float | None = None,
) -> FloatArray:
    """The strict rule applied to a velocity (k1 = 1, whatever params.mode): m/s, body frame.

    What an onboard guard applies to a set point: the projection onto C (shrunk to
    `v_max_m_s` if given) with the unobserved blend; it only slows or turns away from returns.
    """
    u = _vec3(v, "v")
    return np.array(_limited(u, field, params, _scale(params, v_max_m_s), True))


# -- projection onto C ----------------------------------------------------------------------


def _dot(a: Sequence[float], b: Sequence[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Sequence[float], b: Sequence[float]) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _candidates(u: Vec, active: Sequence[Row], v_max: float) -> list[Vec]:
    """Projections of u onto the face where `active` planes (and maybe the sphere) hold."""
    out: list[Vec] = []
    vm2 = v_max * v_max
    k = len(active)
    if k == 0:
        out.append(u)
        _, r = _unit(u)
        if r > 0.0:
            s = v_max / r
            out.append((u[0] * s, u[1] * s, u[2] * s))
        return out
    if k == 1:
        n, b = active[0][:3], active[0][3]
        t = _dot(n, u) - b
        out.append((u[0] - t * n[0], u[1] - t * n[1], u[2] - t * n[2]))
        if abs(b) <= v_max:  # circle: plane n.v = b on the sphere |v| = v_max
            un = _dot(n, u)
            w = (u[0] - un * n[0], u[1] - un * n[1], u[2] - un * n[2])
            w_unit, wr = _unit(w)
            if wr == 0.0:  # u along n: any circle point is nearest; take one
                a = (1.0, 0.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0, 0.0)
                w_unit, _ = _unit(_cross(n, a))
            rad = math.sqrt(max(vm2 - b * b, 0.0))
            out.append(
                (
                    b * n[0] + rad * w_unit[0],
                    b * n[1] + rad * w_unit[1],
                    b * n[2] + rad * w_unit[2],
                )
            )
        return out
    if k == 2:
        n1, b1 = active[0][:3], active[0][3]
        n2, b2 = active[1][:3], active[1][3]
        d, dr = _unit(_cross(n1, n2))
        if dr < 1e-9:
            return out
        c = _dot(n1, n2)
        det = 1.0 - c * c
        alpha = (b1 - c * b2) / det
        beta = (b2 - c * b1) / det
        p = (
            alpha * n1[0] + beta * n2[0],
            alpha * n1[1] + beta * n2[1],
            alpha * n1[2] + beta * n2[2],
        )
        t = _dot((u[0] - p[0], u[1] - p[1], u[2] - p[2]), d)
        out.append((p[0] + t * d[0], p[1] + t * d[1], p[2] + t * d[2]))
        p2 = _dot(p, p)
        if p2 <= vm2:
            s = math.sqrt(vm2 - p2)
            for sign in (1.0, -1.0):
                out.append((p[0] + sign * s * d[0], p[1] + sign * s * d[1], p[2] + sign * s * d[2]))
        return out
    # k == 3: the vertex of three planes
    n1, n2, n3 = active[0][:3], active[1][:3], active[2][:3]
    c23 = _cross(n2, n3)
    det = _dot(n1, c23)
    if abs(det) < 1e-9:
        return out
    c31, c12 = _cross(n3, n1), _cross(n1, n2)
    b1, b2, b3 = active[0][3], active[1][3], active[2][3]
    out.append(
        (
            (b1 * c23[0] + b2 * c31[0] + b3 * c12[0]) / det,
            (b1 * c23[1] + b2 * c31[1] + b3 * c12[1]) / det,
            (b1 * c23[2] + b2 * c31[2] + b3 * c12[2]) / det,
        )
    )
    return out


def _feasible(
    v: Vec, rows: Sequence[Row], v_max: float, tol: float, scale: float = 1.0
) -> bool:
    """v in scale * C (within tol)."""
    x, y, z = v
    if scale != 1.0:
        x, y, z = x / scale, y / scale, z / scale
    if x * x + y * y + z * z > v_max * v_max * (1.0 + 1e-12) + tol:
        return False
    for r in rows:
        if r[0] * x + r[1] * y + r[2] * z - r[3] > tol:
            return False
    return True


_SUBSETS: dict[int, list[tuple[int, ...]]] = {}


def _subsets_with_last(m: int) -> list[tuple[int, ...]]:
    """Active sets of at most 3 working constraints that contain the newest one (index m-1)."""
    cached = _SUBSETS.get(m)
    if cached is None:
        last = m - 1
        cached = [(last,)]
        cached += [(i, last) for i in range(last)]
        cached += [(i, j, last) for i in range(last) for j in range(i + 1, last)]
        _SUBSETS[m] = cached
    return cached


def _circle_point(u: Vec, row: Row, v_max: float) -> Vec | None:
    """The point of the circle {n.v = b, |v| = v_max} nearest to u (None if they miss)."""
    nx, ny, nz, b = row
    if abs(b) > v_max:
        return None
    un = nx * u[0] + ny * u[1] + nz * u[2]
    wx, wy, wz = u[0] - un * nx, u[1] - un * ny, u[2] - un * nz
    wr = math.sqrt(wx * wx + wy * wy + wz * wz)
    if wr == 0.0:  # u along n: every circle point is nearest; take one
        a = (1.0, 0.0, 0.0) if abs(nx) < 0.9 else (0.0, 1.0, 0.0)
        (wx, wy, wz), wr = _unit(_cross((nx, ny, nz), a))
    rad = math.sqrt(max(v_max * v_max - b * b, 0.0)) / wr
    return (b * nx + rad * wx, b * ny + rad * wy, b * nz + rad * wz)


def _project_one(u: Vec, row: Row, v_max: float) -> Vec | None:
    """Projection onto the ball and one half-space whose plane is active."""
    nx, ny, nz, b = row
    t = nx * u[0] + ny * u[1] + nz * u[2] - b
    p = (u[0] - t * nx, u[1] - t * ny, u[2] - t * nz)
    if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= v_max * v_max * (1.0 + 1e-12):
        return p
    return _circle_point(u, row, v_max)


def _project_two(u: Vec, old: Row, new: Row, v_max: float) -> Vec | None:
    """Projection onto the ball and two half-spaces, the plane of `new` active."""
    vm2 = v_max * v_max
    lim = vm2 * (1.0 + 1e-12) + _FEAS_TOL
    ox, oy, oz, ob = old
    nx, ny, nz, nb = new
    ux, uy, uz = u
    # on the plane of `new` alone: its projection, else the circle where it meets the sphere
    t = nx * ux + ny * uy + nz * uz - nb
    px, py, pz = ux - t * nx, uy - t * ny, uz - t * nz
    p_in_ball = px * px + py * py + pz * pz <= lim
    p_meets_old = ox * px + oy * py + oz * pz - ob <= _FEAS_TOL
    if p_in_ball and p_meets_old:
        return (px, py, pz)
    best: Vec | None = None
    best_d = math.inf
    if not p_in_ball and p_meets_old:
        c = _circle_point(u, new, v_max)
        if c is not None and ox * c[0] + oy * c[1] + oz * c[2] - ob <= _FEAS_TOL:
            best, best_d = c, (c[0] - ux) ** 2 + (c[1] - uy) ** 2 + (c[2] - uz) ** 2
    # on the line where both planes meet, inside the ball or on the sphere
    dx, dy, dz = oy * nz - oz * ny, oz * nx - ox * nz, ox * ny - oy * nx
    dr = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dr < 1e-9:
        return best
    dx, dy, dz = dx / dr, dy / dr, dz / dr
    cos_on = ox * nx + oy * ny + oz * nz
    det = 1.0 - cos_on * cos_on
    alpha, beta = (ob - cos_on * nb) / det, (nb - cos_on * ob) / det
    qx, qy, qz = alpha * ox + beta * nx, alpha * oy + beta * ny, alpha * oz + beta * nz
    q2 = qx * qx + qy * qy + qz * qz
    if q2 > lim:
        return best
    s = (ux - qx) * dx + (uy - qy) * dy + (uz - qz) * dz
    half = math.sqrt(max(vm2 - q2, 0.0))
    s = max(-half, min(half, s))  # the nearest point of the chord
    c = (qx + s * dx, qy + s * dy, qz + s * dz)
    d = (c[0] - ux) ** 2 + (c[1] - uy) ** 2 + (c[2] - uz) ** 2
    if d < best_d:
        best = c
    return best


def _project_working(u: Vec, working: Sequence[Row], v_max: float) -> Vec | None:
    """Projection of u onto { |v| <= v_max } and the `working` half-spaces, the newest active.

    The previous projection violated the newest constraint, so the new one lies on its plane.
    """
    if len(working) == 1:
        return _project_one(u, working[0], v_max)
    if len(working) == 2:
        return _project_two(u, working[0], working[1], v_max)
    best: Vec | None = None
    best_d = math.inf
    ux, uy, uz = u
    for subset in _subsets_with_last(len(working)):
        active = [working[i] for i in subset] if len(subset) > 1 else working[-1:]
        for cand in _candidates(u, active, v_max):
            dx, dy, dz = cand[0] - ux, cand[1] - uy, cand[2] - uz
            d = dx * dx + dy * dy + dz * dz
            if d < best_d and _feasible(cand, working, v_max, _FEAS_TOL):
                best, best_d = cand, d
    return best


def _project_feasible(u: Vec, rows: Sequence[Row], v_max: float) -> Vec | None:
    """Exact projection onto C, or None if C is empty.

    Working-set method: project onto the ball and the constraints met so far; add the most
    violated remaining constraint until none is violated. A projection onto a relaxation that
    satisfies every constraint is the projection onto C.
    """
    ux, uy, uz = u
    r2 = ux * ux + uy * uy + uz * uz
    vm2 = v_max * v_max
    if r2 > vm2:
        s = v_max / math.sqrt(r2)
        vx, vy, vz = ux * s, uy * s, uz * s
    else:
        vx, vy, vz = ux, uy, uz
    worst, worst_viol = -1, _FEAS_TOL
    for i, r in enumerate(rows):
        viol = r[0] * vx + r[1] * vy + r[2] * vz - r[3]
        if viol > worst_viol:
            worst, worst_viol = i, viol
    if worst < 0:
        return (vx, vy, vz)
    # fast path: the projection onto the one most violated plane is often already in C
    nx, ny, nz, b = rows[worst]
    t = nx * ux + ny * uy + nz * uz - b
    px, py, pz = ux - t * nx, uy - t * ny, uz - t * nz
    if t > 0.0 and px * px + py * py + pz * pz <= vm2:  # u itself violates the plane
        for r in rows:
            if r[0] * px + r[1] * py + r[2] * pz - r[3] > _FEAS_TOL:
                break
        else:
            return (px, py, pz)
    working: list[Row] = [rows[worst]]
    v = _project_working(u, working, v_max)
    while v is not None:
        worst, worst_viol = -1, _FEAS_TOL
        for i, r in enumerate(rows):
            viol = r[0] * v[0] + r[1] * v[1] + r[2] * v[2] - r[3]
            if viol > worst_viol:
                worst, worst_viol = i, viol
        if worst < 0:
            return v
        working.append(rows[worst])
        v = _project_working(u, working, v_max)
    return None


def project(u: npt.ArrayLike | Vec, rows: Sequence[Row], v_max: float) -> Vec:
    """Euclidean projection of u onto C = { |v| <= v_max, <v, n_j> <= b_j }.

    Where C is empty (inside d_sf on opposite sides), every bound is relaxed by the smallest
    common slack s >= 0 that makes the set non-empty, and u is projected onto that set: the
    velocity within v_max that least violates the worst constraint (it backs away from the
    nearer obstacle and balances between them). Never NaN, never an exception.
    """
    a = np.asarray(u, dtype=np.float64).reshape(3)
    return _project((float(a[0]), float(a[1]), float(a[2])), rows, v_max)


def _project(uu: Vec, rows: Sequence[Row], v_max: float) -> Vec:
    """project() for a tuple input (the tick's path)."""
    v = _project_feasible(uu, rows, v_max)
    if v is not None:
        return v
    lo, hi = 0.0, max(0.0, *(-r[3] for r in rows))  # with slack hi, v = 0 is feasible
    best: Vec = (0.0, 0.0, 0.0)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        relaxed = [(r[0], r[1], r[2], r[3] + mid) for r in rows]
        cand = _project_feasible(uu, relaxed, v_max)
        if cand is None:
            lo = mid
        else:
            hi, best = mid, cand
        if hi - lo < 1e-9:
            break
    if hi > 0.0 and best == (0.0, 0.0, 0.0):
        relaxed = [(r[0], r[1], r[2], r[3] + hi) for r in rows]
        best = _project_feasible(uu, relaxed, v_max) or best
    return best
