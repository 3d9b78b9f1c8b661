"""Levenberg-Marquardt driven from Python.

gtsam's own optimizers hand every Python ``CustomFactor`` callback a copy of
the whole ``Values`` (cost grows with the problem: 44-50 s per LM iteration on
a 70 s trial). Driving the iteration here avoids it: ``graph.linearize(values)``
for the C++ factors, each batch's own linearisation of its Python factors
(one vectorised model call for all of them, no per-factor callback into the
model: :class:`factors.magnetometer.MagnetometerBatch`), solve the damped
Gaussian factor graph, ``values.retract(delta)``, accept or reject with our own
damping schedule (Nielsen's); costs likewise. Damping is Marquardt's,
``lambda * diag(J^T J)`` (floored), added as unary Jacobian factors. Steps are
solved with Cholesky on a fixed ordering and, if that reports an
indeterminate system (it can at small damping on long IMU chains), that step
with QR.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt`.

    Attributes
    ----------
    values : gtsam.Values
    iterations : int
        Linearisations (accepted or not).
    initial_cost, final_cost : float
        ``graph.error`` (half the sum of squared whitened residuals, robust loss).
    converged : bool
    history : list of dict
        Per iteration: cost, lambda, step norm, seconds.
    solver : str
        ``"cholesky"`` or ``"qr"`` (what the last step used).
    qr_steps : int
        Steps that Cholesky refused and QR solved.
    linearization : tuple or None
        The last linearisation: (values it was taken at, its GaussianFactorGraph),
        one converged step from ``values``.
    """

    values: gtsam.Values
    iterations: int
    initial_cost: float
    final_cost: float
    converged: bool
    history: list = field(default_factory=list)
    solver: str = "cholesky"
    qr_steps: int = 0
    linearization: tuple | None = None


class _Layout:
    """Offsets of each variable in one flat vector of all tangent dimensions (keys sorted)."""

    def __init__(self, values: gtsam.Values):
        zero = values.zeroVectors()
        self.keys = np.array(values.keys(), dtype=np.uint64)
        self.dims = np.array([zero.at(int(k)).size for k in self.keys])
        self.offsets = np.concatenate([[0], np.cumsum(self.dims)])

    def columns(self, keys, d: int) -> np.ndarray:
        """(n, d) flat indices of the variables ``keys`` (all of dimension ``d``)."""
        at = self.offsets[np.searchsorted(self.keys, np.asarray(keys, dtype=np.uint64))]
        return at[:, None] + np.arange(d)


def hessian_diagonal(gfg: gtsam.GaussianFactorGraph, layout: _Layout, batches=()) -> np.ndarray:
    """diag(J^T J) of a linearised graph plus the batches' own linearisations, flat in ``layout``.

    ``sparseJacobian_`` numbers columns by the sorted keys of the graph
    (1-based), each key taking its dimension; the last column holds b.
    """
    diag = np.zeros(layout.offsets[-1])
    ij = gfg.sparseJacobian_()
    graph_keys = np.array(sorted(gfg.keys()), dtype=np.uint64)
    rank = np.searchsorted(layout.keys, graph_keys)
    dims = layout.dims[rank]
    own = np.concatenate([[0], np.cumsum(dims)])  # the graph's column offsets
    cols = ij[1].astype(np.int64) - 1
    keep = cols < own[-1]
    d = np.bincount(cols[keep], weights=ij[2][keep] ** 2, minlength=own[-1])
    # Map the graph's columns onto the layout's.
    diag[np.repeat(layout.offsets[rank], dims) + np.arange(own[-1]) - np.repeat(own[:-1], dims)] += d
    for b in batches:
        for keys_, squares in b.diagonal():
            np.add.at(diag, layout.columns(keys_, squares.shape[1]), squares)
    return diag


def _damped(gfg: gtsam.GaussianFactorGraph, layout: _Layout, diag: np.ndarray, lam: float,
            floor: float) -> gtsam.GaussianFactorGraph:
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(gfg)
    s = np.sqrt(lam * np.maximum(diag, floor))
    eye = {d: np.eye(d) for d in set(layout.dims.tolist())}
    unit = {d: gtsam.noiseModel.Unit.Create(d) for d in eye}
    zeros = {d: np.zeros(d) for d in eye}
    for key, d, a in zip(layout.keys.tolist(), layout.dims.tolist(), layout.offsets[:-1].tolist()):
        damped.add(gtsam.JacobianFactor(key, eye[d] * s[a:a + d], zeros[d], unit[d]))
    return damped


def linearize(graph, values, batches=(), split: bool = False):
    """``graph.linearize(values)`` plus each batch's linearisation of its own factors.

    With ``split``: the graph's linearisation and the whole, (graph part, all).
    """
    own = graph.linearize(values)
    gfg = gtsam.GaussianFactorGraph()
    gfg.push_back(own)
    for b in batches:
        gfg.push_back(b.linearize(values))
    return (own, gfg) if split else gfg


def error(graph, values, batches=()) -> float:
    """``graph.error(values)`` plus each batch's error of its own factors."""
    return graph.error(values) + sum(b.error(values) for b in batches)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 30,
                        lambda_initial: float = 1e-5, relative_tolerance: float = 1e-6,
                        verbose: bool = False, batches=(), ordering: gtsam.Ordering | None = None,
                        on_iteration=None, rate_tolerance: float = 0.0, fixed_scaling: bool = False) -> LMResult:
    """Minimise ``graph.error`` from ``values``.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        The factors gtsam linearises (all but the batches' own).
    values : gtsam.Values
        Initial guess (not modified).
    max_iterations : int
    lambda_initial : float
        Damping relative to the Hessian diagonal.
    relative_tolerance : float
        Converged when an accepted step lowers the cost by less than this fraction.
    verbose : bool
    batches : sequence
        Factors evaluated together (:class:`factors.magnetometer.MagnetometerBatch`):
        objects with ``linearize(values) -> gtsam.GaussianFactorGraph`` and
        ``error(values) -> float``, added to the graph's.
    ordering : gtsam.Ordering, optional
        Elimination order; default COLAMD.
    on_iteration : callable, optional
        Called with each iteration's record (the entries of ``LMResult.history``).
    rate_tolerance : float
        Also converged when the next step's relative decrease, extrapolated
        from the last two accepted steps' at their rate (``d_k^2 / d_{k-1}``),
        is below ``rate_tolerance * relative_tolerance``; 0: off. Saves the
        last step of a run that converges fast (a start close to the
        solution); a slow, linear tail keeps iterating.
    fixed_scaling : bool
        Marquardt's scaling ``diag(J^T J)`` taken at the first linearisation
        and kept (for a start close to the solution, where it hardly changes).

    Returns
    -------
    LMResult
    """
    zero = values.zeroVectors()
    layout = _Layout(values)
    if ordering is None:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    cost = error(graph, values, batches)
    result = LMResult(values=values, iterations=0, initial_cost=cost, final_cost=cost, converged=False)
    lam, nu, solver = lambda_initial, 2.0, "cholesky"
    result.qr_steps = 0
    last = 0.0  # the previous accepted step's decrease (none yet: no extrapolation)
    for it in range(max_iterations):
        t0 = time.perf_counter()
        own, gfg = linearize(graph, values, batches, split=True)
        result.linearization = (values, gfg)
        if not fixed_scaling or it == 0:
            diag = hessian_diagonal(own, layout, batches)
        floor = 1e-9 * float(np.max(diag))
        model_cost0 = gfg.error(zero)
        result.iterations = it + 1
        accepted = False
        while lam < 1e12:
            damped = _damped(gfg, layout, diag, lam, floor)
            try:
                delta = damped.optimize(ordering)
                solver = "cholesky"
            except RuntimeError:  # indeterminate at small damping: this step with QR (3-4x slower)
                delta = damped.optimize(ordering, gtsam.EliminateQR)
                solver = "qr"
                result.qr_steps += 1
            new_values = values.retract(delta)
            new_cost = error(graph, new_values, batches)
            predicted = model_cost0 - gfg.error(delta)
            rho = (cost - new_cost) / predicted if predicted > 0 else -1.0
            if np.isfinite(new_cost) and new_cost < cost:
                accepted = True
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            lam *= nu
            nu *= 2.0
        step = float(np.sqrt(delta.dot(delta))) if accepted else 0.0
        entry = dict(iteration=it + 1, cost=new_cost if accepted else cost, lam=lam, step=step,
                     seconds=time.perf_counter() - t0, solver=solver)
        result.history.append(entry)
        if on_iteration is not None:
            on_iteration(entry)
        if verbose:
            print("LM {iteration:3d}  cost {cost:.6g}  lambda {lam:.2e}  |dx| {step:.3g}  "
                  "{seconds:.2f} s  {solver}".format(**entry), flush=True)
        if not accepted:
            result.converged = True  # no descent direction left at any damping
            break
        decrease = (cost - new_cost) / max(cost, 1e-300)
        values, cost = new_values, new_cost
        if decrease < relative_tolerance or decrease * decrease < rate_tolerance * relative_tolerance * last:
            result.converged = True
            break
        last = decrease
    result.values, result.final_cost, result.solver = values, cost, solver
    return result
