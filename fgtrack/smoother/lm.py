"""Levenberg-Marquardt driven from Python.

gtsam's own optimizers hand every Python ``CustomFactor`` callback a copy of
the whole ``Values`` (cost grows with the problem: 44-50 s per LM iteration on
a 70 s trial). Driving the iteration here avoids it: ``graph.linearize(values)``,
solve the damped Gaussian factor graph, ``values.retract(delta)``, accept or
reject with our own damping schedule (Nielsen's). Damping is Marquardt's,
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
    """

    values: gtsam.Values
    iterations: int
    initial_cost: float
    final_cost: float
    converged: bool
    history: list = field(default_factory=list)
    solver: str = "cholesky"
    qr_steps: int = 0


def hessian_diagonal(gfg: gtsam.GaussianFactorGraph, dims: dict[int, int]) -> dict[int, np.ndarray]:
    """diag(J^T J) of a linearised graph, per key.

    ``sparseJacobian_`` numbers columns by sorted key (1-based), each key
    taking its dimension.
    """
    ij = gfg.sparseJacobian_()
    sorted_keys = sorted(dims)
    offsets = np.cumsum([0] + [dims[k] for k in sorted_keys])
    total = offsets[-1]
    cols = ij[1].astype(np.int64) - 1
    keep = cols < total  # the last column holds b
    d = np.bincount(cols[keep], weights=ij[2][keep] ** 2, minlength=total)
    return {k: d[offsets[i]:offsets[i + 1]] for i, k in enumerate(sorted_keys)}


def _damped(gfg: gtsam.GaussianFactorGraph, diag: dict, lam: float, floor: float) -> gtsam.GaussianFactorGraph:
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(gfg)
    for key, d in diag.items():
        s = np.sqrt(lam * np.maximum(d, floor))
        damped.add(gtsam.JacobianFactor(key, np.diag(s), np.zeros(s.size), gtsam.noiseModel.Unit.Create(s.size)))
    return damped


class _Prepared:
    """Context: batches evaluated at ``values`` for the duration of one linearise / error call."""

    def __init__(self, batches, values, jacobians):
        self.batches, self.values, self.jacobians = batches, values, jacobians

    def __enter__(self):
        for b in self.batches:
            b.prepare(self.values, self.jacobians)

    def __exit__(self, *exc):
        for b in self.batches:
            b.clear()


def linearize(graph, values, batches=()) -> gtsam.GaussianFactorGraph:
    """``graph.linearize(values)`` with the batches prepared."""
    with _Prepared(batches, values, True):
        return graph.linearize(values)


def error(graph, values, batches=()) -> float:
    """``graph.error(values)`` with the batches prepared."""
    with _Prepared(batches, values, False):
        return graph.error(values)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 30,
                        lambda_initial: float = 1e-5, relative_tolerance: float = 1e-6,
                        verbose: bool = False, batches=(), ordering: gtsam.Ordering | None = None) -> LMResult:
    """Minimise ``graph.error`` from ``values``.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
    values : gtsam.Values
        Initial guess (not modified).
    max_iterations : int
    lambda_initial : float
        Damping relative to the Hessian diagonal.
    relative_tolerance : float
        Converged when an accepted step lowers the cost by less than this fraction.
    verbose : bool
    batches : sequence
        Objects with ``prepare(values, jacobians)`` / ``clear()`` (vectorised
        factor evaluation), prepared around every linearisation and evaluation.
    ordering : gtsam.Ordering, optional
        Elimination order; default COLAMD.

    Returns
    -------
    LMResult
    """
    zero = values.zeroVectors()
    dims = {k: zero.at(k).size for k in values.keys()}
    if ordering is None:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    cost = error(graph, values, batches)
    result = LMResult(values=values, iterations=0, initial_cost=cost, final_cost=cost, converged=False)
    lam, nu, solver = lambda_initial, 2.0, "cholesky"
    result.qr_steps = 0
    for it in range(max_iterations):
        t0 = time.perf_counter()
        gfg = linearize(graph, values, batches)
        diag = hessian_diagonal(gfg, dims)
        floor = 1e-9 * float(np.max(np.concatenate(list(diag.values()))))
        zero = values.zeroVectors()
        model_cost0 = gfg.error(zero)
        result.iterations = it + 1
        accepted = False
        while lam < 1e12:
            damped = _damped(gfg, diag, lam, floor)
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
        if verbose:
            print("LM {iteration:3d}  cost {cost:.6g}  lambda {lam:.2e}  |dx| {step:.3g}  "
                  "{seconds:.2f} s  {solver}".format(**entry), flush=True)
        if not accepted:
            result.converged = True  # no descent direction left at any damping
            break
        decrease = (cost - new_cost) / max(cost, 1e-300)
        values, cost = new_values, new_cost
        if decrease < relative_tolerance:
            result.converged = True
            break
    result.values, result.final_cost, result.solver = values, cost, solver
    return result
