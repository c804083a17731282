"""rpsjax: batched, differentiable kinematics of the 3-RPS parallel manipulator.

Importing rpsjax turns on JAX's float64 mode (``jax_enable_x64``), since the solver's
tolerances are meant for float64. To work in float32 anyway, turn it off again after the
import; rpsjax then warns once and scales its tolerances to float32.

The public API is what this module exports (``__all__``), with :mod:`rpsjax.testing`, the
paper's study (:mod:`rpsjax.study`, :mod:`rpsjax.plots`) and the command (:mod:`rpsjax.cli`);
the modules whose names start with ``_`` are private and may change between versions.
"""

import jax

jax.config.update("jax_enable_x64", True)

from ._assembly import (  # noqa: E402
    MODES as MODES,
    Assemblies as Assemblies,
    fds_all as fds_all,
)
from ._cache import (  # noqa: E402
    default_cache_dir as default_cache_dir,
    enable_compilation_cache as enable_compilation_cache,
)
from ._calibration import (  # noqa: E402
    Calibration as Calibration,
    CalibrationStudy as CalibrationStudy,
    Design as Design,
    Identifiability as Identifiability,
    calibrate as calibrate,
    calibration_study as calibration_study,
    design_calibration as design_calibration,
    estimate_frames as estimate_frames,
    identifiability as identifiability,
    parameter_names as parameter_names,
)
from ._compensation import (  # noqa: E402
    Compensation as Compensation,
    compensate as compensate,
    compensate_path as compensate_path,
    path_problems as path_problems,
)
from ._frames import (  # noqa: E402
    FRAME_NAMES as FRAME_NAMES,
    Frames as Frames,
    measure as measure,
    measure_points as measure_points,
)
from ._geometry import (  # noqa: E402
    FIELDS as FIELDS,
    Geometry as Geometry,
    case2_errors as case2_errors,
    paper_case2 as paper_case2,
    parameters as parameters,
    with_errors as with_errors,
    with_parameters as with_parameters,
)
from ._geometry import (  # noqa: E402
    NAMES as PARAMETER_NAMES,
)
from ._kinematics import (  # noqa: E402
    joint_displacement as joint_displacement,
    leg_joints as leg_joints,
    loop_residual as loop_residual,
    platform_rotation as platform_rotation,
    spherical_joints as spherical_joints,
)
from ._limits import (  # noqa: E402
    LimitCheck as LimitCheck,
    Limits as Limits,
    check_limits as check_limits,
)
from ._lm import (  # noqa: E402
    MESSAGES as MESSAGES,
    Status as Status,
)
from ._monte_carlo import (  # noqa: E402
    MonteCarloResult as MonteCarloResult,
    montecarlo as montecarlo,
    workspace_grid as workspace_grid,
)
from ._runs import (  # noqa: E402
    RunSettings as RunSettings,
)
from ._solve import (  # noqa: E402
    Solution as Solution,
    fds as fds,
    fds_start_pose as fds_start_pose,
    ids as ids,
    ids_ideal as ids_ideal,
)
from ._workspaces import (  # noqa: E402
    PathCheck as PathCheck,
    Workspace as Workspace,
    WorkspaceStudy as WorkspaceStudy,
    check_path as check_path,
    workspace as workspace,
    workspace_study as workspace_study,
)
from ._tolerance import (  # noqa: E402
    PAPER_SPEC as PAPER_SPEC,
    Sensitivity as Sensitivity,
    ToleranceSpec as ToleranceSpec,
    linear_covariance as linear_covariance,
    load_tolerance_spec as load_tolerance_spec,
    ranking as ranking,
    sensitivity as sensitivity,
    tolerance_spec as tolerance_spec,
    worst_case as worst_case,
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
