"""How a refinement ended: :class:`Status` (re-exported as ``lpvjax.Status`` and ``lpvjax.refine.Status``)."""

from __future__ import annotations

import enum


class Status(str, enum.Enum):
    """The outcome of a Levenberg-Marquardt refinement (:func:`lpvjax.refine.refine`).

    A ``str`` enumeration: ``Status.CONVERGED == "converged"`` holds, and ``str()``/``format()``
    give the value, so code that compared or printed the former string statuses keeps working.
    The human text with the reason (``"failed: ..."``, ``"no-improvement (max-steps)"``) is the
    result's ``message``.

    Attributes:
        CONVERGED: the solver met its tolerances.
        MAX_STEPS: the step budget ran out; the model is the last (improved) iterate.
        NO_IMPROVEMENT: the solve ended without lowering the cost; the starting model is kept.
        FAILED: the solver failed or raised; the starting model is kept.
    """

    CONVERGED = "converged"
    MAX_STEPS = "max-steps"
    NO_IMPROVEMENT = "no-improvement"
    FAILED = "failed"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @property
    def improved(self) -> bool:
        """Whether the refinement produced a model to use (it converged or ran out of steps)."""
        return self in (Status.CONVERGED, Status.MAX_STEPS)
