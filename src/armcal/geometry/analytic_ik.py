"""Closed-form inverse kinematics of the two 6R families armcal ships: all eight solutions at once.

* ``"spherical_wrist"`` — a shoulder with an offset (``a1``, ``d1``, ``α1 = ±90°``), two parallel
  axes (``α2 = 0``), an elbow offset (``a3``, ``d2 + d3`` lateral, ``α3 = ±90°``) and a spherical
  wrist (``a4 = a5 = d5 = 0``, ``α4, α5 = ±90°``): the Stäubli TX2 (``staubli_tx2_90l``), PUMA-,
  KUKA- and ABB-like arms. Solutions: 2 (shoulder, ``θ1``) × 2 (elbow, ``θ3``) × 2 (wrist, ``θ5``).
* ``"ur"`` — the Universal Robots layout (``α1 = ±90°``, ``α2 = α3 = 0``: axes 2, 3, 4 parallel;
  ``a4 = a5 = 0``, ``α4, α5 = ±90°``; offsets ``d1, a2, a3, d4, d5, d6``; Hawkins, "Analytic
  Inverse Kinematics for the Universal Robots UR-5/UR-10 Arms", 2013). Solutions: 2 (``θ1``) ×
  2 (``θ5 = ±acos``) × 2 (``θ3 = ±acos``).

Both are solved in the standard DH convention; a modified (Craig) table is first rewritten as the
same chain in standard form (:func:`modified_to_standard`, exact, Hayati ``β`` included). The
last link's constants (``d6, a6, α6, β6``) and the joint zero offsets (``θ = q + theta``) are
exact; so are ``a1, d1, a2, d2, a3, d3, d4`` (and ``d5`` of the UR). :func:`fit_structure`
accepts a table whose other twists and offsets lie within a tolerance of the ideal values — an
identified skeleton — and solves the nearest ideal structure; the caller polishes the solutions
on its own model (a few damped least-squares steps). Anything else gets None: no closed form.

Units: mm and rad, float64, NumPy; any leading batch shape ``(...)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from armcal.geometry.kinematics import axis_rotation, axis_translation

__all__ = ["STRUCTURES", "N_SOLUTIONS", "AnalyticArm", "modified_to_standard", "fit_structure", "analytic_ik"]

STRUCTURES = ("spherical_wrist", "ur")
N_SOLUTIONS = 8

_TOL_MM = 5.0  # an identified skeleton moves offsets by a millimetre at most; the polish absorbs a few
_TOL_RAD = math.radians(2.0)  # twists machined within a degree or so; farther, the polish may not find the branch
_EDGE = 1e-9  # cos / sin arguments this far past ±1 are the edge of the workspace (float noise)


# Snapped (row, column) entries of the standard-form table: column 0 a, 1 alpha, 2 d, 4 beta.
# "zero": the value must be 0; "right": ±π/2; rows and columns are 0-based.
_IDEAL = {
    "spherical_wrist": {"zero": [(1, 1), (3, 0), (4, 0), (4, 2)], "right": [(0, 1), (2, 1), (3, 1), (4, 1)]},
    "ur": {"zero": [(1, 1), (2, 1), (3, 0), (4, 0)], "right": [(0, 1), (3, 1), (4, 1)]},
}
_ANGLES = {1, 4}  # columns in rad


@dataclass(frozen=True)
class AnalyticArm:
    """A 6R arm in one of the :data:`STRUCTURES`, ready for :func:`analytic_ik`.

    Attributes:
        structure: ``"spherical_wrist"`` or ``"ur"``.
        dh: (6, 5) the ideal **standard**-DH table that is solved (mm / rad; columns a, alpha, d,
            theta, beta), the given table with its small deviations snapped to the ideal values.
        pre: (4, 4) the constant transform in front of the standard chain (identity for a standard
            table; ``Rx(α1)·Tx(a1)·Ry(β1)`` of a modified one), mm.
        deviation_mm, deviation_rad: the largest length / angle snapped (0 for an ideal table).
    """

    structure: str
    dh: np.ndarray
    pre: np.ndarray
    deviation_mm: float
    deviation_rad: float

    @cached_property
    def edge_mm(self) -> float:
        """How far (mm) the skeleton's workspace edge may lie from the ideal structure's: the
        snapped twists turn the arm's ~reach (rad × mm), the snapped offsets add (six links), × 2."""
        reach = float(np.sum(np.hypot(self.dh[:, 0], self.dh[:, 2])))
        return 2.0 * (self.deviation_rad * reach + 6.0 * self.deviation_mm)

    @cached_property
    def ends(self) -> tuple[np.ndarray, np.ndarray]:
        """``(pre⁻¹, last⁻¹)`` (4, 4): the constant frames :func:`analytic_ik` strips off a flange
        pose (``last = Tz(d6)·Tx(a6)·Rx(α6)·Ry(β6)``), computed once per arm."""
        dh = self.dh
        last = _trans(2, dh[5, 2]) @ _trans(0, dh[5, 0]) @ _rot(0, dh[5, 1]) @ _rot(1, dh[5, 4])
        return _inv(self.pre), _inv(last)

    @property
    def exact(self) -> bool:
        """The given table is the ideal structure itself (nothing snapped beyond float noise)."""
        return self.deviation_mm < 1e-9 and self.deviation_rad < 1e-12


_rot, _trans = axis_rotation, axis_translation


def modified_to_standard(dh) -> tuple[np.ndarray, np.ndarray]:
    """The same chain as a modified (Craig) DH table, written in standard DH.

    ``Π Rx(α_i)·Tx(a_i)·Ry(β_i)·Rz(θ_i)·Tz(d_i) = P · Π Rz(θ_i)·Tz(d_i)·Tx(a'_i)·Rx(α'_i)·Ry(β'_i)``
    with ``P = Rx(α_1)·Tx(a_1)·Ry(β_1)``, ``(a', α', β')_i = (a, α, β)_{i+1}`` and zeros for the
    last link (``Tx`` and ``Rx`` commute); ``d`` and ``theta`` stay on their joint.

    Args:
        dh: (n, 5) modified table (mm / rad), columns a, alpha, d, theta, beta.
    Returns:
        ``(dh_std (n, 5), P (4, 4))``.
    """
    dh = np.asarray(dh, dtype=np.float64)
    std = np.zeros_like(dh)
    std[:, 2:4] = dh[:, 2:4]
    std[:-1, [0, 1, 4]] = dh[1:, [0, 1, 4]]
    a, alpha, beta = dh[0, 0], dh[0, 1], dh[0, 4]
    return std, _rot(0, alpha) @ _trans(0, a) @ _rot(1, beta)


def fit_structure(dh, convention: str = "standard", tol_mm: float = _TOL_MM, tol_rad: float = _TOL_RAD) -> AnalyticArm | None:
    """The closed-form structure a DH table fits, or None.

    Args:
        dh: (6, 5) kinematic table (mm / rad), columns a, alpha, d, theta, beta (a tensor or array).
        convention: ``"standard"`` or ``"modified"``.
        tol_mm, tol_rad: the largest deviation from the ideal structure accepted: lengths that
            must be 0 (mm), twists that must be 0 or ±90° and the Hayati ``β`` of links 1–5 (rad).
    Returns:
        :class:`AnalyticArm` (the nearest ideal structure) or None when no structure fits
        (another joint count, another layout, or deviations beyond the tolerances).
    """
    if convention not in ("standard", "modified"):
        raise ValueError(f"unknown DH convention {convention!r}: expected standard or modified")
    table = np.array(dh.detach().cpu().numpy() if hasattr(dh, "detach") else dh, dtype=np.float64)
    if table.shape != (6, 5) or not np.all(np.isfinite(table)):
        return None
    std, pre = (table, np.eye(4)) if convention == "standard" else modified_to_standard(table)
    for structure, rule in _IDEAL.items():
        ideal = std.copy()
        ideal[:5, 4] = 0.0  # no Hayati β on links 1–5 in the ideal structure
        for r, c in rule["zero"]:
            ideal[r, c] = 0.0
        for r, c in rule["right"]:
            ideal[r, c] = math.copysign(math.pi / 2, std[r, c])
        dev = np.abs(std - ideal)
        dev_rad = float(max(dev[:, 1].max(), dev[:, 4].max()))
        dev_mm = float(max(dev[:, 0].max(), dev[:, 2].max()))
        if dev_rad <= tol_rad and dev_mm <= tol_mm and _proper(structure, ideal):
            return AnalyticArm(structure, ideal, pre, dev_mm, dev_rad)
    return None


def _proper(structure: str, dh: np.ndarray) -> bool:
    """The links the closed form divides by are not degenerate (mm)."""
    if structure == "spherical_wrist":
        return abs(dh[1, 0]) > 1e-6 and math.hypot(dh[2, 0], dh[3, 2]) > 1e-6
    return abs(dh[1, 0]) > 1e-6 and abs(dh[2, 0]) > 1e-6


# ----------------------------------------------------------------------------------------------
# Pieces of the closed form (NumPy, batched over leading dimensions)


def _link(theta: np.ndarray, a: float, alpha: float, d: float) -> np.ndarray:
    """(..., 4, 4) standard DH link ``Rz(θ)·Tz(d)·Tx(a)·Rx(α)`` (mm / rad). A few links (one
    target's eight solutions): ``cos θ·A + sin θ·B + C`` with the kept constant parts of (a, α, d)
    (:func:`_link_parts`; three operations where the entries cost fourteen); many: entry by entry
    (less memory traffic than three full products). The same numbers either way."""
    ct, st = np.cos(theta), np.sin(theta)
    if ct.size <= _FEW_LINKS:
        A, B, C = _link_parts(float(a), float(alpha), float(d))
        return ct[..., None, None] * A + st[..., None, None] * B + C
    ca, sa = math.cos(alpha), math.sin(alpha)
    T = np.zeros(theta.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


_FEW_LINKS = 256  # links per call up to which the kept parts are faster


@lru_cache(maxsize=256)
def _link_parts(a: float, alpha: float, d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (4, 4) cos, sin and constant parts of :func:`_link` (a few links per arm: kept)."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    A, B, C = np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4))
    A[0, 0], A[0, 3], A[1, 1], A[1, 2] = 1.0, a, ca, -sa
    B[0, 1], B[0, 2], B[1, 0], B[1, 3] = -ca, sa, 1.0, a
    C[2, 1], C[2, 2], C[2, 3], C[3, 3] = sa, ca, d, 1.0
    for M in (A, B, C):
        M.flags.writeable = False
    return A, B, C


def _inv(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) inverse of rigid transforms."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _reflect(x: np.ndarray) -> np.ndarray:
    """``x`` with the part past ±1 folded back inside: ``±(2 − |x|)`` where ``|x| > 1``, so the two
    branches of a solution just out of reach start on either side of the edge, as far from it as
    the point lies beyond (float noise for an ideal arm, a little more for a near-ideal one)."""
    ax = np.abs(x)
    past = ax > 1.0
    if not past.any():  # the common case: nothing to fold (np.clip alone costs more than the rest)
        return x
    return np.where(past, np.sign(x) * np.clip(2.0 - ax, -1.0, 1.0), x)


def _acos_pair(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(±acos c)`` stacked on a new last axis (..., 2) (past ±1: :func:`_reflect`) and whether
    ``|c| ≤ 1`` within float noise."""
    a = np.arccos(_reflect(c))
    return _pair(a, -a), np.abs(c) <= 1.0 + _EDGE


def _pair(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.stack([a, b], axis=-1)`` for two arrays of one shape, without np.stack's Python overhead."""
    out = np.empty(np.shape(a) + (2,))
    out[..., 0], out[..., 1] = a, b
    return out


def _shoulder(p: np.ndarray, s1: float, lateral: float, edge_mm: float):
    """The two ``θ1`` (..., 2) that put the point ``p`` (..., 3) at ``lateral`` (mm) along the
    axis of joint 2 (frame 1's z: ``−s1·(−sin θ1·px + cos θ1·py)``); whether they exist with the
    point up to ``edge_mm`` inside the cylinder ``ρ = |lateral|`` round axis 1, and strictly."""
    rho = np.hypot(p[..., 0], p[..., 1])
    strict = rho >= abs(lateral) * (1.0 - _EDGE)
    k = np.arcsin(_reflect(s1 * lateral / np.where(rho > 0, rho, 1.0)))
    psi = np.arctan2(p[..., 1], p[..., 0])
    return _pair(psi + k, psi + math.pi - k), strict | (rho >= abs(lateral) - edge_mm), strict


def _two_link(x: np.ndarray, y: np.ndarray, a2: float, link: tuple[float, float], edge_mm: float):
    """Planar two-link ``(x, y) = Rz(θ2)·[(a2, 0) + Rz(θ3)·link]`` (mm): ``(θ2, θ3, ok, strict)``,
    the two elbow solutions on a new last axis (..., 2); ``ok``: the point lies within
    ``edge_mm`` of the annulus the two links reach, ``strict``: inside it."""
    L = math.hypot(*link)
    phi = math.atan2(link[1], link[0])
    r = np.hypot(x, y)
    e, strict = _acos_pair((r * r - a2 * a2 - L * L) / (2.0 * a2 * L))  # θ3 + φ
    ok = strict | ((r <= abs(a2) + L + edge_mm) & (r >= abs(abs(a2) - L) - edge_mm))
    theta3 = e - phi
    theta2 = np.arctan2(y, x)[..., None] - np.arctan2(L * np.sin(e), a2 + L * np.cos(e))
    return theta2, theta3, ok[..., None] & _TWO, strict[..., None] & _TWO


_TWO = np.ones(2, dtype=bool)  # broadcasts a flag over a pair of branches


def _in_frame1(v: np.ndarray, theta1: np.ndarray, dh: np.ndarray, point: bool) -> np.ndarray:
    """(..., 3) a base-frame point (``point``) or direction ``v`` (..., 3) in frame 1 (mm)."""
    c, s = np.cos(theta1), np.sin(theta1)
    a1, alpha1, d1 = dh[0, 0], dh[0, 1], dh[0, 2]
    u0 = c * v[..., 0] + s * v[..., 1] - (a1 if point else 0.0)
    u1 = -s * v[..., 0] + c * v[..., 1]
    u2 = v[..., 2] - (d1 if point else 0.0)
    ca, sa = math.cos(alpha1), math.sin(alpha1)
    out = np.empty(np.shape(u0) + (3,))
    out[..., 0], out[..., 1], out[..., 2] = u0, ca * u1 + sa * u2, -sa * u1 + ca * u2
    return out


def _wrist(M: np.ndarray, alpha4: float, alpha5: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Rz(θ4)·Rx(α4)·Rz(θ5)·Rx(α5)·Rz(θ6) = M`` (..., 3, 3) with ``α4, α5 = ±π/2``: ``(θ4, θ5, θ6)``,
    the two wrist solutions on a new last axis (..., 2); on the singularity (``sin θ5 = 0``) θ4 = 0."""
    s4, s5 = math.copysign(1.0, alpha4), math.copysign(1.0, alpha5)
    t5, _ = _acos_pair(-s4 * s5 * M[..., 2, 2])  # a direction cosine: never past ±1 but by float noise  # M[:, 2] = (s5 sθ5 cθ4, s5 sθ5 sθ4, −s4 s5 cθ5)
    sin5 = np.sin(t5)
    sgn = np.where(sin5 >= 0, 1.0, -1.0) * s5
    singular = np.abs(sin5) < 1e-12
    t4 = np.where(singular, 0.0, np.arctan2(sgn * M[..., 1, 2, None], sgn * M[..., 0, 2, None]))
    A = _link(t4, 0.0, alpha4, 0.0)[..., :3, :3] @ _link(t5, 0.0, alpha5, 0.0)[..., :3, :3]
    X = np.swapaxes(A, -1, -2) @ M[..., None, :, :]  # Rz(θ6)
    return t4, t5, np.arctan2(X[..., 1, 0], X[..., 0, 0])


def _spherical(W: np.ndarray, dh: np.ndarray, edge_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total joint angles θ (..., 8, 6) and validity (..., 8) of a spherical-wrist arm for
    ``W = T_05·Rz(θ6)`` (..., 4, 4) — within ``edge_mm`` of the workspace, and strictly; order
    shoulder × elbow × wrist."""
    s1, s3 = math.copysign(1.0, dh[0, 1]), math.copysign(1.0, dh[2, 1])
    p = W[..., :3, 3]  # the wrist centre: origin of frames 4 and 5
    t1, ok1, st1 = _shoulder(p, s1, dh[1, 2] + dh[2, 2], edge_mm)
    p1 = _in_frame1(p[..., None, :], t1, dh, point=True)  # (..., 2, 3)
    t2, t3, ok3, st3 = _two_link(p1[..., 0], p1[..., 1], dh[1, 0], (dh[2, 0], -s3 * dh[3, 2]), edge_mm)  # (..., 2, 2)
    t1b = t1[..., None]  # (..., 2, 1): broadcast over the elbow
    R03 = (_link(t1b, *dh[0, [0, 1, 2]]) @ _link(t2, *dh[1, [0, 1, 2]]) @ _link(t3, *dh[2, [0, 1, 2]]))[..., :3, :3]
    M = np.swapaxes(R03, -1, -2) @ W[..., None, None, :3, :3]
    t4, t5, t6 = _wrist(M, dh[3, 1], dh[4, 1])  # (..., 2, 2, 2)
    theta = np.empty(t4.shape + (6,))
    theta[..., 0], theta[..., 1], theta[..., 2] = t1b[..., None], t2[..., None], t3[..., None]  # broadcast over the wrist
    theta[..., 3], theta[..., 4], theta[..., 5] = t4, t5, t6
    ok = ok1[..., None, None, None] & ok3[..., None] & _TWO  # (..., 2, 2, 2)
    strict = st1[..., None, None, None] & st3[..., None] & _TWO
    return theta.reshape(theta.shape[:-4] + (8, 6)), ok.reshape(ok.shape[:-3] + (8,)), strict.reshape(ok.shape[:-3] + (8,))


def _ur(W: np.ndarray, dh: np.ndarray, edge_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total joint angles θ (..., 8, 6) and validity (..., 8) of a UR-type arm for
    ``W = T_05·Rz(θ6)`` (..., 4, 4) — within ``edge_mm`` of the workspace, and strictly; order
    θ1 × θ5 × θ3 (Hawkins 2013)."""
    s4, s5 = math.copysign(1.0, dh[3, 1]), math.copysign(1.0, dh[4, 1])
    p = W[..., :3, 3]  # origin of frame 5 (p05)
    t1, ok1, st1 = _shoulder(p, math.copysign(1.0, dh[0, 1]), dh[1, 2] + dh[2, 2] + dh[3, 2], edge_mm)
    axes = _in_frame1(np.swapaxes(W[..., None, :3, :3], -1, -2), t1[..., None], dh, point=False)  # (..., 2, 3 axes, 3)
    # along joint 2's axis: z5 → −s4·s5·cos θ5; x6, y6 → s4·sin θ5·(cos θ6, −sin θ6)
    t5, ok5 = _acos_pair(-s4 * s5 * axes[..., 2, 2])  # (..., 2, 2); a direction cosine
    sin5 = np.sin(t5)
    sgn = np.where(sin5 >= 0, 1.0, -1.0) * s4
    t6 = np.where(np.abs(sin5) < 1e-12, 0.0, np.arctan2(-sgn * axes[..., 1, None, 2], sgn * axes[..., 0, None, 2]))
    t1b = np.broadcast_to(t1[..., None], t5.shape)
    W_b = W[..., None, None, :, :]
    T05 = W_b @ _link(-t6, 0.0, 0.0, 0.0)
    T04 = T05 @ _inv(_link(t5, dh[4, 0], dh[4, 1], dh[4, 2]))
    T14 = _inv(_link(t1b, *dh[0, [0, 1, 2]])) @ T04
    t234 = np.arctan2(T14[..., 1, 0], T14[..., 0, 0])
    t2, t3, ok3, st3 = _two_link(T14[..., 0, 3], T14[..., 1, 3], dh[1, 0], (dh[2, 0], 0.0), edge_mm)  # (..., 2, 2, 2)
    t4 = t234[..., None] - t2 - t3
    ex = lambda t: np.broadcast_to(t[..., None], t2.shape)  # noqa: E731
    theta = np.stack([ex(t1b), t2, t3, t4, ex(t5), ex(t6)], axis=-1)
    ok = ok1[..., None, None, None] & ok5[..., None, None] & ok3
    strict = st1[..., None, None, None] & ok5[..., None, None] & st3
    return theta.reshape(theta.shape[:-4] + (8, 6)), ok.reshape(ok.shape[:-3] + (8,)), strict.reshape(ok.shape[:-3] + (8,))


def analytic_ik(arm: AnalyticArm, T_base_flange, edge_mm: float = 0.0, return_edge: bool = False):
    """All eight closed-form joint solutions of flange poses, batched.

    Args:
        arm: the structure (:func:`fit_structure`).
        T_base_flange: (..., 4, 4) desired ``T_base_flange`` (mm): the pose of the last DH frame in
            the frame 0 of the given table (a tool: multiply by ``T_flange_target⁻¹`` first).
        edge_mm: how far (mm) a wrist point may lie outside the ideal structure's workspace (the
            cylinder round axis 1, the annulus the arm reaches) and its solutions still count,
            their two branches started just inside, on either side of the edge. 0 (default):
            float noise only. A skeleton near the ideal structure reaches a little farther or
            less far (:attr:`AnalyticArm.edge_mm`); its caller's polish decides.
        return_edge: also return which solutions exist only thanks to ``edge_mm``.
    Returns:
        ``(q, valid)`` (and ``near_edge`` with ``return_edge``): (..., 8, 6) joint angles (rad,
        controller values ``θ − theta``, wrapped into (−π, π]; NaN where a solution does not
        exist), (..., 8) whether it exists and (..., 8) whether it lies past the strict edge. The
        order is shoulder × elbow × wrist for ``"spherical_wrist"`` and θ1 × θ5 × θ3 for ``"ur"``;
        at the edge of the workspace two solutions coincide, at a wrist singularity ``θ4`` is 0.
    """
    T = np.asarray(T_base_flange, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"analytic_ik: expected (..., 4, 4) flange poses in mm, found shape {T.shape}")
    dh = arm.dh
    pre_inv, last_inv = arm.ends
    W = pre_inv @ T @ last_inv  # T_05 · Rz(θ6) of the standard chain
    theta, ok, strict = (_spherical if arm.structure == "spherical_wrist" else _ur)(W, dh, float(edge_mm))
    q = theta - dh[:, 3]
    q = q - 2.0 * math.pi * np.ceil((q - math.pi) / (2.0 * math.pi))
    ok = ok & np.isfinite(q).all(axis=-1)
    q = np.where(ok[..., None], q, np.nan)
    return (q, ok, ok & ~strict) if return_edge else (q, ok)
