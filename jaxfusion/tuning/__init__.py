"""Noise covariances: R from data, Q by gradient optimisation (Alt. 1), by EM and by Alt. 2.

All Q methods share one jitted EKF/EKS likelihood (:mod:`.likelihood`).
:func:`fit` identifies any model parameters (a robot's, the accelerometer mount, Q, R) by
maximum likelihood or MAP through the EKF, with standard errors and an identifiability report
(:class:`FitResult`); :func:`sensitivity` gives the normalised derivatives of the
log-likelihood and of an output error with respect to each parameter.
"""

from ._em import EMResult as EMResult
from ._em import alt2 as alt2
from ._em import em as em
from ._em import em_batch as em_batch
from ._em import q_update as q_update
from ._fit import FitResult as FitResult
from ._fit import Identifiability as Identifiability
from ._fit import fit as fit
from ._fit import identifiability as identifiability
from ._sensitivity import Sensitivity as Sensitivity
from ._sensitivity import sensitivity as sensitivity
from .covariance import estimate_R as estimate_R
from .likelihood import negative_log_likelihood as negative_log_likelihood
from .likelihood import output_error as output_error
from .likelihood import with_Q as with_Q
from .optimise import OptimiseResult as OptimiseResult
from .optimise import make_loss as make_loss
from .optimise import optimise_Q as optimise_Q
from .optimise import run_optimiser as run_optimiser
from .parameterisation import CovarianceParam as CovarianceParam
from .parameterisation import block_mask as block_mask
from .parameterisation import from_matrix as from_matrix
