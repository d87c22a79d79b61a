"""Filters and smoothers for any :class:`~jaxfusion.NonlinearGaussianSSM`.

- :func:`ekf`, :func:`eks`: extended Kalman filter and extended RTS smoother (offline, scan).
  ``square_root=True`` selects their square-root (Cholesky-factor) forms.
- :func:`ekf_init`, :func:`ekf_step`, :class:`EKFState`: the same EKF step, one sample at a time.
- :func:`ekf_online`, :class:`OnlineEKF`: that step compiled ahead of time, model frozen in
  (lowest latency in a robot loop).
- :func:`measurement_update`, :func:`predict`: the pure building blocks (also used by the
  particle filter's EKF proposal).
- :func:`sigma_point_filter`, :func:`sigma_point_smoother` (any rule; ``square_root=True`` for
  the Cholesky-factor form), :func:`ukf`, :func:`uks` (the unscented rule),
  :func:`sigma_point_init`, :func:`sigma_point_step` (online); the rules :class:`Unscented`,
  :class:`Cubature`, :class:`GaussHermite` (base :class:`SigmaPointRule`) and
  :func:`statistical_linearisation`, :func:`sigma_points`.
- :func:`iekf`, :func:`ieks`, :func:`ipls`: iterated EKF (Gauss–Newton measurement updates),
  iterated extended RTS smoother (Gauss–Newton on the trajectory, optional Levenberg–Marquardt
  ``damping``) and iterated posterior-linearisation smoother (any rule); their derivatives are
  those of the fixed point (implicit-function theorem, memory independent of ``num_iter``).
- :func:`particle_filter`, :func:`pf_init`, :func:`pf_step`, :class:`ParticleFilterState`,
  :class:`ParticleFilterResult`: particle filter; proposals :class:`EKFProposal`
  (``linearise_at="particles" | "mean"``) and :class:`Bootstrap`; resampling schemes
  :func:`systematic`, :func:`stratified`, :func:`multinomial` (or any callable
  ``(key, log_weights, n) -> indices``).
- :func:`pf_online`, :class:`OnlinePF`: that step compiled ahead of time, model frozen in.
- :func:`place_poles`, :func:`design_observer`, :func:`linear_observer`,
  :func:`observer_init`, :func:`observer_step`: the linear pole-placement observer (OBS6).
- :func:`check_finite`, :func:`first_nonfinite`, :class:`DivergenceError`: whether a run
  diverged.  No filter stops or warns on its own: a diverged run (a wild input, a sample time
  beyond the model's stability limit, a bad prior) returns NaN or inf means and covariances
  from some sample on, and ``check_finite(result)`` raises a ``ValueError`` naming the first.
"""

from ._core import measurement_update as measurement_update
from ._core import predict as predict
from ._divergence import DivergenceError as DivergenceError
from ._divergence import check_finite as check_finite
from ._divergence import first_nonfinite as first_nonfinite
from ._ekf import EKFState as EKFState
from ._ekf import OnlineEKF as OnlineEKF
from ._ekf import ekf as ekf
from ._ekf import ekf_init as ekf_init
from ._ekf import ekf_online as ekf_online
from ._ekf import ekf_step as ekf_step
from ._eks import eks as eks
from ._ipls import ipls as ipls
from ._iterated import iekf as iekf
from ._iterated import ieks as ieks
from ._linear_observer import LinearObserver as LinearObserver
from ._linear_observer import ObserverState as ObserverState
from ._linear_observer import OnlineObserver as OnlineObserver
from ._linear_observer import linear_observer as linear_observer
from ._linear_observer import observer_init as observer_init
from ._linear_observer import observer_online as observer_online
from ._linear_observer import observer_step as observer_step
from ._particle import Bootstrap as Bootstrap
from ._particle import EKFProposal as EKFProposal
from ._particle import OnlinePF as OnlinePF
from ._particle import ParticleFilterResult as ParticleFilterResult
from ._particle import ParticleFilterState as ParticleFilterState
from ._particle import multinomial as multinomial
from ._particle import particle_filter as particle_filter
from ._particle import pf_init as pf_init
from ._particle import pf_online as pf_online
from ._particle import pf_step as pf_step
from ._particle import stratified as stratified
from ._particle import systematic as systematic
from ._pole_placement import default_poles as default_poles
from ._pole_placement import design_observer as design_observer
from ._pole_placement import linear_observer_from_model as linear_observer_from_model
from ._pole_placement import place_poles as place_poles
from ._sigma_point import sigma_point_filter as sigma_point_filter
from ._sigma_point import sigma_point_init as sigma_point_init
from ._sigma_point import sigma_point_smoother as sigma_point_smoother
from ._sigma_point import sigma_point_step as sigma_point_step
from ._sigma_point import ukf as ukf
from ._sigma_point import uks as uks
from ._sigma_rules import Cubature as Cubature
from ._sigma_rules import GaussHermite as GaussHermite
from ._sigma_rules import SigmaPointRule as SigmaPointRule
from ._sigma_rules import Unscented as Unscented
from ._sigma_rules import sigma_points as sigma_points
from ._sigma_rules import statistical_linearisation as statistical_linearisation
