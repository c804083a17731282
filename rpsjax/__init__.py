"""rpsjax: batched, differentiable kinematics of the 3-RPS parallel manipulator.

Importing rpsjax turns on JAX's float64 mode (``jax_enable_x64``), since the solver's
tolerances are meant for float64. To work in float32 anyway, turn it off again after the
import; rpsjax then warns once and scales its tolerances to float32.
"""

import jax

jax.config.update("jax_enable_x64", True)

from .assembly import MODES, Assemblies, fds_all  # noqa: E402
from .cache import default_cache_dir, enable_compilation_cache  # noqa: E402
from .calibration import (  # noqa: E402
    Calibration,
    CalibrationStudy,
    Design,
    Identifiability,
    calibrate,
    calibration_study,
    design_calibration,
    estimate_frames,
    identifiability,
    parameter_names,
)
from .compensation import Compensation, compensate, compensate_path, path_problems  # noqa: E402
from .frames import FRAME_NAMES, Frames, measure, measure_points  # noqa: E402
from .geometry import FIELDS, Geometry, case2_errors, paper_case2, parameters, with_errors, with_parameters  # noqa: E402
from .geometry import NAMES as PARAMETER_NAMES  # noqa: E402
from .kinematics import (  # noqa: E402
    joint_displacement,
    leg_joints,
    loop_residual,
    platform_rotation,
    spherical_joints,
)
from .limits import LimitCheck, Limits, check_limits  # noqa: E402
from .lm import MESSAGES, Status  # noqa: E402
from .monte_carlo import MonteCarloResult, montecarlo, workspace_grid  # noqa: E402
from .runs import RunSettings  # noqa: E402
from .solve import Solution, fds, fds_start_pose, ids, ids_ideal  # noqa: E402
from .workspaces import PathCheck, Workspace, WorkspaceStudy, check_path, workspace, workspace_study  # noqa: E402
from .tolerance import (  # noqa: E402
    PAPER_SPEC,
    Sensitivity,
    ToleranceSpec,
    linear_covariance,
    load_tolerance_spec,
    ranking,
    sensitivity,
    tolerance_spec,
    worst_case,
)

__all__ = [
    "Assemblies",
    "MODES",
    "fds_all",
    "default_cache_dir",
    "enable_compilation_cache",
    "Calibration",
    "CalibrationStudy",
    "Design",
    "calibration_study",
    "design_calibration",
    "FRAME_NAMES",
    "Frames",
    "Identifiability",
    "calibrate",
    "Compensation",
    "compensate",
    "compensate_path",
    "Limits",
    "LimitCheck",
    "check_limits",
    "Workspace",
    "WorkspaceStudy",
    "workspace",
    "workspace_study",
    "PathCheck",
    "check_path",
    "path_problems",
    "estimate_frames",
    "identifiability",
    "measure",
    "measure_points",
    "parameter_names",
    "FIELDS",
    "Geometry",
    "MESSAGES",
    "MonteCarloResult",
    "PARAMETER_NAMES",
    "PAPER_SPEC",
    "Sensitivity",
    "Solution",
    "Status",
    "case2_errors",
    "fds",
    "fds_start_pose",
    "ids",
    "ids_ideal",
    "joint_displacement",
    "leg_joints",
    "loop_residual",
    "paper_case2",
    "platform_rotation",
    "ranking",
    "sensitivity",
    "spherical_joints",
    "tolerance_spec",
    "ToleranceSpec",
    "with_errors",
    "with_parameters",
    "worst_case",
    "linear_covariance",
    "load_tolerance_spec",
    "montecarlo",
    "RunSettings",
    "parameters",
    "workspace_grid",
]

__version__ = "0.1.0"
