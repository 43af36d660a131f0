"""The one status enum of every solver in jaxcal, its names, and the maps from foreign solvers.

Every solver reports how it stopped with a member of :class:`Status`, in the manner of
optimistix's ``RESULTS``: an ``enum.IntEnum``, so a code is a plain integer on the host and an
integer array inside ``jit``/``vmap`` (``jnp.where(pred, Status.converged, code)``; the codes
fit int32). Results and JSON files carry the member's name (``Status.max_steps.name ==
"max_steps"``, :func:`status_name`), so the names are part of the file formats
(``docs/file_formats.md``) and never change.

Which solver reports what:

- local least squares (``jaxcal.calib.lm``, the hand-eye refinements through
  :func:`from_optimistix`): ``converged``, ``max_steps``, ``stalled``, ``non_finite``,
  ``degenerate`` (also ``diverged`` and ``numerical_trouble`` from optimistix);
- the augmented-Lagrangian refinement (``jaxcal.stability.refine``): ``converged``,
  ``max_outer``, ``non_finite``;
- the conic solver Clarabel (``jaxcal._conic``, through :func:`from_clarabel`): ``optimal``,
  ``optimal_inaccurate``, ``infeasible``, ``unbounded``, ``numerical_trouble``;
- the screening of the data before a fit (``jaxcal.calib.problem``): ``empty``,
  ``non_finite``, ``degenerate``.

Imports nothing from jaxcal (and JAX, optimistix only inside the functions that need them), so
every layer of the package can use it.
"""

from __future__ import annotations

import enum
from typing import Any

__all__ = ["CLARABEL", "OPTIMISTIX", "Status", "from_clarabel", "from_optimistix",
           "status_name"]


class Status(enum.IntEnum):
    """How a solver stopped. The values are stable (batch state arrays hold them)."""

    converged = 0
    """A local solver met its convergence test (the point is a local minimum / root)."""
    max_steps = 1
    """The iteration cap ran out before the convergence test was met."""
    non_finite = 2
    """The cost, the iterate or the input is not finite (NaN or ±inf)."""
    stalled = 3
    """No step lowers the cost any more although the convergence test fails (the damping
    diverged)."""
    degenerate = 4
    """The data do not determine the unknowns (too few views, a singular or hopelessly
    ill-conditioned linear system)."""
    max_outer = 5
    """An outer loop (augmented Lagrangian) ran out of rounds with the constraints still
    violated beyond the tolerance."""
    optimal = 6
    """A convex (conic) problem solved to the solver's tolerances."""
    optimal_inaccurate = 7
    """A convex problem solved to the solver's reduced ("almost") tolerances."""
    infeasible = 8
    """A convex problem certified (primal) infeasible."""
    unbounded = 9
    """A convex problem certified unbounded (dual infeasible)."""
    numerical_trouble = 10
    """The solver gave up for numerical reasons (no progress, an iterative linear solve broke
    down, an iteration or time cap of the conic solver)."""
    diverged = 11
    """A nonlinear iteration diverged."""
    empty = 12
    """Screening found no data to fit (no views, or no view with any point)."""


def status_name(code: Any) -> str:
    """The name of a status code (an ``int``, a :class:`Status`, or a 0-d integer array).

    Raises:
      ValueError: ``code`` is no member of :class:`Status`.
    """
    return Status(int(code)).name


# Clarabel ``SolverStatus`` name → Status. Clarabel's own iteration and time caps count as
# numerical trouble: the interior-point method normally converges in a few dozen iterations.
CLARABEL: dict[str, Status] = {
    "Solved": Status.optimal,
    "AlmostSolved": Status.optimal_inaccurate,
    "PrimalInfeasible": Status.infeasible,
    "AlmostPrimalInfeasible": Status.infeasible,
    "DualInfeasible": Status.unbounded,
    "AlmostDualInfeasible": Status.unbounded,
    "MaxIterations": Status.numerical_trouble,
    "MaxTime": Status.numerical_trouble,
    "NumericalError": Status.numerical_trouble,
    "InsufficientProgress": Status.numerical_trouble,
    "Unsolved": Status.numerical_trouble,
    "CallbackTerminated": Status.numerical_trouble,
}


def from_clarabel(status: Any) -> Status:
    """Map Clarabel's status (a ``clarabel.SolverStatus`` or its name, with or without the
    ``SolverStatus.`` prefix) onto :class:`Status`; a name Clarabel may add later counts as
    ``numerical_trouble``."""
    return CLARABEL.get(str(status).split(".")[-1], Status.numerical_trouble)


# optimistix ``RESULTS`` member name → Status.
OPTIMISTIX: dict[str, Status] = {
    "successful": Status.converged,
    "max_steps_reached": Status.max_steps,
    "nonlinear_max_steps_reached": Status.max_steps,
    "singular": Status.degenerate,
    "conlim": Status.degenerate,
    "breakdown": Status.numerical_trouble,
    "stagnation": Status.numerical_trouble,
    "nonfinite_input": Status.non_finite,
    "nonfinite": Status.non_finite,
    "nonlinear_divergence": Status.diverged,
}


def from_optimistix(result: Any) -> Any:
    """Map an ``optimistix.RESULTS`` item (``Solution.result``; concrete or traced) onto a
    :class:`Status` code: a 0-d int32 JAX array, usable inside ``jit``. A member optimistix may
    add later counts as ``numerical_trouble``."""
    import jax.numpy as jnp
    import optimistix as optx

    code = jnp.asarray(Status.numerical_trouble, jnp.int32)
    for name, status in OPTIMISTIX.items():
        member = getattr(optx.RESULTS, name, None)
        if member is not None:
            code = jnp.where(result == member, jnp.int32(status), code)
    return code
