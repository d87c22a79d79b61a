"""The four estimation models of DESIGN.md §4, each a builder returning a
:class:`~jaxfusion.NonlinearGaussianSSM`, plus data helpers and discretisation analysis.

All four put ``q_a`` first in the state, so :func:`tcp_from_states` serves every model.
:func:`robot_params` selects the robot's physical parameters by name for
:func:`jaxfusion.tuning.fit` (starting values and the matching model-1 build).
"""

from . import discretisation as discretisation
from ._acceleration_input import acceleration_input as acceleration_input
from ._linear_acceleration_input import acceleration_input_signal as acceleration_input_signal
from ._linear_acceleration_input import continuous_matrices as continuous_matrices
from ._linear_acceleration_input import linear_acceleration_input as linear_acceleration_input
from ._linear_dynamics import linear_dynamics as linear_dynamics
from ._linear_dynamics import triple_integrator as triple_integrator
from ._nonlinear import nonlinear as nonlinear
from ._robot_params import ROBOT_PARAMS as ROBOT_PARAMS
from ._robot_params import RobotBuild as RobotBuild
from ._robot_params import robot_params as robot_params
from ._robot_params import robot_with as robot_with
from ._robot_params import with_payload as with_payload
from .data import MODEL_NAMES as MODEL_NAMES
from .data import TCPOutput as TCPOutput
from .data import model_data as model_data
from .data import motor_angle_tcp as motor_angle_tcp
from .data import tcp_from_states as tcp_from_states

BUILDERS = {
    "nonlinear": nonlinear,
    "linear_dynamics": linear_dynamics,
    "acceleration_input": acceleration_input,
    "linear_acceleration_input": linear_acceleration_input,
}
