"""The flexible two-link robot and its accelerometer, as pure JAX functions of parameters.

``TwoLinkFlexible`` holds the parameters (an ``eqx.Module`` of arrays, defaults in
:mod:`.params`); every model quantity is a function ``fn(robot, ...)``.
"""

from . import sixaxis as sixaxis
from ._accelerometer import accelerometer as accelerometer
from ._accelerometer import (
    arm_acceleration_from_accelerometer as arm_acceleration_from_accelerometer,
)
from ._accelerometer import sensor_rotation as sensor_rotation
from .dynamics import arm_acceleration as arm_acceleration
from .dynamics import coriolis as coriolis
from .dynamics import damping as damping
from .dynamics import friction as friction
from .dynamics import gravity as gravity
from .dynamics import kinetic_energy as kinetic_energy
from .dynamics import mass_matrix as mass_matrix
from .dynamics import mass_matrix_inverse as mass_matrix_inverse
from .dynamics import motor_acceleration as motor_acceleration
from .dynamics import motor_mass_matrix as motor_mass_matrix
from .dynamics import potential_energy as potential_energy
from .dynamics import rigid_inverse_dynamics as rigid_inverse_dynamics
from .dynamics import spring as spring
from .dynamics import spring_inverse as spring_inverse
from .dynamics import state_derivative as state_derivative
from .dynamics import static_state as static_state
from .kinematics import elbow as elbow
from .kinematics import inverse_kinematics as inverse_kinematics
from .kinematics import sensor_jacobian as sensor_jacobian
from .kinematics import sensor_jacobian_dot as sensor_jacobian_dot
from .kinematics import sensor_point as sensor_point
from .kinematics import tcp as tcp
from .kinematics import tcp_jacobian as tcp_jacobian
from .kinematics import tcp_jacobian_dot as tcp_jacobian_dot
from .params import TwoLinkFlexible as TwoLinkFlexible
