"""The fit's options, result and error, and its stopping rule (:func:`stop_reason`, :data:`STOP_REASONS`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..errors import ConfigError, FitError  # noqa: F401  (FitError re-exported: it lived here)
from ..mesh import HermiteMesh

#: Why a fit stopped (``metrics["stop_reason"]``).
STOP_REASONS = {
    "decrease": "the predicted remaining decrease fell below decrease_tol",
    "rms_change": "the data RMS changed by less than tol in a round",
    "rms_predicted": "another round would change the data RMS by less than tol (predicted)",
    "noise": "the data RMS reached the scan's noise level",
    "max_outer": "max_outer rounds were run",
    "stopped": "the caller's on_round hook stopped it (e.g. a run's own round budget)",
}
#: The reasons :func:`stop_reason` gives: a fit that stopped on one of them converged.
CONVERGED_REASONS = frozenset(STOP_REASONS) - {"max_outer", "stopped"}


@dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`fit_surface`.

    Weights are dimensionless (``smoothing_units="relative"``, the default): every prior is measured against
    the data term (mm²) through the model's length scale ℓ (:func:`facemorph.fit.objective.length_scale`: the
    tissue's mean thickness under the fitted faces), so one value serves any element size and unit. With
    ``smoothing_units="xi"`` the smoothing weights are the paper's (mm² per unit ξ) and the volume weights
    are in mm².
    """

    group: str = "skin"
    data: str = "surface"  # surface: point-to-surface, re-projected in the solve | point: fixed material points
    alpha: tuple[float, float] = (1e-2, 1e-2)  # first-order Sobolev weights of the surface (ξ₁, ξ₂ of the face)
    beta: tuple[float, float, float] = (1e-2, 1e-2, 1e-2)  # second-order weights (11, 12, 22)
    volume_smoothing: float = 1e-4  # Sobolev norm of the displacement over the volume (α = β)
    through_thickness: float = 0.0  # the displacement's gradient across the wall, over the volume
    displacement: float = 0.0  # the displacement itself, over the volume (rigid sliding costs something)
    smoothing_units: str = "relative"  # relative (dimensionless, × ℓ²) | xi (the paper's: mm² per unit ξ)
    volume_global: float = 0.0  # k of ((V − V₀)/V₀)² (× ℓ²)
    volume_local: float = 0.5  # k of ∫(J/J₀ − 1)² dV₀ / V₀ (× ℓ²; the default: pointwise incompressibility)
    attachment_weight: float = 1.0  # the attachments' share against the data (both are means)
    landmark_radius: float = 10.0  # mm: a landmark weighs as much as the data points within this radius of it
    landmark_loss: str = "cauchy"  # none | huber | cauchy | tukey: robust to a wrong landmark (IRLS per round)
    landmark_scale: float = 3.0  # mm: the landmark loss's knee
    fixed: tuple[str, ...] = ()  # node groups whose parameters are held fixed
    max_outer: int = 10  # ICP rounds at most
    max_inner: int = 20  # L-BFGS iterations per ICP round
    tol: float = 5e-3  # stop when the data RMS changed, or another round is predicted to change it, by less than this fraction
    # stop when the predicted remaining decrease is below this × F after a round: 0.1 % of F is a data RMS
    # change of at most ~0.05 %, ten times under tol (measured on the shells, the box and three real faces)
    decrease_tol: float = 1e-3
    noise: float | None = None  # mm: the scan's noise, if known; a data RMS at or below it stops the fit
    inner_tol: float = 1e-4  # stop an inner solve when its predicted remaining decrease is below this × F
    # (ten times tighter than decrease_tol: a round solves no closer than the fit's own stopping test needs)
    cutoff: float | None = None  # mm: points farther than this from the surface are ignored
    normal_angle: float | None = 60.0  # degrees: max angle between data normal and surface normal
    robust: str = "none"  # none | huber | cauchy | tukey (IRLS in the outer loop)
    robust_scale: float = 1.0  # mm
    exclude_boundary: bool | str = "auto"  # points whose closest point is on the group's free edge: True
    # excludes them, False keeps them, auto keeps those within edge_width noise widths of the surface
    edge_width: float = 3.0  # the auto rule's width, in robust noise widths of the interior points
    sliding: float = 1.0  # data="point" only: weight of a residual's tangential part (1: point-to-point)
    resolution: int = 8  # projection seed tessellation per face
    history_size: int = 20
    divergence_factor: float = 1e3  # objective above this × its initial value means divergence
    check_samples: int = 6  # per-direction samples for the inverted-element check
    preconditioner: str = "auto"  # auto | banded | sparse | dense | node (facemorph.fit.precondition)
    # The preconditioner's own Sobolev stiffness over the volume (α = β), as a fraction of the volume weights
    # (volume_local + volume_global; in the relative form whatever smoothing_units say): added to the
    # Gauss–Newton Hessian the preconditioner factors, not to the objective, so it changes the path and not
    # the minimum. It stands in for the curvature that the volume term's second-order part, 2k (J/J₀ − 1) ∂²J,
    # gives the modes Gauss–Newton sees as free (deep cross derivatives); none without a volume term.
    # Measured on the family: docs/design.md, "The solver".
    preconditioner_smoothing: float = 2e-3

    def __post_init__(self) -> None:
        for name in ("volume_global", "volume_local", "volume_smoothing", "through_thickness", "displacement",
                     "attachment_weight", "robust_scale", "inner_tol", "tol", "decrease_tol", "edge_width",
                     "divergence_factor", "landmark_radius", "landmark_scale", "preconditioner_smoothing"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"{name} must be a finite number >= 0, got {v}")
        for name in ("alpha", "beta"):
            if any(not math.isfinite(a) or a < 0 for a in getattr(self, name)):
                raise ConfigError(f"{name} must be finite numbers >= 0, got {getattr(self, name)}")
        for name in ("cutoff", "noise", "normal_angle"):
            v = getattr(self, name)
            if v is not None and (not math.isfinite(v) or v <= 0):
                raise ConfigError(f"{name} must be a finite number > 0 (or null), got {v}")
        if self.max_outer < 1 or self.max_inner < 1:
            raise ConfigError("max_outer and max_inner must be >= 1")
        if self.resolution < 1 or self.history_size < 1 or self.check_samples < 1:
            raise ConfigError("resolution, history_size and check_samples must be >= 1")
        if not 0.0 <= self.sliding <= 1.0:
            raise ConfigError(f"sliding must be in [0, 1], got {self.sliding}")
        if self.data not in ("surface", "point"):
            raise ConfigError(f"data must be surface or point, got {self.data!r}")
        if self.smoothing_units not in ("relative", "xi"):
            raise ConfigError(f"smoothing_units must be relative or xi, got {self.smoothing_units!r}")
        for name in ("robust", "landmark_loss"):
            if getattr(self, name) not in ("none", "huber", "cauchy", "tukey"):
                raise ConfigError(f"{name} must be none, huber, cauchy or tukey, got {getattr(self, name)!r}")
        for name in ("landmark_radius", "landmark_scale", "robust_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.exclude_boundary not in (True, False, "auto"):
            raise ConfigError(f"exclude_boundary must be true, false or auto, got {self.exclude_boundary!r}")
        from .precondition import KINDS

        if self.preconditioner not in KINDS:
            raise ConfigError(f"preconditioner must be one of {', '.join(KINDS)}, got {self.preconditioner!r}")


@dataclass
class FitResult:
    """A finished fit: the fitted mesh, its metrics and the per-iteration history."""

    mesh: HermiteMesh
    metrics: dict
    history: list[dict] = field(default_factory=list)
    options: FitOptions | None = None

    @property
    def converged(self) -> bool:
        """Whether the fit stopped on a convergence test (not on ``max_outer``)."""
        return bool(self.metrics.get("converged"))

    def summary(self) -> dict:
        return dict(self.metrics)


def predicted_rms_change(predicted_decrease: float, objective: float, data: float) -> float | None:
    """What another round could still change the data RMS by (relative), predicted: the remaining decrease
    ``predicted_decrease · objective`` (the round's Gauss–Newton model, relative to the objective) as if it
    all came off the data term ``data`` (≈ RMS²; δRMS/RMS ≈ δdata / 2 data). None without a data term."""
    if not (data > 0 and math.isfinite(data)):
        return None
    return predicted_decrease * abs(objective) / (2 * data)


def stop_reason(predicted_decrease: float, rms: float, rms_change: float, opts: FitOptions,
                rms_predicted: float | None = None) -> str | None:
    """The ICP stopping rule (:data:`STOP_REASONS`) for a round: ``"decrease"`` when the predicted remaining
    decrease (relative to the objective) is at most ``opts.decrease_tol``, ``"noise"`` when the data RMS (mm)
    has reached ``opts.noise``, ``"rms_change"`` when the data RMS changed by at most ``opts.tol``
    (relative), ``"rms_predicted"`` when another round is predicted to change it by at most ``opts.tol``
    (``rms_predicted``: :func:`predicted_rms_change`); None while the fit goes on. Tested in that order. The
    fit's rounds apply it (:class:`~facemorph.fit.rounds.FitRounds`) and so does a run judging a stored round
    (``facemorph.runs.rounds.converged_under``)."""
    if predicted_decrease <= opts.decrease_tol:
        return "decrease"
    if opts.noise is not None and rms <= opts.noise:
        return "noise"
    if rms_change <= opts.tol:
        return "rms_change"
    if rms_predicted is not None and rms_predicted <= opts.tol:
        return "rms_predicted"
    return None
