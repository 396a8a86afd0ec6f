"""fitting: recover material parameters (rho, rho_s, p, eta, ...) from target images.

Built on jaxrt's public API and optimistix: residuals per pixel and channel, forward-mode
Jacobians of the renderer, smooth reparameterisations for the constraints, and standard
errors with identifiability warnings at the solution.
"""

from ._fit import SOLVERS as SOLVERS
from ._result import FitResult as FitResult
from ._result import Iteration as Iteration
from ._fit import fit as fit
from ._params import Constraint as Constraint
from ._params import FitError as FitError
from ._params import default_constraint as default_constraint
from ._report import table as table

__all__ = ["fit", "FitResult", "FitError", "Iteration", "SOLVERS", "Constraint", "default_constraint", "table"]
