"""Pure-numpy core of the adaptive robust servocontroller (ARSC).

No I/O, no clock, no logging: every function is deterministic and works on
numpy arrays.  See ``docs/arsc.md`` for the notation.
"""

from .arsc import AdaptiveServo, ControlStep, GainRequest
from .charpoly import (
    charpoly,
    charpoly_batch,
    charpoly_jacobian,
    charpoly_minors,
    poly_from_roots,
)
from .checks import (
    AssumptionReport,
    assumption_report,
    compensator_radius,
    jury_stable,
    process_gain_mask,
    robust_radius,
    transmission_zeros,
)
from .controller import ServoController
from .errors import (
    ControlError,
    DimensionError,
    GainRejectedError,
    GainStructureError,
    InvalidParameterError,
    NonFiniteError,
    PoleError,
)
from .internal_model import InternalModel
from .learning import (
    FitResult,
    StructureChoice,
    excitation_signal,
    fit_initial,
    fit_records,
    regression_matrix,
    residual_whiteness,
    select_structure,
)
from .model import ModelStructure, Regressor
from .policy import AcceptancePolicy, Verdict
from .realization import output_matrix, realize, split_theta, theta_from_matrices
from .rls import RLSEstimator, RLSUpdate
from .solver import (
    DesiredCoefficients,
    PlacementResult,
    desired_coefficients,
    place_poles_theta,
    unit_perturbation_jacobian,
)
from .structure import ClosedLoop, GainStructure

__all__ = [
    "AcceptancePolicy",
    "AdaptiveServo",
    "AssumptionReport",
    "ClosedLoop",
    "ControlError",
    "ControlStep",
    "DesiredCoefficients",
    "DimensionError",
    "FitResult",
    "GainRejectedError",
    "GainRequest",
    "GainStructure",
    "GainStructureError",
    "InternalModel",
    "InvalidParameterError",
    "ModelStructure",
    "NonFiniteError",
    "PlacementResult",
    "PoleError",
    "RLSEstimator",
    "RLSUpdate",
    "Regressor",
    "ServoController",
    "StructureChoice",
    "Verdict",
    "assumption_report",
    "charpoly",
    "charpoly_batch",
    "charpoly_jacobian",
    "charpoly_minors",
    "compensator_radius",
    "desired_coefficients",
    "excitation_signal",
    "fit_initial",
    "fit_records",
    "jury_stable",
    "output_matrix",
    "place_poles_theta",
    "poly_from_roots",
    "process_gain_mask",
    "realize",
    "regression_matrix",
    "residual_whiteness",
    "robust_radius",
    "select_structure",
    "split_theta",
    "theta_from_matrices",
    "transmission_zeros",
    "unit_perturbation_jacobian",
]
