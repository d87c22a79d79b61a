"""Accelerometer calibration: orientation and scale from static gravity readings, position
from a constant-speed rotation of axis 1, rotation metrics, simulation and log files
(DESIGN.md §6).

    import jaxfusion.calibration as cal
    fit = cal.fit_orientation(rho_a, rho_s)            # R, kappa, rho0 (+ uncertainty)
    pos = cal.fit_position(robot, q, acc, omega, fit)  # l (+ covariance)
    cal.rotation_angle(R_nominal, fit.R)               # rad
    dpos, dangle = cal.planar_from_sixaxis(nominal, mount)  # six-axis -> planar mount error
    result = cal.calibrate_from_file("log.csv"); print(cal.format_calibration(result))
"""

from .io import CalibrationData as CalibrationData
from .io import CalibrationResult as CalibrationResult
from .io import calibrate as calibrate
from .io import calibrate_from_file as calibrate_from_file
from .io import format_calibration as format_calibration
from .io import load_calibration_data as load_calibration_data
from .io import save_calibration_data as save_calibration_data
from .io import write_calibration_example as write_calibration_example
from .orientation import OrientationFit as OrientationFit
from .orientation import fit_orientation as fit_orientation
from .orientation import orientation_residuals as orientation_residuals
from .planar import LinkAxes as LinkAxes
from .planar import link2_axes as link2_axes
from .planar import planar_from_sixaxis as planar_from_sixaxis
from .planar import sixaxis_from_planar as sixaxis_from_planar
from .position import PositionFit as PositionFit
from .position import axis1_speed as axis1_speed
from .position import fit_position as fit_position
from .position import position_system as position_system
from .rotations import matrix_from_quaternion as matrix_from_quaternion
from .rotations import matrix_from_rotvec as matrix_from_rotvec
from .rotations import quaternion_from_matrix as quaternion_from_matrix
from .rotations import rotation_angle as rotation_angle
from .rotations import rotvec_from_matrix as rotvec_from_matrix
from .rotations import skew as skew
from .simulate import AccelerometerErrors as AccelerometerErrors
from .simulate import RotationExperiment as RotationExperiment
from .simulate import StaticExperiment as StaticExperiment
from .simulate import rotation_configs as rotation_configs
from .simulate import seed_mounts as seed_mounts
from .simulate import simulate_rotation as simulate_rotation
from .simulate import simulate_static as simulate_static
from .simulate import static_poses as static_poses
from .simulate import true_calibration as true_calibration
