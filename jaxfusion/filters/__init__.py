"""Filters and smoothers for any :class:`~jaxfusion.NonlinearGaussianSSM`.

- :func:`ekf`, :func:`eks`: extended Kalman filter and extended RTS smoother (offline, scan).
- :func:`ekf_init`, :func:`ekf_step`, :class:`EKFState`: the same EKF step, one sample at a time.
- :func:`measurement_update`, :func:`predict`: the pure building blocks (also used by the
  particle filter's EKF proposal).
"""

from ._core import measurement_update as measurement_update
from ._core import predict as predict
from .ekf import EKFState as EKFState
from .ekf import ekf as ekf
from .ekf import ekf_init as ekf_init
from .ekf import ekf_step as ekf_step
from .eks import eks as eks

# Particle filter (filters/particle.py) and linear observer (filters/linear_observer.py)
# exports are added below by their authors.
