"""The one per-element status type that every solver in torchgpe reports."""

from __future__ import annotations

import enum

__all__ = ["SolverStatus"]


class SolverStatus(enum.IntEnum):
    """Outcome of one element of a batched solve (stored as int64 tensors).

    ``converged`` in every result is ``status == int(SolverStatus.CONVERGED)``.
    """

    CONVERGED = 0
    #: stopped at the iteration cap before meeting the tolerance
    MAX_ITERATIONS = 1
    #: non-finite values, or a step that could no longer make progress (trust region
    #: collapsed) before the tolerance was met
    NUMERICAL_FAILURE = 2
    #: the problem has no well-defined answer (e.g. coincident growth centres)
    DEGENERATE = 3
    #: an estimate that met its stopping test, but whose residual the known reading noise
    #: cannot explain (its fit test's p-value is below the estimator's ``fit_level``):
    #: a wrong minimum, or a model that does not match the readings
    INCONSISTENT = 4
    #: the readings show no contact: every step's readings are within the noise of zero,
    #: or no pair comes within the model's horizon at the estimate, so they say nothing
    #: of the pose
    NO_CONTACT = 5
