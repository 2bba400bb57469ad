"""Volume-preserving surface fitting: ICP rounds × a preconditioned L-BFGS inner solve (the paper's §II.A).

The objective, the rounds and the stopping rule: docs/design.md ("The fitting objective", "The solver").
One module a part, in the order a fit uses them: options → problem (the fixed set-up) → data and landmarks
(the data terms) → hessian (the preconditioner) → rounds (the loop) → drivers (``fit_surface[s]``).
The private names below are re-exported for the tests; a constant is read where it is defined (patch
``facemorph.fit.rounds.FEASIBILITY_MARGIN``, not ``facemorph.fit.FEASIBILITY_MARGIN``).
"""

from .data import _data_blocks as _data_blocks
from .data import _metric as _metric
from .data import _projector_vectors as _projector_vectors
from .data import projection_metrics
from .drivers import fit_surface, fit_surfaces
from .hessian import GN_ORDER as GN_ORDER
from .hessian import REFACTOR_FLOPS as REFACTOR_FLOPS
from .landmarks import Landmarks, landmark_report
from .options import STOP_REASONS, FitError, FitOptions, FitResult, predicted_rms_change, stop_reason
from .problem import _prepare as _prepare
from .problem import free_rows
from .rounds import FEASIBILITY_MARGIN as FEASIBILITY_MARGIN
from .rounds import FitRounds

__all__ = ["STOP_REASONS", "FitError", "FitOptions", "FitResult", "FitRounds", "Landmarks", "fit_surface", "predicted_rms_change",
           "fit_surfaces", "free_rows", "landmark_report", "projection_metrics", "stop_reason"]
