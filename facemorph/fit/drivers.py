"""The fit's entry points: :func:`fit_surface` (one subject) and :func:`fit_surfaces` (B subjects of one
template as one batched problem)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor

from ..mesh import HermiteMesh
from .landmarks import Landmarks
from .options import FitError, FitOptions, FitResult
from .problem import free_rows
from .rounds import FitRounds


# ---------------------------------------------------------------------------------------------- drivers
def fit_surface(
    mesh: HermiteMesh,
    points: Tensor,
    options: FitOptions | None = None,
    *,
    weights: Tensor | None = None,
    normals: Tensor | None = None,
    attachments: tuple[Tensor, Tensor, Tensor] | None = None,
    landmarks: Landmarks | None = None,
    truth: Callable[[HermiteMesh], float] | None = None,
    callback: Callable[[dict], None] | None = None,
    initial: Tensor | None = None,
    device=None,
    dtype: torch.dtype | None = None,
    threads: int | str | None = "auto",
    progress: bool = False,
    on_round: Callable[[dict, Tensor], bool | None] | None = None,
) -> FitResult:
    """Fit ``mesh``'s face group to ``points`` with volume preservation.

    Args:
        mesh: the reference (initial) mesh, a volume mesh with the face group ``options.group``.
        points: ``(N, 3)`` data points in the mesh's frame (mm).
        weights: optional ``(N,)`` per-point weights (≥ 0).
        normals: optional ``(N, 3)`` data normals for the normal-compatibility test.
        attachments: optional ``(elements (A,), xi (A, 3), targets (A, 3))``: material points pulled to targets.
        landmarks: optional :class:`Landmarks`: the model's named material points pulled to the subject's
            landmarks, each weighing as the data near it, through a robust loss; ``metrics["landmarks"]``
            reports their errors before and after.
        truth: optional function of the fitted mesh returning a material-point RMS error (recorded per round).
        callback: called with each history record (a dict) after every outer iteration.
        initial: optional ``(P, 3)`` parameters to start from (e.g. a checkpoint of an earlier round) while
            ``mesh`` stays the reference of the volume and smoothing terms; held rows keep ``mesh``'s values.
            ``metrics["rms_initial"]`` is always the reference's, ``metrics["rms_start"]`` the start's.
        device, dtype: where and in what precision to fit (default: the mesh's). The result is on that
            device in that dtype; in float32 the preconditioner and the tolerances are float32's too.
        threads: torch and BLAS threads for the fit (see :func:`fit_surfaces`).
        progress: show a progress bar of the rounds (``tqdm.auto``: a widget in a notebook).
        on_round: called after every round (after ``callback``) with its record and the parameters
            ``(P, 3)`` it ended at (detached): where to checkpoint. Returning True stops the fit there
            (``stop_reason`` ``"stopped"``).

    Returns:
        a :class:`FitResult` with the fitted mesh (same topology, ids and groups); ``metrics["converged"]``
        and ``metrics["stop_reason"]`` (:data:`STOP_REASONS`) say why it stopped.

    Raises:
        MeshError: bad input (NaN points, missing group, no usable data).
        FitError: the fit diverged or inverted an element.
    """
    (res,) = fit_surfaces(
        mesh,
        [points],
        options,
        weights=None if weights is None else [weights],
        normals=None if normals is None else [normals],
        attachments=None if attachments is None else [attachments],
        landmarks=None if landmarks is None else [landmarks],
        truth=None if truth is None else [truth],
        callback=None if callback is None else (lambda b, rec: callback(rec)),
        initial=None if initial is None else [initial],
        device=device,
        dtype=dtype,
        threads=threads,
        progress=progress,
        on_round=None if on_round is None else (lambda b, rec, u, _proj: on_round(rec, u)),
    )
    if isinstance(res, BaseException):
        raise res
    return res


def fit_surfaces(
    mesh: HermiteMesh,
    points: Sequence[Tensor],
    options: FitOptions | None = None,
    *,
    weights: Sequence[Tensor | None] | None = None,
    normals: Sequence[Tensor | None] | None = None,
    attachments: Sequence[tuple[Tensor, Tensor, Tensor] | None] | None = None,
    landmarks: Sequence[Landmarks | None] | None = None,
    truth: Sequence[Callable[[HermiteMesh], float] | None] | None = None,
    callback: Callable[[int, dict], None] | None = None,
    initial: Sequence[Tensor | None] | None = None,
    device=None,
    dtype: torch.dtype | None = None,
    measure_reference: bool = True,
    threads: int | str | None = "auto",
    progress: bool = False,
    on_round: Callable[[int, dict, Tensor, dict], bool | None] | None = None,
    initial_projection: Sequence[Mapping[str, Tensor] | None] | None = None,
) -> list[FitResult | FitError]:
    """Fit one template to B subjects' points as one batched problem (the leading batch dimension of the
    parameters): one projection, one objective evaluation and one inner solver call serve all subjects.

    Subjects are independent: each has its own data weights, attachment points, preconditioner, L-BFGS
    history and line search (:mod:`facemorph.fit.lbfgs`), stopping test and failure checks. A subject that
    converges or fails is held fixed while the others go on; a failure (divergence, inverted elements) is
    returned in its place as a :class:`FitError` and does not stop the others.

    Args are as for :func:`fit_surface`, each one a sequence with one entry per subject (``None`` entries
    allowed); ``callback(b, record)`` is called after each subject's round. ``measure_reference`` is kept for
    callers of earlier versions: the data are always projected onto the reference (the points in use are
    decided there), and ``rms_initial`` is always the reference's.

    ``threads``: torch and BLAS threads for the fit (:func:`facemorph.threads.resolve`; ``"auto"``: one
    unless the problem is large and cores are free; ``None``: the current settings), restored after.
    ``progress``: a progress bar of the rounds (``tqdm.auto``). ``on_round(b, record, params, projection)``:
    called after each subject's round with the parameters ``(P, 3)`` it ended at and the exact projection of
    its points there (a dict of :class:`~facemorph.fit.projection.Projection`'s fields, ``N`` rows each); True
    stops that subject (a batch of runs checkpoints every round there and stops each at its own round
    budget). ``initial_projection``: per subject, that projection for its ``initial`` parameters: the fit then
    starts from it instead of projecting afresh, and goes on exactly as the fit that checkpointed it would
    have (a fresh projection is seeded by the reference's, not by the rounds before, and can differ in the
    last digits: 1e-5 mm in the end).

    Returns:
        one :class:`FitResult` or :class:`FitError` per subject, in order.

    Raises:
        MeshError: bad input (NaN points, missing group, no usable data for a subject: named by index).
    """
    from ..resources import pooled_memory
    from ..threads import limited, resolve

    opts = options or FitOptions()
    n_unknowns = 3 * len(free_rows(mesh, opts.fixed)) if opts.fixed else 3 * mesh.n_params
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=opts.max_outer, desc="fit", unit="round", leave=True)
        inner_cb = callback

        def callback(b, rec, _cb=inner_cb):  # the bar wraps the caller's callback
            if b == 0:
                bar.update(1)
                bar.set_postfix(rms=f"{rec['rms']:.4g}", dV=f"{rec['volume_change_percent']:+.3g}%")
            if _cb is not None:
                _cb(b, rec)
    try:
        with limited(resolve(threads, n_unknowns)), pooled_memory():
            rounds = FitRounds(mesh, points, opts, weights=weights, normals=normals, attachments=attachments,
                               landmarks=landmarks, truth=truth, callback=callback, initial=initial, device=device,
                               dtype=dtype, on_round=on_round, initial_projection=initial_projection)
            for _ in range(opts.max_outer):
                if rounds.step():
                    break
            return rounds.results()
    finally:
        if bar is not None:
            bar.close()
