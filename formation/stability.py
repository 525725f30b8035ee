"""The delayed, sampled closed loop linearised at the target; noise and compass-error predictions.

Pure numpy/scipy (no networking): the theory the robustness sweeps (``formation sweep``) are
checked against.

**Delayed loop.** Under the reference semantics (:mod:`formation.reference`) agent ``i`` at tick
``k`` measures ``z_ij = p_j(k - tau) - p_i(k)`` (its own position is current, the neighbour's is
``tau`` ticks old) and moves by ``dt`` times the world-frame field ``v_i = sum_j M_ij(z_ij)``
(frames of non-orientation agents cancel, Lemma 2). With ``e = |z|^2 - d^2`` the law's
derivative with respect to ``z_ij`` is ``M_ij = k_s (2 z z^T + e I) + k_o [ij oriented] I``; at a
target ``e = 0``, so, with ``x = p - p*``::

    x(k+1) = x(k) - dt (A x(k) + B x(k - tau))
    A_ii = sum_j M_ij   (own position, current)        B_ij = -M_ij   (neighbour, delayed)

and ``A + B = F = 2 k_s R^T R + k_o (L_o kron I_d)`` (:func:`formation.theory.linearisation`).
The state ``X(k) = (x(k), x(k-1), ..., x(k-tau))`` evolves by the companion matrix ``C`` of size
``(tau+1) d n``. Every trivial motion ``w`` of the target (translations; with no orientation
control also rotations) has ``F w = 0``, so the stacked ``(w, w, ..., w)`` is a fixed point:
``C`` has the eigenvalue exactly 1 on that subspace ``W``. ``W`` is invariant, so in an
orthonormal basis ``(Q_w, Q_c)`` ``C`` is block triangular and the non-trivial spectrum is that of
``C_22 = Q_c^T C Q_c`` (the quotient map; nothing is dropped by a numerical threshold). The loop is
locally stable iff ``rho(C_22) < 1``, and its slowest mode decays at ``-ln(rho) / dt`` (1/s).
``C`` depends on ``dt`` and the gains only through ``dt * gain``: scaling both gains by ``s`` is
the same as scaling ``dt`` by ``s`` (:func:`critical_scale`).

**Noise.** White Gaussian noise ``w_ij(k) ~ N(0, sigma^2 I)`` on every measurement (any frame:
it is isotropic) enters ``x(k+1)`` as ``dt sum_j M_ij w_ij``. The stationary covariance of the
quotient state solves a discrete Lyapunov equation; distance errors ``(z_k / d_k)^T (x_j - x_i)``
do not see trivial motions, so the stationary RMS distance error is ``sigma`` times a constant
(:func:`noise_gain`), the linear-response slope.

**Compass error.** An orientation agent whose frame is ``R_i != I`` (``allow_misaligned``) turns
its orientation term into ``k_o (z_ij - R_i v_ij)``: the desired vectors rotate. If all
orientation agents are rotated by the same ``R``, the rotated target ``R (p* - c) + c`` meets
every constraint exactly, so the formation rotates by exactly that angle. Otherwise the terms
conflict; the shape terms sum to zero, so the centroid moves with the mean of the orientation
terms and the loop settles to a *relative equilibrium*: all agents move with the same velocity
``c``. :func:`misaligned_equilibrium` solves ``v_i(p, c) = c`` (with the delayed neighbour
positions ``p_j - tau dt c``) by Newton's method; :func:`linear_misalignment` is its first order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.kinematics import local_to_world
from formation.model import FormationModel
from formation.rigidity import edge_vectors, trivial_motions
from formation.sensing import measure

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class DelayedLoop:
    """The linearised delayed loop ``x(k+1) = x(k) - dt (A x(k) + B x(k - tau))``.

    ``A`` (dn, dn) block diagonal (own positions), ``B`` (dn, dn) neighbour coupling, both in 1/s,
    blocks agent-major like :func:`formation.rigidity.rigidity_matrix`. ``trivial`` (dn, r) is an
    orthonormal basis of the trivial motions (``F w = 0``); ``distance_map`` (m, dn) maps ``x`` to
    first-order distance errors (m); ``noise_input`` (dn, dn) is ``sum_j M_ij M_ij^T`` per agent,
    the covariance (per unit ``sigma^2``, 1/s^2) of the noise-driven velocity.
    """

    A: FloatArray
    B: FloatArray
    trivial: FloatArray
    distance_map: FloatArray
    noise_input: FloatArray

    @property
    def F(self) -> FloatArray:
        """``A + B``: the undelayed linearisation (equals :func:`formation.theory.linearisation`)."""
        out: FloatArray = self.A + self.B
        return out

    @property
    def size(self) -> int:
        """``d n``, the size of one delayed state block."""
        return int(self.A.shape[0])

    def scaled(self, factor: float) -> DelayedLoop:
        """The loop with both gains multiplied by ``factor``."""
        return DelayedLoop(factor * self.A, factor * self.B, self.trivial, self.distance_map,
                           factor**2 * self.noise_input)


def delayed_loop(
    target: FloatArray, edges: IntArray, orient_edges: IntArray,
    shape_gain: float = 1.0, orientation_gain: float = 1.0,
) -> DelayedLoop:
    """Linearise the delayed loop at ``target`` (n, d); ``edges`` (m, 2), ``orient_edges`` (mo, 2).

    Each undirected edge couples both agents with the same ``M = 2 k_s z z^T (+ k_o I)``.
    """
    n, d = target.shape
    A = np.zeros((n, d, n, d))
    B = np.zeros((n, d, n, d))
    noise = np.zeros((n, d, n, d))
    blocks: dict[tuple[int, int], FloatArray] = {}
    for i, j in edges:
        z = target[j] - target[i]
        blocks[(int(i), int(j))] = 2.0 * shape_gain * np.outer(z, z)
    for i, j in orient_edges:
        key = (int(i), int(j)) if (int(i), int(j)) in blocks else (int(j), int(i))
        blocks[key] = blocks[key] + orientation_gain * np.eye(d)
    for (i, j), M in blocks.items():
        for a, b in ((i, j), (j, i)):
            A[a, :, a, :] += M
            B[a, :, b, :] -= M
            noise[a, :, a, :] += M @ M.T
    oriented = orient_edges.shape[0] > 0
    basis = trivial_motions(target)
    if oriented:
        basis = basis[:d]  # orientation control fixes rotations: only translations remain trivial
    q, _ = np.linalg.qr(basis.T)
    z = edge_vectors(target, edges)
    lengths = np.linalg.norm(z, axis=1)
    D = np.zeros((edges.shape[0], n, d))
    D[np.arange(edges.shape[0]), edges[:, 0]] = -z / lengths[:, None]
    D[np.arange(edges.shape[0]), edges[:, 1]] = z / lengths[:, None]
    return DelayedLoop(A.reshape(n * d, n * d), B.reshape(n * d, n * d), q,
                       D.reshape(edges.shape[0], n * d), noise.reshape(n * d, n * d))


def model_loop(model: FormationModel, target: FloatArray) -> DelayedLoop:
    """:func:`delayed_loop` with the gains of ``model.spec.control``."""
    c = model.spec.control
    return delayed_loop(target, model.edges, model.orient_edges, c.shape_gain, c.orientation_gain)


#: A robot model linearised at rest and sampled, per coordinate (``Dynamics.sampled_plant``):
#: ``y(k+1) = Phi y(k) + Gamma u(k)`` with ``y = (position, ...)``, ``Phi`` (q, q), ``Gamma`` (q, 1).
#: ``None`` is the single integrator, ``x(k+1) = x(k) + dt u(k)``.
Plant = tuple[FloatArray, FloatArray] | None


def companion(loop: DelayedLoop, dt: float, delay: int, plant: Plant = None) -> FloatArray:
    """The companion matrix ``C`` of the delayed loop at period ``dt`` (s).

    ``X(k+1) = C X(k)`` with ``X(k) = (x(k), x(k-1), ..., x(k-delay))`` ((delay+1) dn) for the
    single integrator. Under a ``plant`` of q states per coordinate, ``X(k) = (y(k), x(k-1), ...,
    x(k-delay))`` ((q + delay) dn; ``y = (x, v, ...)`` blocks of dn, ``x`` first) with the law's
    linearised velocity ``u(k) = -(A x(k) + B x(k - delay))`` as the plant's input.
    """
    N = loop.size
    if plant is not None:
        return _plant_companion(loop, delay, plant)
    if delay == 0:
        out: FloatArray = np.eye(N) - dt * loop.F
        return out
    size = (delay + 1) * N
    C = np.zeros((size, size))
    C[:N, :N] = np.eye(N) - dt * loop.A
    C[:N, delay * N:] = -dt * loop.B
    C[N:, :-N] = np.eye(delay * N)
    return C


def _plant_companion(loop: DelayedLoop, delay: int, plant: tuple[FloatArray, FloatArray]) -> FloatArray:
    phi, gamma = plant
    N, q = loop.size, phi.shape[0]
    top = q * N
    C = np.zeros((top + delay * N, top + delay * N))
    C[:top, :top] = np.kron(phi, np.eye(N))
    G = np.kron(gamma, np.eye(N))  # (q N, N): the input u enters every state block
    if delay == 0:
        C[:top, :N] -= G @ loop.F
        return C
    C[:top, :N] -= G @ loop.A
    C[:top, top + (delay - 1) * N:] -= G @ loop.B  # x(k - delay), the last history block
    C[top:top + N, :N] = np.eye(N)  # x(k) becomes the history's first block
    C[top + N:, top:top + (delay - 1) * N] = np.eye((delay - 1) * N)
    return C


def _quotient_basis(loop: DelayedLoop, delay: int, plant: Plant = None) -> tuple[FloatArray, FloatArray]:
    """Orthonormal ``(Q_w, Q_c)`` of the stacked trivial motions ``W`` and its complement
    (``(w, 0, ..., 0, w, ..., w)`` under a plant: the trivial motion at rest)."""
    w = loop.trivial
    if plant is None:
        stacked = np.tile(w, (delay + 1, 1))  # ((delay+1) dn, r), columns (w, w, ..., w)
    else:
        at_rest = np.zeros(((plant[0].shape[0] - 1) * loop.size, w.shape[1]))  # velocities etc. zero
        stacked = np.vstack([w, at_rest, *([w] * delay)])
    q, _ = np.linalg.qr(stacked, mode="complete")
    r = w.shape[1]
    return q[:, :r], q[:, r:]


def delayed_eigenvalues(loop: DelayedLoop, dt: float, delay: int, plant: Plant = None) -> ComplexArray:
    """The non-trivial eigenvalues of the companion matrix (the quotient by ``W``).

    The ``r`` trivial eigenvalues (exactly 1) are removed by the change of basis, not by a
    threshold, so a slow non-trivial mode near 1 is never mistaken for a trivial one.
    """
    C = companion(loop, dt, delay, plant)
    _, qc = _quotient_basis(loop, delay, plant)
    out: ComplexArray = np.linalg.eigvals(qc.T @ C @ qc).astype(np.complex128)
    return out


def spectral_radius(loop: DelayedLoop, dt: float, delay: int, plant: Plant = None) -> float:
    """``rho`` of the non-trivial modes: the loop is locally stable iff ``rho < 1``."""
    return float(np.max(np.abs(delayed_eigenvalues(loop, dt, delay, plant))))


def decay_rate(rho: float, dt: float) -> float:
    """``-ln(rho) / dt`` (1/s): the slowest mode's exponential rate; ``<= 0`` means unstable."""
    return -math.log(rho) / dt if rho > 0 else math.inf


def critical_delay(loop: DelayedLoop, dt: float, max_delay: int) -> int | None:
    """The smallest delay (ticks) ``<= max_delay`` at which ``rho >= 1``, or ``None``."""
    for delay in range(max_delay + 1):
        if spectral_radius(loop, dt, delay) >= 1.0:
            return delay
    return None


def flip_scales(loop: DelayedLoop, dt: float) -> tuple[float, float]:
    """Gain factors at which a period-2 mode (eigenvalue -1) becomes marginal: (even, odd delays).

    At ``l = -1`` the characteristic equation ``l^tau (l I - I + dt A) + dt B = 0`` reads
    ``dt (A + B) = 2 I`` for even ``tau`` and ``dt (A - B) = 2 I`` for odd ``tau``, so the factors
    are ``2 / (dt lambda_max(F))`` (the undelayed bound, ``dt_max / dt``) and
    ``2 / (dt lambda_max(A - B))``. Other crossings (complex eigenvalues) can come first.
    """
    even = 2.0 / (dt * float(np.linalg.eigvalsh(loop.A + loop.B).max()))
    odd = 2.0 / (dt * float(np.linalg.eigvalsh(loop.A - loop.B).max()))
    return even, odd


def critical_scale(loop: DelayedLoop, dt: float, delay: int, rel_tol: float = 1e-7) -> float:
    """The gain factor ``s`` at which the loop with gains ``s * k`` is marginal (``rho = 1``).

    Equivalently the loop is marginal at period ``s * dt`` (only ``dt * gain`` enters ``C``).
    The search brackets the boundary around the period-2 bounds of :func:`flip_scales` (or, if
    that bracket does not hold, by doubling or halving from ``s = 1``) and bisects to ``rel_tol``;
    it returns the boundary of the stable interval found below the unstable end.
    """
    def unstable(s: float) -> bool:
        return spectral_radius(loop, s * dt, delay) >= 1.0

    even, odd = flip_scales(loop, dt)
    lo, hi = 0.98 * min(even, odd), 1.001 * max(even, odd)
    if unstable(lo) or not unstable(hi):
        lo = hi = 1.0
        if unstable(1.0):
            while unstable(lo):
                lo /= 2.0
                if lo < 1e-9:
                    raise ValueError("the delayed loop is unstable even at vanishing gain")
            hi = 2.0 * lo
        else:
            while not unstable(hi):
                hi *= 2.0
                if hi > 1e9:
                    return math.inf
            lo = hi / 2.0
    while hi - lo > rel_tol * hi:  # lo stable, hi unstable
        mid = 0.5 * (lo + hi)
        if unstable(mid):
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def _stationary(loop: DelayedLoop, dt: float, delay: int,
                plant: Plant = None) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """The noise-driven loop on the quotient of the trivial motions: its transition ``C22``, the
    stationary covariance ``P`` of its state per unit ``sigma^2`` and the map of the state to the
    distance errors (see :func:`noise_gain`); None if the loop is not stable."""
    from scipy.linalg import solve_discrete_lyapunov  # (a sweep's worker that only simulates never needs scipy)

    N = loop.size
    C = companion(loop, dt, delay, plant)
    _, qc = _quotient_basis(loop, delay, plant)
    C22 = qc.T @ C @ qc
    if np.max(np.abs(np.linalg.eigvals(C22))) >= 1.0:
        return None
    q_in = np.zeros(C.shape)
    if plant is None:
        q_in[:N, :N] = dt**2 * loop.noise_input
    else:
        G = np.kron(plant[1], np.eye(N))
        q_in[:G.shape[0], :G.shape[0]] = G @ loop.noise_input @ G.T
    P = solve_discrete_lyapunov(C22, qc.T @ q_in @ qc)
    out_map = loop.distance_map @ qc[:N]  # distance errors of the current positions x(k)
    return C22, np.asarray(P, dtype=np.float64), out_map


def noise_gain(loop: DelayedLoop, dt: float, delay: int, plant: Plant = None) -> float:
    """Stationary RMS distance error (m) per unit noise std-dev ``sigma`` (m), linear response.

    ``sqrt(trace(D P D^T) / m)`` with ``P`` the stationary covariance of ``x(k)`` driven by
    ``dt sum_j M_ij w_ij`` (trivial motions, a random walk of the centroid, do not enter ``D``);
    under a ``plant`` the noise enters its input ``u`` (``Gamma sum_j M_ij w_ij``). ``inf`` if the
    loop is not stable.
    """
    found = _stationary(loop, dt, delay, plant)
    if found is None:
        return math.inf
    _, P, out_map = found
    m = loop.distance_map.shape[0]
    return float(np.sqrt(max(float(np.trace(out_map @ P @ out_map.T)), 0.0) / m))


def noise_spread(loop: DelayedLoop, dt: float, delay: int, samples: int, plant: Plant = None) -> tuple[float, float]:
    """The spread over seeds of a run's measured RMS distance error, linear response.

    A run measures ``Q = (1 / (W m)) sum_k |y(k)|^2`` over ``W = samples`` consecutive ticks of
    the stationary distance errors ``y = D x`` (m edges). ``y`` is Gaussian with lag covariances
    ``S_j = D C^j P D^T``, so ``E Q = trace(S_0) / m`` and ``Var Q = 2 / (W m)^2 sum_{k,l}
    trace(S_{k-l} S_{k-l}^T)``. Returns ``(sqrt(E Q) / sigma, std(Q) / E Q)``: the RMS per unit
    noise (:func:`noise_gain`) and the relative spread of the mean square (independent of
    ``sigma``); ``(inf, nan)`` if the loop is not stable.
    """
    found = _stationary(loop, dt, delay, plant)
    if found is None:
        return math.inf, math.nan
    C22, P, D = found
    m = loop.distance_map.shape[0]
    S0 = D @ P @ D.T
    mean_sq = float(np.trace(S0)) / m
    if mean_sq <= 0.0:
        return 0.0, math.nan
    total = samples * float(np.sum(S0 * S0))
    M = P
    first = float(np.sum(S0 * S0))
    for j in range(1, samples):
        M = C22 @ M
        Sj = D @ M @ D.T
        term = float(np.sum(Sj * Sj))
        total += 2.0 * (samples - j) * term
        if term < 1e-16 * first:  # the correlations have died out
            break
    var_q = 2.0 * total / (samples * m) ** 2
    return float(np.sqrt(mean_sq)), float(np.sqrt(var_q) / mean_sq)


# --------------------------------------------------------------------------- compass error


def world_field(model: FormationModel, positions: FloatArray, lag: FloatArray | None = None) -> FloatArray:
    """The world-frame velocities (n, d) the agents command at ``positions`` (n, d), no noise.

    The spec's law is evaluated as the agents evaluate it (local frame, batched form of
    :mod:`formation.law`) and rotated to the world by each agent's frame, so a misaligned
    compass agent's desired vectors rotate with it. ``lag`` (d,): neighbour positions are read as
    ``p_j - lag`` (the delayed reading of a formation moving at constant velocity ``c``:
    ``lag = tau dt c``). No speed limit (near an equilibrium speeds are small). A law with
    exchanged state is evaluated at its initial exchange (it has no static field).
    """
    readings = positions[model.slot_index]
    if lag is not None:
        readings = readings - lag
    z = np.where(model.slot_valid[..., None], measure(model.frames, positions, readings, 0.0 * readings), 0.0)
    law = model.law
    neighbours = np.zeros(model.slot_index.shape + (law.exchange_width,))
    u, _ = law.command(z, law.initial, neighbours)
    return local_to_world(model.frames, u)


def _field_jacobian(model: FormationModel, positions: FloatArray, lag: FloatArray | None) -> FloatArray:
    """``d v / d p`` (dn, dn) of :func:`world_field` under the paper's law: ``dv_i/dp_j = M_ij``,
    ``dv_i/dp_i = -sum_j M_ij``."""
    n, d = positions.shape
    c = model.spec.control
    J = np.zeros((n, d, n, d))
    for i in range(n):
        for s in np.flatnonzero(model.slot_valid[i]):
            j = int(model.slot_index[i, s])
            z = positions[j] - positions[i] - (0.0 if lag is None else lag)
            e = float(z @ z) - float(model.slot_distance_sq[i, s])
            M = c.shape_gain * (2.0 * np.outer(z, z) + e * np.eye(d))
            if model.slot_oriented[i, s]:
                M = M + c.orientation_gain * np.eye(d)
            J[i, :, j, :] += M
            J[i, :, i, :] -= M
    return J.reshape(n * d, n * d)


@dataclass(frozen=True)
class RelativeEquilibrium:
    """``positions`` (n, d) with centroid that of the target, common ``velocity`` (d,) m/s.

    ``residual`` is ``max |v_i - velocity|`` (m/s) at the solution; ``iterations`` Newton steps.
    """

    positions: FloatArray
    velocity: FloatArray
    residual: float
    iterations: int


def misaligned_equilibrium(
    model: FormationModel, target: FloatArray, delay: int = 0, dt: float | None = None,
    tol: float = 1e-13, max_iterations: int = 50,
) -> RelativeEquilibrium:
    """The relative equilibrium of the loop with ``model.frames`` (misaligned agents included).

    Solves ``v_i(p, c) = c`` for all ``i`` and ``mean(p) = mean(target)`` by Newton's method from
    ``target`` (n, d), the aligned target. With ``delay`` ticks of period ``dt`` (default the
    spec's) the neighbour readings lag by ``delay dt c``. Raises :class:`ArithmeticError` if
    Newton does not converge.
    """
    n, d = target.shape
    step = model.spec.run.dt if dt is None else dt
    lag_per_velocity = delay * step
    centroid = target.mean(axis=0)
    p = target.copy()
    c = np.zeros(d)
    ones = np.tile(np.eye(d), (n, 1))  # (dn, d): 1 kron I
    scale = max(float(model.distances.max()), 1.0)
    for iteration in range(max_iterations + 1):
        lag = lag_per_velocity * c
        v = world_field(model, p, lag)
        res = np.concatenate([(v - c).reshape(-1), p.mean(axis=0) - centroid])
        worst = float(np.max(np.abs(res)))
        if worst <= tol * scale**3:
            return RelativeEquilibrium(p, c, float(np.max(np.abs(v - c))), iteration)
        if iteration == max_iterations:
            break
        Jp = _field_jacobian(model, p, lag)
        # readings p_j - tau dt c: dv_i/dc = -tau dt sum_j M_ij = tau dt (dv_i/dp_i)
        blocks = Jp.reshape(n, d, n, d)
        Jc = lag_per_velocity * np.concatenate([blocks[i, :, i, :] for i in range(n)], axis=0)
        top = np.hstack([Jp, Jc - ones])
        bottom = np.hstack([ones.T / n, np.zeros((d, d))])
        step_vec = np.linalg.lstsq(np.vstack([top, bottom]), -res, rcond=None)[0]
        p = p + step_vec[: n * d].reshape(n, d)
        c = c + step_vec[n * d:]
    raise ArithmeticError(f"Newton did not converge: residual {worst:.3g} after {max_iterations} iterations")


def linear_misalignment(model: FormationModel, target: FloatArray, loop: DelayedLoop) -> RelativeEquilibrium:
    """First-order relative equilibrium (no delay): ``F x = b - 1 c``, ``c = mean(b)``.

    ``b`` (dn,) is the field at the aligned target, ``-k_o sum_j (R_i - I) v_ij``; ``x`` is taken
    orthogonal to the trivial motions (so the centroid is kept). ``residual`` is the exact field's
    mismatch at the first-order positions.
    """
    n, d = target.shape
    b = world_field(model, target).reshape(-1)
    c = b.reshape(n, d).mean(axis=0)
    rhs = b - np.tile(c, n)
    x = np.linalg.lstsq(loop.F, rhs, rcond=None)[0]
    x = x - loop.trivial @ (loop.trivial.T @ x)
    p = target + x.reshape(n, d)
    resid = float(np.max(np.abs(world_field(model, p) - c)))
    return RelativeEquilibrium(p, c, resid, 1)
