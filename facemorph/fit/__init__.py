"""Fitting: volume-preserving surface fits, ICP rounds × a preconditioned L-BFGS solve (the paper's §II.A).

Holds :mod:`.projection` (closest points, inverse map), :mod:`.objective` (the terms), :mod:`.precondition`
(Gauss–Newton factors), :mod:`.lbfgs` and, in the order a fit uses them, options → problem → data, landmarks
→ hessian → rounds → drivers (``fit_surface[s]``); docs/design.md, "The solver". Torch and numpy only. Private
names are re-exported for the tests; patch a constant where it is defined (``facemorph.fit.rounds``).
"""

from .data import _data_blocks as _data_blocks
from .data import _metric as _metric
from .data import _projector_vectors as _projector_vectors
from .data import projection_metrics
from .drivers import fit_surface, fit_surfaces
from .hessian import GN_ORDER as GN_ORDER
from .hessian import REFACTOR_FLOPS as REFACTOR_FLOPS
from .landmarks import Landmarks, landmark_report
from .options import CONVERGED_REASONS, STOP_REASONS, FitError, FitOptions, FitResult, predicted_rms_change, stop_reason
from .problem import _prepare as _prepare
from .problem import free_rows
from .rounds import FEASIBILITY_MARGIN as FEASIBILITY_MARGIN
from .rounds import FitRounds

__all__ = ["CONVERGED_REASONS", "STOP_REASONS", "FitError", "FitOptions", "FitResult", "FitRounds", "Landmarks", "fit_surface", "predicted_rms_change",
           "fit_surfaces", "free_rows", "landmark_report", "projection_metrics", "stop_reason"]
