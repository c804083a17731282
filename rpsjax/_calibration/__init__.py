"""Calibration: identify a real manipulator's errors and measurement frames from measurements,
plan the configurations to measure, and study a calibration procedure by simulation.

The parameters are the paper's Table 1: the 22 per-branch error parameters
(:data:`rpsjax.PARAMETER_NAMES`, absolute values), then the 12 frame parameters
(:data:`rpsjax._frames.FRAME_NAMES`), then for point measurements the targets' coordinates in
{O'} (``target1_x, ...``). Lengths in metres, angles in radians.

Formulation: the FDS inside the residual. For encoder readings ``q_n`` the model predicts the
instrument's reading ``h(fds(q_n, g), frames)``; the Jacobian with respect to the 22 geometry
parameters is the implicit derivative of the FDS (:func:`rpsjax.sensitivity`, one 3x3 inverse
per configuration), the frames' and targets' columns in closed form. Each calibration is then a
dense least-squares problem in at most ``34 + 3K`` unknowns, solved by Levenberg's method
(:func:`fit`: the whole loop over a batch of calibrations in one compiled program, with the
damping and acceptance policy of :mod:`rpsjax._lm`).

Units for comparing parameters: an angle is scaled by a length ``L`` (the largest base radius,
1 m for the paper's manipulator), so that 1 rad counts as ``L`` metres, in the columns of the
identification Jacobian and (without ``sigma``) in the rows of angle measurements.

The modules, lowest first: ``_model`` (the parameter vector and the readings' model),
``_prior`` (a tolerance spec as a prior), ``_identifiability``, ``_fit`` (the compiled
Levenberg loop), ``_calibrate``, then ``_report``, ``_design`` (planning) and ``_studies``
(simulated calibration studies). What this package's ``__init__`` exports is its API.
"""

from ._calibrate import LOSSES as LOSSES
from ._calibrate import OUTLIER_SIGMAS as OUTLIER_SIGMAS
from ._calibrate import Calibration as Calibration
from ._calibrate import calibrate as calibrate
from ._calibrate import estimate_frames as estimate_frames
from ._calibrate import reading_problems as reading_problems
from ._design import DEFAULT_STROKE as DEFAULT_STROKE
from ._design import INDICES as INDICES
from ._design import Design as Design
from ._design import design_calibration as design_calibration
from ._fit import FitData as FitData
from ._fit import FitState as FitState
from ._fit import fit as fit
from ._identifiability import RANK_RTOL as RANK_RTOL
from ._identifiability import Identifiability as Identifiability
from ._identifiability import identifiability as identifiability
from ._identifiability import observability_indices as observability_indices
from ._identifiability import pivoted_qr_order as pivoted_qr_order
from ._identifiability import undetermined as undetermined
from ._model import MEASUREMENTS as MEASUREMENTS
from ._model import evaluate as evaluate
from ._model import length_scale as length_scale
from ._model import pack as pack
from ._model import parameter_names as parameter_names
from ._model import parameter_scale as parameter_scale
from ._model import readings as readings
from ._model import readings_jacobian as readings_jacobian
from ._model import row_weights as row_weights
from ._model import unpack as unpack
from ._prior import prior_precision as prior_precision
from ._prior import prior_spec as prior_spec
from ._report import identifiability_report as identifiability_report
from ._report import report as report
from ._report import report_markdown as report_markdown
from ._studies import COMPENSATED_QUANTITIES as COMPENSATED_QUANTITIES
from ._studies import QUANTITIES as QUANTITIES
from ._studies import CalibrationStudy as CalibrationStudy
from ._studies import calibration_study as calibration_study
from ._studies import results_csv as results_csv

__all__ = [
    "LOSSES",
    "OUTLIER_SIGMAS",
    "Calibration",
    "calibrate",
    "estimate_frames",
    "reading_problems",
    "DEFAULT_STROKE",
    "INDICES",
    "Design",
    "design_calibration",
    "FitData",
    "FitState",
    "fit",
    "RANK_RTOL",
    "Identifiability",
    "identifiability",
    "observability_indices",
    "pivoted_qr_order",
    "undetermined",
    "MEASUREMENTS",
    "evaluate",
    "length_scale",
    "pack",
    "parameter_names",
    "parameter_scale",
    "readings",
    "readings_jacobian",
    "row_weights",
    "unpack",
    "prior_precision",
    "prior_spec",
    "identifiability_report",
    "report",
    "report_markdown",
    "COMPENSATED_QUANTITIES",
    "QUANTITIES",
    "CalibrationStudy",
    "calibration_study",
    "results_csv",
]
