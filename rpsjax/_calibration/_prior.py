"""A tolerance spec as the calibration's Gaussian prior: its standard deviations, box and rows."""

from __future__ import annotations

import numpy as np

from .._geometry import NAMES as ERROR_NAMES
from .._tolerance import PAPER_SPEC, ToleranceSpec, tolerance_spec


def precision_of(std):
    """``1 / std`` where ``std > 0``, else 0 (no prior)."""
    return np.where(std > 0, 1.0 / np.where(std > 0, std, 1.0), 0.0)


def prior_precision(prior, names) -> np.ndarray:
    """``(P,)`` 1 / the prior's standard deviation of each named parameter (0: no prior), as
    :func:`calibrate` uses a prior (a tolerance spec, its dictionary, or None)."""
    return precision_of(std_of_prior(prior_spec(prior), names))


def held_by(prior_w):
    """``(P,)`` the error parameters a prior leaves out (held at their nominal values)."""
    return (prior_w == 0) & (np.arange(len(prior_w)) < len(ERROR_NAMES))


def with_prior_rows(jac, prior_w, scale):
    """A scaled Jacobian ``(M, P)`` with the prior's rows (``scale / std`` on the diagonal) appended."""
    rows = np.diag(prior_w * scale)[prior_w > 0]
    return np.concatenate([jac, rows], 0)


def free_mask_of(free, names):
    unknown = [n for n in free if n not in names]
    if unknown:
        raise ValueError(f"unknown parameter name(s) {unknown}; expected names from {list(names)}")
    return np.array([n in set(free) for n in names])


def prior_spec(prior) -> ToleranceSpec | None:
    """A prior as :func:`calibrate` takes it (a :class:`ToleranceSpec`, its dictionary, or None)
    as a ToleranceSpec or None; a ValueError where it is neither or gives no parameter a std."""
    if prior is None:
        return None
    if isinstance(prior, dict) and prior:
        prior = tolerance_spec(prior)
    if isinstance(prior, dict) or (isinstance(prior, ToleranceSpec) and not np.any(prior.std > 0)):
        raise ValueError("prior gives no parameter a bound or sigma; pass prior=None for the plain least-squares fit")
    if not isinstance(prior, ToleranceSpec):
        raise ValueError(f"prior must be a ToleranceSpec, a spec dictionary or None, got {type(prior).__name__}")
    return prior


def per_parameter(values, names) -> np.ndarray:
    """``(P,)``: ``values (22,)`` on the error parameters, 0 on the frames and targets."""
    out = np.zeros(len(names))
    out[: len(ERROR_NAMES)] = values
    return out


def std_of_prior(spec, names) -> np.ndarray:
    """``(P,)`` the prior's standard deviation of each parameter (0: none): the spec's std
    (sigma, or bound / sqrt(3)) for the 22 error parameters, none for frames and targets."""
    return np.zeros(len(names)) if spec is None else per_parameter(spec.std, names)


def box_of_prior(spec, names) -> np.ndarray:
    """``(P,)`` the tolerance box a parameter's standard deviation is checked against (0: none):
    the prior's, or the paper's error box without a prior."""
    return per_parameter((PAPER_SPEC if spec is None else spec).box, names)
