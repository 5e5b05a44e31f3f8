"""Standard form of a single-output state-space model (paper section 4.3).

The standard form has ``A = diag(lambda_1 < ... < lambda_n)`` and
``C = [-1, ..., -1]``: each state is the voltage across one RC branch
(positive on discharge) and ``y = -sum(x) + D mu``.  It exists when the
eigenvalues of ``A`` are real and distinct and every mode is observable.
When they are complex, the model is returned in *real modal form*
(2x2 blocks ``[[a, b], [-b, a]]`` for each pair ``a +- i b``, ``C`` scaled so
that its first entry in each block is -1); when ``A`` is defective (repeated
eigenvalues without a full set of eigenvectors) it is returned unchanged.
Negative real eigenvalues keep the diagonal form but have no RC reading.
Each such case is reported in ``notes`` and by a warning, never silently.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import numpy as np


class StandardForm(eqx.Module):
    """A state-space model ``x+ = A x + B mu, y = C x + D mu`` after standardisation.

    Attributes:
        A, B, C, D: the transformed matrices (numpy float64; C is (1, n)).
        eigenvalues: eigenvalues of A, ascending by real part (complex dtype
            only if some are complex).
        form: ``"diagonal"`` (the RC standard form), ``"real-modal"`` or ``"general"``.
        transform: ``T`` with ``x_std = T x_original``.
        notes: what prevented the diagonal form, or what to beware of.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    eigenvalues: np.ndarray
    form: str = eqx.field(static=True)
    transform: np.ndarray
    notes: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def is_rc(self) -> bool:
        """True when every state reads as an RC branch (diagonal, 0 < lambda < 1)."""
        lam = np.real(self.eigenvalues)
        return self.form == "diagonal" and bool(np.all((lam > 0) & (lam < 1)))


def to_standard_form(A, B, C, D, *, rtol_repeated: float = 1e-6, warn: bool = True) -> StandardForm:
    """Transform ``(A, B, C, D)`` (single output) to the standard form described above.

    ``rtol_repeated`` is the relative eigenvalue gap below which two
    eigenvalues count as repeated.  Raises ``ValueError`` for more than one
    output or for a mode that does not reach the output (``C v = 0``).
    """
    A, B, C, D = (np.atleast_2d(np.asarray(x, np.float64)) for x in (A, B, C, D))
    n = A.shape[0]
    if C.shape[0] != 1:
        raise ValueError(f"the standard form is defined for one output; C has {C.shape[0]} rows.")
    lam, V = np.linalg.eig(A)
    notes: list[str] = []
    order = np.lexsort((np.imag(lam), np.real(lam)))
    lam, V = lam[order], V[:, order]
    complex_ = np.abs(np.imag(lam)) > 1e-10 * np.maximum(np.abs(lam), 1e-300)
    scale = np.maximum(np.abs(lam), 1e-300)
    gaps = np.abs(np.diff(lam)) / np.maximum(scale[1:], scale[:-1])
    repeated = bool(np.any(gaps < rtol_repeated)) if n > 1 else False
    cond_v = np.linalg.cond(V)

    if repeated and cond_v > 1e8:
        notes.append(
            "A has repeated eigenvalues without a full set of eigenvectors (defective); the model "
            "is returned in its identified basis (form 'general'). Try a lower order."
        )
        out = StandardForm(A, B, C, D, lam, "general", np.eye(n), tuple(notes))
    elif np.any(complex_):
        notes.append(
            "A has complex eigenvalues "
            + ", ".join(f"{x:.6g}" for x in lam[complex_ & (np.imag(lam) > 0)])
            + " (+ conjugates): an oscillatory mode has no RC reading; returned in real modal form. "
            "A lower order, or more data, usually removes it."
        )
        cols, k = [], 0
        while k < n:
            if complex_[k]:
                j = k if np.imag(lam[k]) > 0 else k + 1
                cols += [np.real(V[:, j]), np.imag(V[:, j])]
                k += 2
            else:
                cols.append(np.real(V[:, k]))
                k += 1
        P = np.stack(cols, axis=1)  # x = P x_m
        c = (C @ P)[0]
        s = np.ones(n)
        k = 0
        while k < n:  # scale each block so its first C entry is -1 (blocks keep their shape)
            width = 2 if complex_[k] else 1
            if abs(c[k]) > 1e-14:
                s[k : k + width] = -c[k]
            k += width
        T = np.diag(s) @ np.linalg.inv(P)  # x_std = diag(s) P^-1 x
        Ti = np.linalg.inv(T)
        out = StandardForm(T @ A @ Ti, T @ B, C @ Ti, D, lam, "real-modal", T, tuple(notes))
    else:
        lam = np.real(lam)
        V = np.real(V)
        if repeated:
            notes.append("A has (nearly) repeated eigenvalues: the split between those branches is not unique.")
        c = (C @ V)[0]  # y = sum c_k x_d,k with x = V x_d
        weak = np.abs(c) < 1e-10 * max(np.abs(c).max(), 1e-300)
        if np.any(weak):
            raise ValueError(
                f"mode(s) with eigenvalue {lam[weak].tolist()} do not reach the output (C v = 0); "
                "the model order is too high: lower the order."
            )
        # x_std,k = -c_k x_d,k  =>  y = -sum x_std
        T = np.diag(-c) @ np.linalg.inv(V)
        Ti = np.linalg.inv(T)
        Bs = T @ B
        if np.any(lam <= 0):
            notes.append(
                f"eigenvalue(s) {lam[lam <= 0].tolist()} are not in (0, 1): no RC reading for those "
                "states (a sign of too high an order, or of sampling too slowly)."
            )
        if np.any(lam >= 1):
            notes.append(f"eigenvalue(s) {lam[lam >= 1].tolist()} are >= 1: the model is not stable.")
        out = StandardForm(np.diag(lam), Bs, -np.ones((1, n)), D, lam, "diagonal", T, tuple(notes))
    if warn:
        for msg in notes:
            warnings.warn(msg, stacklevel=2)
    return out
