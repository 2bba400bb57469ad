"""The registration pipeline: :class:`RegistrationOptions` and :func:`register` (landmarks, then ICP)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError, FacemorphError
from ...io.landmarks import LandmarkError, match_landmarks
from ..preprocess import region_mask
from .icp import icp, model_surface
from .similarity import robust_umeyama, umeyama
from .transform import Transform

log = logging.getLogger("facemorph.scan.registration")


# ---------------------------------------------------------------------------------------------- the pipeline
@dataclass(frozen=True)
class RegistrationOptions:
    """How :func:`register` works (all lengths in mm).

    Attributes:
        scale: similarity (True) or rigid (False) landmark fit.
        robust: reject wrong landmarks (:func:`robust_umeyama`); otherwise a plain :func:`umeyama` fit.
        threshold: fixed rejection threshold (default: 2.5 σ of the best minimal subset, at least
            ``min_threshold``).
        min_threshold, max_hypotheses, seed, collinear_tol: see :func:`robust_umeyama`.
        spread_tol: the landmarks kept must spread off a line by this fraction of their extent (the ratio of
            the second to the first singular value of their centred positions) for the similarity to be
            well fixed; below it (four eye corners, once the nose and mouth are rejected) the landmark fit is
            refined by ICP on the surface when a model and scan points are given, else refused.
        strict_names: a scan landmark that the model lacks is an error (else it is left out).
        max_rms_ratio: the landmarks must correspond: after the landmark fit, their RMS residual (over those
            kept) may be at most this fraction of the model landmarks' RMS distance from their centroid (the
            face's size in landmarks). Beyond it (wrong names, another landmark order, a mirrored set) the
            registration is refused with the worst landmarks named, rather than passed on to a fit. Measured
            on the fsaverage model: james and two face templates 0.1–0.15 (~5 mm over a ~40 mm spread);
            james's landmarks named in their file's order instead of iBUG-68's 0.82 (that fit inverted
            elements).
        surface_tolerance: a scan landmark is a point of the skin: one farther than this (mm) from the scan's
            surface (its triangles, or the local plane of a point cloud) is left out of the registration and
            the fit as misplaced, and reported with its distance. ``None`` turns the test off. Landmarks
            picked on james.obj lie within 0.14 mm of it (the face templates' are vertices: 0); a landmark
            moved 15 mm in a random direction leaves a face's surface by more than 2 mm three times in four
            (one moved along the skin is caught by no distance: :mod:`facemorph.fit`'s robust loss is what
            remains). When more than half of them are off, the landmarks are not this scan's (another frame
            or units) and the registration is refused.
        icp: refine by ICP when a model surface is given.
        icp_max_distance, icp_kernel, icp_kernel_k, icp_max_iterations: see :func:`icp`.
        icp_region: model landmark names whose neighbourhoods (``icp_region_radius``) form the rigid region
            ICP uses, on the model surface and on the (aligned) scan; empty: the whole surface.
        surface_group, surface_resolution: the Hermite-mesh face group and tessellation for ICP.
    """

    scale: bool = True
    robust: bool = True
    threshold: float | None = None
    min_threshold: float = 0.5
    max_hypotheses: int = 20000
    seed: int = 0
    collinear_tol: float = 1e-3
    spread_tol: float = 0.15
    strict_names: bool = True
    max_rms_ratio: float = 0.35
    surface_tolerance: float | None = 2.0
    icp: bool = True
    icp_max_distance: float = 5.0
    icp_kernel: str = "tukey"
    icp_kernel_k: float | None = None
    icp_max_iterations: int = 50
    icp_region: tuple = ()
    icp_region_radius: float = 30.0
    surface_group: str | None = None
    surface_resolution: int = 6

    def __post_init__(self) -> None:
        def finite(name: str, v, strict: bool, optional: bool = False) -> None:
            if v is None and optional:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (strict and v == 0):
                raise ConfigError(f"{name} must be a finite number {'> 0' if strict else '>= 0'}"
                                 f"{' (or null)' if optional else ''}, got {v!r}")

        finite("threshold", self.threshold, True, optional=True)
        finite("icp_kernel_k", self.icp_kernel_k, True, optional=True)
        finite("surface_tolerance", self.surface_tolerance, True, optional=True)
        for name in ("min_threshold", "collinear_tol", "max_rms_ratio"):
            finite(name, getattr(self, name), False)
        for name in ("icp_max_distance", "icp_region_radius"):
            finite(name, getattr(self, name), True)
        if not 0.0 <= self.spread_tol <= 1.0:
            raise ConfigError(f"spread_tol must be in [0, 1], got {self.spread_tol!r}")
        for name in ("max_hypotheses", "icp_max_iterations", "surface_resolution"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.icp_kernel not in ("tukey", "huber", "none"):
            raise ConfigError(f"icp_kernel must be tukey, huber or none, got {self.icp_kernel!r}")


def _points_of(scan) -> np.ndarray:
    from ...io.scans import Scan

    if isinstance(scan, Scan):
        return scan.points
    return np.asarray(scan, dtype=np.float64).reshape(-1, 3)


def _landmark_fit(o: RegistrationOptions, names, src, dst, w, on):
    """The landmark similarity on the landmarks ``on`` the scan: ``(T, inliers, threshold, sigma)``."""
    sub = [k for k, i in zip(names, on) if i]
    if o.robust:
        fit = robust_umeyama(src[on], dst[on], None if w is None else w[on], o.scale, o.threshold, o.min_threshold,
                             o.max_hypotheses, o.seed, o.collinear_tol, sub)
        s, R, t = fit.scale, fit.rotation, fit.translation
        inl = on.copy()
        inl[on] = fit.inliers.cpu().numpy()
        thr = None if not math.isfinite(fit.threshold) else fit.threshold
        sigma = fit.sigma
    else:
        s, R, t = umeyama(src[on], dst[on], None if w is None else w[on], o.scale, o.collinear_tol, sub)
        inl, thr, sigma = on.copy(), None, float("nan")
    return Transform.from_similarity(s, R, t), inl, thr, sigma


def _spread(o: RegistrationOptions, names, kept, inl, rejected, model, scan) -> tuple[float, bool]:
    """How far the kept landmarks spread off a line, and whether that calls for ICP (an error without a
    surface to run it on)."""
    sv = np.linalg.svd(kept - kept.mean(0), compute_uv=False) if len(kept) >= 2 else np.zeros(3)
    spread = float(sv[1] / sv[0]) if len(sv) > 1 and sv[0] > 0 else 0.0
    if spread >= o.spread_tol:
        return spread, False
    kept_names = [k for k, i in zip(names, inl) if i]
    what = (f"the {len(kept_names)} landmarks kept ({', '.join(kept_names)}) lie nearly on a line (spread "
            f"{spread:.3g} < spread_tol {o.spread_tol:g}{'; rejected: ' + ', '.join(rejected) if rejected else ''})")
    if model is None or scan is None:
        raise LandmarkError(f"{what}: they do not fix a similarity; add landmarks off that line (nose tip, "
                            "mouth corners, chin) or register by ICP with a model surface", kept_names)
    log.warning("%s: refining the registration by ICP on the surface", what)
    return spread, True


def _check_correspondence(o: RegistrationOptions, names, kept, r_lm, rms_lm: float, inl) -> None:
    """The landmarks correspond (``RegistrationOptions.max_rms_ratio``), else a LandmarkError naming the worst."""
    size = float(np.sqrt(np.mean(np.sum((kept - kept.mean(0)) ** 2, axis=1)))) if len(kept) else 0.0
    if o.max_rms_ratio > 0 and size > 0 and rms_lm > o.max_rms_ratio * size:
        worst = sorted(((float(v), k) for k, v, i in zip(names, r_lm, inl) if i), reverse=True)[:4]
        raise LandmarkError(
            f"the landmarks do not correspond: after the best {'similarity' if o.scale else 'rigid'} fit their RMS "
            f"residual is {rms_lm:.3g} mm, {rms_lm / size:.2f} of their spread ({size:.3g} mm RMS from their "
            f"centroid; max_rms_ratio {o.max_rms_ratio:g}); worst: "
            + ", ".join(f"{k} {v:.3g} mm" for v, k in worst)
            + ". Are the names (or the landmark order, e.g. iBUG-68) and the left/right sides the model's?",
            [k for _, k in worst])


def _icp_points(o: RegistrationOptions, scan, model, model_landmarks, target_mask, T_lm: Transform):
    """The ICP's scan points and model surface (points, normals), in the rigid region when one is given."""
    pts, nrm = model_surface(model, o.surface_group, o.surface_resolution)
    source = _points_of(scan)
    if target_mask is not None:
        m = np.asarray(target_mask, dtype=bool)
        if m.shape != (len(pts),):
            raise FacemorphError(f"target_mask has shape {m.shape}; the model surface has {len(pts)} points")
        pts, nrm = pts[m], nrm[m]
    elif o.icp_region:
        missing = [k for k in o.icp_region if k not in model_landmarks]
        if missing:
            raise LandmarkError(f"ICP region landmarks not among the model landmarks: {', '.join(missing)}", missing)
        centres = np.stack([np.asarray(model_landmarks[k], np.float64) for k in o.icp_region])
        m = region_mask(pts, centres, o.icp_region_radius)
        pts, nrm = pts[m], nrm[m]
        source = source[region_mask(T_lm.apply_points(source), centres, o.icp_region_radius + o.icp_max_distance)]
        if not len(pts) or not len(source):
            raise FacemorphError(
                f"the ICP region ({', '.join(o.icp_region)}, radius {o.icp_region_radius:g} mm) holds no model or "
                "scan points"
            )
    return source, pts, nrm


def register(
    scan,
    scan_landmarks: Mapping[str, np.ndarray],
    model_landmarks: Mapping[str, np.ndarray],
    model=None,
    mapping: Mapping[str, str] | None = None,
    weights: Mapping[str, float] | None = None,
    options: RegistrationOptions = RegistrationOptions(),
    target_mask: np.ndarray | None = None,
) -> Transform:
    """Register a scan to a model: robust landmark similarity, then (optionally) ICP on the surface.

    Args:
        scan: a :class:`~facemorph.io.scans.Scan` or ``(N, 3)`` points (used by ICP only).
        scan_landmarks, model_landmarks: ``{name: (3,)}`` (mm).
        model: the model surface for ICP (see :func:`model_surface`); ``None`` skips ICP.
        mapping: ``{scan_name: model_name}``.
        weights: optional per-landmark weights (model names).
        options: :class:`RegistrationOptions`.
        target_mask: optional ``(M,)`` bool over the model surface points: the rigid region for ICP
            (overrides ``options.icp_region``).

    Returns:
        a :class:`Transform` (scan → model) with residuals under the final transform, the rejected
        landmarks, ICP statistics and, in ``stages``, what the landmark stage alone gave.

    Raises:
        LandmarkError: too few, unmatched, collinear or NaN landmarks (names listed).
        FacemorphError: ICP failures (no correspondences) and bad model surfaces.
    """
    o = options
    names, src, dst = match_landmarks(scan_landmarks, model_landmarks, mapping, strict=o.strict_names)
    w = None if weights is None else np.array([float(weights.get(k, 1.0)) for k in names])
    on, off = _on_scan(scan, names, src, o.surface_tolerance)
    T_lm, inl, thr, sigma = _landmark_fit(o, names, src, dst, w, on)
    rejected = tuple(k for k, i in zip(names, inl) if not i)
    if len(rejected) > len(off):
        log.info("rejected landmarks (beyond %.3g mm): %s", thr, ", ".join(k for k in rejected if k not in off))
    kept = np.asarray(dst)[np.asarray(inl, dtype=bool)]
    spread, force_icp = _spread(o, names, kept, inl, rejected, model, scan)

    def lm_stats(T: Transform):
        r = np.linalg.norm(T.apply_points(src) - dst, axis=1)
        return r, float(np.sqrt(np.mean(r[inl] ** 2)))

    r_lm, rms_lm = lm_stats(T_lm)
    _check_correspondence(o, names, kept, r_lm, rms_lm, inl)
    stages = {"landmarks": {"matrix": T_lm.matrix.tolist(), "rms": rms_lm,
                            "residuals": {k: float(v) for k, v in zip(names, r_lm)}, "sigma": sigma, "threshold": thr}}
    T = T_lm
    fitness = rmse = None
    if o.icp and model is not None and scan is None:
        log.info("no scan points given: ICP skipped")
    if (o.icp or force_icp) and model is not None and scan is not None:
        source, pts, nrm = _icp_points(o, scan, model, model_landmarks, target_mask, T_lm)
        res = icp(source, pts, nrm, T_lm, o.icp_max_distance, o.icp_kernel, o.icp_kernel_k, o.icp_max_iterations)
        T = Transform(res.matrix)
        fitness, rmse = res.fitness, res.rmse
        _, rms_icp = lm_stats(T)
        stages["icp"] = {"fitness": fitness, "rmse": rmse, "correspondences": res.correspondences,
                         "source_points": len(source), "target_points": len(pts), "landmark_rms": rms_icp}
        if rms_icp > 2 * rms_lm + o.icp_max_distance:
            log.warning(
                "ICP moved the landmarks away from their model positions (RMS %.3g mm -> %.3g mm): check the "
                "surface overlap and ICP region", rms_lm, rms_icp
            )
    r, rms = lm_stats(T)
    return Transform(T.matrix, names=tuple(names), residuals={k: float(v) for k, v in zip(names, r)},
                     rejected=rejected, landmark_rms=rms, threshold=thr, icp_fitness=fitness, icp_rmse=rmse,
                     stages={**stages, "spread": spread, "icp_forced": force_icp, "off_surface": off})


def _on_scan(scan, names: Sequence[str], src: np.ndarray, tol: float | None) -> tuple[np.ndarray, dict]:
    """Which scan landmarks ``src`` lie within ``tol`` mm of the scan's surface (all when there is no scan or
    no tolerance), and the distances of those that do not (see ``RegistrationOptions.surface_tolerance``)."""
    on = np.ones(len(names), dtype=bool)
    if tol is None or scan is None:
        return on, {}
    from ...io.scans import Scan
    from ..preprocess import surface_distance

    sc = scan if isinstance(scan, Scan) else Scan(_points_of(scan))
    if sc.n_points < 3:
        return on, {}
    d = surface_distance(src, sc)
    on = d <= tol
    off = {k: float(v) for k, v, i in zip(names, d, on) if not i}
    listed = ", ".join(f"{k} {v:.3g} mm" for k, v in sorted(off.items(), key=lambda kv: -kv[1]))
    if 2 * len(off) > len(names):
        raise LandmarkError(
            f"{len(off)} of {len(names)} scan landmarks lie more than surface_tolerance {tol:g} mm from the scan's "
            f"surface ({listed[:300]}): are they this scan's, in its frame and units?", list(off))
    if off:
        log.warning("scan landmarks off the scan's surface (more than %g mm), left out: %s", tol, listed)
    return on, off
