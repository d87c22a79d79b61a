"""jaxfusion: differentiable state estimation in JAX for flexible industrial robots.

Public face (DESIGN.md §7)::

    import jaxfusion as jf
    model = jf.NonlinearGaussianSSM(f, h, Q, R, m0, P0, G=None)
    fr = jf.ekf(model, ys, us)
    sr = jf.eks(model, ys, us)
    fr = jf.ukf(model, ys, us)  # or jf.sigma_point_filter(model, ys, us, jf.filters.Cubature())
    out = jf.monte_carlo(fn, batch)  # fn over the batch's leading axis, on every device

The package never changes global JAX settings on import; enable float64 yourself with
``jax.config.update("jax_enable_x64", True)`` when you want it (the CLI does).
"""

from . import calibration as calibration
from . import filters as filters
from . import models as models
from . import robot as robot
from . import sim as sim
from . import tuning as tuning
from ._monte_carlo import monte_carlo as monte_carlo
from .filters import ekf as ekf
from .filters import eks as eks
from .filters import iekf as iekf
from .filters import ieks as ieks
from .filters import ipls as ipls
from .filters import particle_filter as particle_filter
from .filters import sigma_point_filter as sigma_point_filter
from .filters import sigma_point_smoother as sigma_point_smoother
from .filters import ukf as ukf
from .filters import uks as uks
from .ssm import FilterResult as FilterResult
from .ssm import NonlinearGaussianSSM as NonlinearGaussianSSM
from .ssm import SmootherResult as SmootherResult

__version__ = "0.1.0"
