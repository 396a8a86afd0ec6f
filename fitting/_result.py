"""What a fit returns: :class:`FitResult`, and :class:`Iteration`, what its callback receives."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Optional


class Iteration(NamedTuple):
    """What the callback receives after every solver step."""

    step: int
    loss: float  # 0.5 * sum of squared residuals at the current iterate
    grad_norm: float  # 2-norm of the loss gradient in the solver's (unconstrained) variables
    step_size: float  # 2-norm of the change of the iterate in the solver's variables (0: rejected)
    elapsed: float  # seconds since the fit started
    values: dict  # current values by parameter path, user units


@dataclass
class FitResult:
    """The outcome of :func:`fit`. Values are by parameter path: a number, or a list of 3 for a colour."""

    recovered: dict
    initial: dict
    stderr: dict  # None where not determined
    loss_history: list  # loss at the start, then after each step
    grad_norm_history: list
    step_size_history: list
    elapsed_history: list
    steps: int
    wall_time_s: float
    solver: str
    result: str  # optimistix's RESULTS as text ("successful", "nonlinear_max_steps_reached: ...", "interrupted")
    success: bool
    warnings: list
    cond: Optional[float]  # condition number of J^T J in user units (None if singular)
    cond_scaled: Optional[float]  # ... with each parameter scaled by 10% of its value (scale-free)
    covariance: Optional[list]  # k x k over `components`, user units
    components: list  # names of the scalar unknowns (colours split into channels)
    sigma: Optional[float]  # residual noise level used for the standard errors
    n_residuals: int  # residual entries that count (unmasked, weight > 0)
    residual_images: list = field(repr=False, default_factory=list)  # sqrt(w) (render - target) per view
    history_values: list = field(repr=False, default_factory=list)  # values by path after each step
    edge_grad: list = field(default_factory=list)  # paths differentiated as the pixel (see fit's edge_grad)
    timing: dict = field(default_factory=dict)  # where the time went (see fit)
    unseen: dict = field(default_factory=dict)  # per fitted texture: (H, W) bool, texels no view sees

    @property
    def loss(self) -> float:
        return self.loss_history[-1]

    def to_dict(self) -> dict:
        """The JSON-ready summary (no images)."""
        return {
            "recovered": self.recovered, "stderr": self.stderr, "initial": self.initial,
            "iterations": self.steps, "wall_time_s": self.wall_time_s, "loss_history": self.loss_history,
            "grad_norm_history": self.grad_norm_history, "step_size_history": self.step_size_history,
            "elapsed_history": self.elapsed_history, "solver": self.solver, "result": self.result,
            "success": self.success, "warnings": self.warnings, "loss": self.loss, "cond": self.cond,
            "cond_scaled": self.cond_scaled, "covariance": self.covariance, "components": self.components,
            "sigma": self.sigma, "n_residuals": self.n_residuals, "edge_grad": self.edge_grad,
            "timing": self.timing,
        }
