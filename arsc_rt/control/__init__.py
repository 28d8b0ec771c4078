"""Pure-numpy core of the adaptive robust servocontroller (ARSC).

No I/O, no clock, no logging: every function is deterministic and works on
numpy arrays.  See ``docs/arsc.md`` for the notation.
"""

from .arsc import AdaptiveServo, ControlStep, GainRequest
from .charpoly import charpoly, charpoly_batch, charpoly_jacobian, charpoly_minors, poly_from_roots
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
from .internal_model import InternalModel
from .solver import (
    PlacementResult,
    desired_coefficients,
    DesiredCoefficients,
    place_poles_theta,
    unit_perturbation_jacobian,
)
from .structure import ClosedLoop, GainStructure

__all__ = [
    "AcceptancePolicy",
    "AdaptiveServo",
    "AssumptionReport",
    "compensator_radius",
    "process_gain_mask",
    "robust_radius",
    "ClosedLoop",
    "ControlError",
    "ControlStep",
    "DimensionError",
    "FitResult",
    "StructureChoice",
    "fit_records",
    "residual_whiteness",
    "select_structure",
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
    "Verdict",
    "assumption_report",
    "charpoly",
    "charpoly_batch",
    "charpoly_jacobian",
    "charpoly_minors",
    "desired_coefficients",
    "excitation_signal",
    "fit_initial",
    "jury_stable",
    "output_matrix",
    "DesiredCoefficients",
    "place_poles_theta",
    "poly_from_roots",
    "realize",
    "regression_matrix",
    "split_theta",
    "theta_from_matrices",
    "transmission_zeros",
    "unit_perturbation_jacobian",
]
