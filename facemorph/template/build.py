"""Building a face model on a head or face surface: the frame, the region, the skin fit, the key points,
the host and the muscles (``docs/design.md``, the face model)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import FacemorphError
from ..mesh import HermiteMesh, Marker
from ..mesh.builders import structured_mesh
from .chart import FaceChart, field_design, fit_field
from .errors import TemplateError
from .frame import choose_frame, nose_azimuth, point_angles
from .landmark_names import MODEL_LANDMARKS
from .landmarks import canonical_landmarks
from .model import FaceModel
from .muscles import muscle_mesh, muscle_specs
from .profile import profile_keypoints, profile_notches
from .surface import DEG, Surface, cast_rays, check_surface, directions

__all__ = ["build_face_model"]

log = logging.getLogger(__package__)  # one logger for the package, named as the module was

# Facial proportions (mm for a face whose nasion–menton distance is 120 mm): offsets in the face's tangent
# plane, x towards the subject's left, y up.
_MOUTH_HALF_WIDTH = 25.0
_EXOCANTHION = (45.0, -5.0)  # from the nasion
_ENDOCANTHION = (16.0, -5.0)
_NASION_MENTON = 120.0


def _shrink_to_valid(valid: np.ndarray, box: list[int], min_size: tuple[int, int], holes: float = 0.1) -> list[int]:
    """Shrink an index box [i0, i1, j0, j1] of a boolean grid until no border line misses more than
    ``holes`` of its cells and the box as a whole misses at most ``holes`` (scans have holes: eyes,
    nostrils, the mouth; the fit's smoothing bridges them). Raises TemplateError below ``min_size``."""
    i0, i1, j0, j1 = box
    while True:
        if i1 - i0 + 1 < min_size[0] or j1 - j0 + 1 < min_size[1]:
            raise TemplateError("no forward-facing region")
        sub = valid[i0: i1 + 1, j0: j1 + 1]
        bad = {"i0": 1 - sub[0].mean(), "i1": 1 - sub[-1].mean(), "j0": 1 - sub[:, 0].mean(), "j1": 1 - sub[:, -1].mean()}
        if max(bad.values()) <= holes and 1 - sub.mean() <= holes:
            return [i0, i1, j0, j1]
        side = max(bad, key=lambda k: bad[k])
        if side == "i0":
            i0 += 1
        elif side == "i1":
            i1 -= 1
        elif side == "j0":
            j0 += 1
        else:
            j1 -= 1


def build_face_model(
    surface_vertices,
    surface_triangles,
    landmarks: Mapping[str, object] | None = None,
    shape: Sequence[int] = (10, 8, 2),
    thickness: float = 12.0,
    *,
    forward: Sequence[float] | None = None,
    up: Sequence[float] | None = None,
    azimuth: tuple[float, float] | None = None,
    elevation: tuple[float, float] | None = None,
    samples: int = 20,
    smoothing: float = 1e-5,
    muscles: bool = True,
    check: bool = True,
    dtype: torch.dtype = torch.float64,
    device=None,
) -> FaceModel:
    """Build a face model on a head or face surface.

    Args:
        surface_vertices: ``(V, 3)`` surface points in mm (a closed head or an open face scan).
        surface_triangles: ``(T, 3)`` vertex indices.
        landmarks: optional ``{name: (3,)}`` in mm (canonical names, aliases or iBUG-68 ``lmNN``; see
            :mod:`facemorph.template.landmark_names`). ``nasion`` with ``lpa``/``rpa`` (or another left/right pair) fixes the frame;
            nasion, pronasale, menton, stomion, mouth and eye corners place the region, the depth field and
            the muscles. Landmarks inside the region become host material points on the skin.
        shape: host elements (azimuth, elevation, depth).
        thickness: nominal soft-tissue depth in mm (mouth, chin; about half over the forehead, a third over the
            nasal dorsum, a quarter more over the cheeks).
        forward, up: the face's forward and up directions when no landmarks give them (default: from the
            surface, see ``docs/design.md``).
        azimuth, elevation: the region in degrees, overriding the automatic one (azimuth positive towards
            the subject's left, both relative to the chart centre).
        samples: ray-cast samples per element side for the skin fit.
        smoothing: thin-plate penalty of the skin radius fit (relative; fills gaps only).
        muscles: build the embedded muscles.
        check: verify no element is inverted and every muscle embeds in the host (``outside="error"``).

    Returns:
        :class:`FaceModel`. ``info`` holds ``fit_rms_mm`` / ``fit_max_mm`` (radial skin residuals at the ray
        samples), ``volume_mm3``, ``depth_mm`` (min, max), ``region_deg``, ``frame_from``
        (``"landmarks"``, ``"given"`` or ``"geometry"``) and ``landmark_sources``.

    Raises:
        TemplateError: empty surface, NaN/inf vertices, bad triangles, no forward-facing region (the rays
            of the chart find no skin facing them), a region too small, swapped left/right landmarks.
        InvertedElementError, OutsideHostError: with ``check``, a failed construction (a bug: please report).
    """
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise TemplateError(f"shape must be three positive element counts, got {shape}")
    if not (isinstance(thickness, (int, float)) and math.isfinite(thickness) and thickness > 0):
        raise TemplateError(f"thickness must be a positive number of mm, got {thickness!r}")
    V, F = check_surface(surface_vertices, surface_triangles)
    surf = Surface(V, F)
    lms = canonical_landmarks(landmarks)
    centre, frame, how = choose_frame(surf, lms, forward, up)
    info: dict = {"frame_from": how}
    cov = _coverage(surf, centre, frame)
    lm_ang = {k: _angle_pair(centre, frame, v) for k, v in lms.items()}
    sources = {k: "given" for k in lms}
    mid_t = _midline_azimuth(lm_ang, cov)
    prof = _midline_profile(cov, frame, lm_ang, mid_t, elevation)
    region = _face_region(cov, lm_ang, mid_t, prof, azimuth, elevation)
    t0, t1, e0, e1 = region
    info["region_deg"] = {"azimuth": [float(t0 / DEG), float(t1 / DEG)], "elevation": [float(e0 / DEG), float(e1 / DEG)]}
    D, mean_r = _fit_skin(surf, centre, frame, region, shape, samples, smoothing, info)
    kp, scale = _midline_keypoints(centre, frame, region, shape, D, lm_ang, mid_t, prof, sources)
    chart = FaceChart(centre, frame, (t0, t1), (e0, e1), shape[:2], D, float(thickness), kp, scale, mean_r)
    _place_keypoints(chart, cov, frame, lm_ang, mid_t, sources)
    info["landmark_sources"] = sources
    chart.depth_dofs = chart.depth_nodal()
    host, landmarks_out = _host(chart, shape, lm_ang, dtype, device, info, check)
    out_muscles = _muscles(chart, host, shape, dtype, device, info, check) if muscles else {}
    model = FaceModel(host, out_muscles, landmarks_out, chart, info)
    log.info("face model: %d host elements, %.0f mm³, skin fit RMS %.3f mm, %d muscles", host.n_elements,
             info["volume_mm3"], info["fit_rms_mm"], len(out_muscles))
    return model


# ------------------------------------------------------------------------------ the stages, in order
@dataclass
class _Coverage:
    """The coarse ray grid over the forward hemisphere (1° steps): radii ``r`` ``(M1, M2)`` at azimuths
    ``theta`` and elevations ``elev`` (radians), ``valid`` where a ray finds skin facing it."""

    theta: np.ndarray
    elev: np.ndarray
    r: np.ndarray
    valid: np.ndarray

    def row(self, theta: float) -> int:
        """The index of the grid azimuth nearest ``theta``."""
        return int(np.argmin(np.abs(self.theta - theta)))


def _coverage(surf: Surface, centre: np.ndarray, frame: np.ndarray) -> _Coverage:
    """Rays from the chart centre over the forward hemisphere; refused when almost none finds skin."""
    th_g = np.arange(-90, 90 + 1e-9, 1.0) * DEG
    e_g = np.arange(-80, 80 + 1e-9, 1.0) * DEG
    r_g, _ = cast_rays(surf, centre, frame, th_g, e_g)
    valid = np.isfinite(r_g)
    if valid.sum() < 50:
        raise TemplateError(
            f"no forward-facing region: rays from the chart centre {np.round(centre, 1).tolist()} along the face's "
            f"forward direction {np.round(frame[0], 3).tolist()} find no skin that faces them ({int(valid.sum())} "
            "of the forward hemisphere's directions do); check the landmarks or pass forward=/up="
        )
    return _Coverage(th_g, e_g, r_g, valid)


def _angle_pair(centre: np.ndarray, frame: np.ndarray, p) -> tuple[float, float]:
    """Chart azimuth and elevation (radians) of one point."""
    t, e, _ = point_angles(centre, frame, p)
    return float(t[0]), float(e[0])


def _midline_azimuth(lm_ang: dict[str, tuple[float, float]], cov: _Coverage) -> float:
    """Through the nasion / nose when known, else the nose found by protrusion."""
    if "nasion" in lm_ang:
        return lm_ang["nasion"][0]
    if "pronasale" in lm_ang:
        return lm_ang["pronasale"][0]
    return nose_azimuth(cov.theta, cov.elev, cov.r, cov.valid)


def _ordered(p: Mapping[str, float]) -> bool:
    """Whether menton, pronasale and nasion are all there, rising in elevation."""
    return all(k in p for k in ("menton", "pronasale", "nasion")) and p["menton"] < p["pronasale"] < p["nasion"]


def _midline_profile(cov: _Coverage, frame: np.ndarray, lm_ang: dict[str, tuple[float, float]], mid_t: float,
                     elevation) -> dict[str, float]:
    """Elevations of menton, pronasale and nasion on the midline: given, read off the profile, or (no nose
    found) face proportions of the covered midline."""
    prof = profile_keypoints(mid_t, cov.theta, cov.elev, cov.r, frame, lm_ang)
    lower = [lm_ang[k][1] for k in ("stomion", "cheilion_left", "cheilion_right", "subnasale") if k in lm_ang]
    if lower and "menton" not in lm_ang and "menton" in prof:
        # An estimated menton stays a chin's height (~40 mm) below the mouth landmarks given.
        r_mid = np.nanmedian(cov.r[cov.row(mid_t)])
        prof["menton"] = min(prof["menton"], min(lower) - 40.0 / (r_mid if np.isfinite(r_mid) else 100.0))
    ev = cov.elev[cov.valid[cov.row(mid_t)]]
    if len(ev) == 0:
        raise TemplateError(
            f"no forward-facing region on the face's midline (azimuth {mid_t / DEG:.1f}°): no ray there finds skin "
            f"facing it; does the surface face the forward direction {np.round(frame[0], 3).tolist()}?"
        )
    given: dict[str, float] = {k: lm_ang[k][1] for k in ("nasion", "pronasale", "menton") if k in lm_ang}
    if len(given) >= 2 and not _ordered({"menton": -math.inf, "pronasale": 0.0, "nasion": math.inf, **given} if len(given) < 3 else given):
        g = ", ".join(f"{k} {v / DEG:.1f}°" for k, v in given.items())
        raise TemplateError(f"landmarks out of order on the face's midline (elevations {g}; expected menton < pronasale < nasion)")
    if not _ordered(prof):
        return _proportional_profile(given, ev, elevation)
    return prof


def _proportional_profile(given: dict[str, float], ev: np.ndarray, elevation) -> dict[str, float]:
    """No nose found (a smooth surface) or estimates out of order: face proportions of the covered midline
    elevations ``ev`` (or of the region asked for), keeping the landmarks given."""
    if elevation is not None:
        lo_e, hi_e = float(elevation[0]) * DEG, float(elevation[1]) * DEG
    else:
        lo_e, hi_e = max(float(ev.min()), -70 * DEG), min(float(ev.max()), 70 * DEG)
    prof = dict(given)
    prof.setdefault("menton", lo_e)
    prof.setdefault("nasion", prof["menton"] + (hi_e - prof["menton"]) / 1.6)
    prof.setdefault("pronasale", prof["nasion"] - 0.33 * (prof["nasion"] - prof["menton"]))
    log.info("no nose found on the midline: face proportions of the covered region are used")
    if not _ordered(prof):
        raise TemplateError(
            f"cannot place the face on the midline: menton {prof['menton'] / DEG:.1f}°, pronasale "
            f"{prof['pronasale'] / DEG:.1f}°, nasion {prof['nasion'] / DEG:.1f}° (elevations; expected increasing)"
        )
    return prof


def _face_region(cov: _Coverage, lm_ang: dict[str, tuple[float, float]], mid_t: float, prof: dict[str, float],
                 azimuth, elevation) -> tuple[float, float, float, float]:
    """The region (θ₀, θ₁, e₀, e₁), radians: the one asked for, or from the menton to a forehead line and
    ±70° (less where ear landmarks are closer); shrunk to the part where rays find forward-facing skin."""
    e_n, e_m = prof["nasion"], prof["menton"]
    if elevation is not None:
        e0, e1 = (float(elevation[0]) * DEG, float(elevation[1]) * DEG)
    else:
        e0, e1 = e_m, min(e_n + 0.6 * (e_n - e_m), 75 * DEG)
    if azimuth is not None:
        t0, t1 = (float(azimuth[0]) * DEG, float(azimuth[1]) * DEG)
    else:
        half = 70 * DEG
        for k in ("lpa", "rpa"):
            if k in lm_ang:
                half = min(half, abs(lm_ang[k][0] - mid_t) - 15 * DEG)
        t0, t1 = mid_t - half, mid_t + half
    if not (t0 < t1 and e0 < e1 and -90 * DEG <= t0 and t1 <= 90 * DEG and -80 * DEG <= e0 and e1 <= 80 * DEG):
        raise TemplateError(
            f"bad face region: azimuth {t0 / DEG:.1f}..{t1 / DEG:.1f}°, elevation {e0 / DEG:.1f}..{e1 / DEG:.1f}° "
            "(azimuth within ±90°, elevation within ±80°, increasing)"
        )
    step = 1.0 * DEG
    box = [int(np.ceil((t0 - cov.theta[0]) / step - 1e-9)), int(np.floor((t1 - cov.theta[0]) / step + 1e-9)),
           int(np.ceil((e0 - cov.elev[0]) / step - 1e-9)), int(np.floor((e1 - cov.elev[0]) / step + 1e-9))]
    try:
        i0, i1, j0, j1 = _shrink_to_valid(cov.valid, box, (20, 20))
    except TemplateError:
        raise TemplateError(
            f"no forward-facing region of at least 20° × 20° in the face region (azimuth {t0 / DEG:.0f}..{t1 / DEG:.0f}°, "
            f"elevation {e0 / DEG:.0f}..{e1 / DEG:.0f}°): the surface does not cover the front of a face there"
        ) from None
    if [i0, i1, j0, j1] != box:
        t0, t1 = max(t0, cov.theta[i0]), min(t1, cov.theta[i1])
        e0, e1 = max(e0, cov.elev[j0]), min(e1, cov.elev[j1])
        log.info("face region shrunk to the surface's forward-facing part: azimuth %.1f..%.1f°, elevation %.1f..%.1f°",
                 t0 / DEG, t1 / DEG, e0 / DEG, e1 / DEG)
    return t0, t1, e0, e1


def _fit_skin(surf: Surface, centre: np.ndarray, frame: np.ndarray, region: tuple[float, float, float, float],
              shape: tuple[int, ...], samples: int, smoothing: float, info: dict) -> tuple[np.ndarray, float]:
    """The skin radius R: rays on a fine grid of the region, fitted by a least-squares Hermite field. Its DOFs
    and the median ray radius; the fit's residuals and coverage go into ``info``."""
    t0, t1, e0, e1 = region
    n1, n2, _ = shape
    M1, M2 = samples * n1, samples * n2
    s1g = (np.arange(M1) + 0.5) / M1
    s2g = (np.arange(M2) + 0.5) / M2
    th_f = t0 + (t1 - t0) * s1g
    e_f = e0 + (e1 - e0) * s2g
    r_f, _ = cast_rays(surf, centre, frame, th_f, e_f)
    ok = np.isfinite(r_f)
    if ok.mean() < 0.8:
        raise TemplateError(f"only {ok.mean():.0%} of the face region's rays find forward-facing skin")
    S1, S2 = np.meshgrid(s1g, s2g, indexing="ij")
    D = fit_field(n1, n2, S1[ok], S2[ok], r_f[ok], smoothing)
    res = field_design(n1, n2, S1[ok], S2[ok]) @ D.reshape(-1) - r_f[ok]
    info["fit_rms_mm"] = float(np.sqrt(np.mean(res**2)))
    info["fit_max_mm"] = float(np.abs(res).max())
    info["fit_samples"] = int(ok.sum())
    info["fit_coverage"] = float(ok.mean())
    return D, float(np.median(r_f[ok]))


def _midline_keypoints(centre: np.ndarray, frame: np.ndarray, region: tuple[float, float, float, float],
                       shape: tuple[int, ...], D: np.ndarray, lm_ang: dict[str, tuple[float, float]], mid_t: float,
                       prof: dict[str, float], sources: dict[str, str]) -> tuple[dict, float]:
    """Chart angles of nasion, pronasale and menton (given, or on the midline at the profile's elevations)
    and the face's scale: their skin points' nasion–menton distance over 120 mm."""
    t0, t1, e0, e1 = region
    n1, n2, _ = shape

    def radius_at(t, e):
        s1, s2 = (t - t0) / (t1 - t0), (e - e0) / (e1 - e0)
        return float((field_design(n1, n2, np.clip([s1], 0, 1), np.clip([s2], 0, 1)) @ D.reshape(-1))[0])

    kp: dict[str, tuple[float, float]] = {}
    for k in ("nasion", "pronasale", "menton"):
        kp[k] = lm_ang[k] if k in lm_ang else (mid_t, prof[k])
        sources.setdefault(k, "estimated")
    pts = {k: centre + radius_at(*kp[k]) * directions(np.array(kp[k][0]), np.array(kp[k][1]), frame) for k in kp}
    scale = float(np.linalg.norm(pts["nasion"] - pts["menton"]) / _NASION_MENTON)
    if not 0.3 < scale < 3.0:
        raise TemplateError(
            f"the nasion–menton distance is {scale * _NASION_MENTON:.3g} mm (expected 40–360 mm): is the surface in mm?"
        )
    return kp, scale


def _place_keypoints(chart: FaceChart, cov: _Coverage, frame: np.ndarray, lm_ang: dict[str, tuple[float, float]],
                     mid_t: float, sources: dict[str, str]) -> None:
    """The chart's other key points, in place: subnasale and stomion given, found in the midline profile or
    placed by proportions; mouth and eye corners given or placed by proportions (scaled by the chart's
    scale). ``sources`` says which."""
    kp, scale = chart.keypoints, chart.scale
    em, ep = kp["menton"][1], kp["pronasale"][1]
    est = {
        "subnasale": (mid_t, ep - 0.12 * (ep - em)),
        "stomion": (mid_t, ep - 0.33 * (ep - em)),
    }
    i_mid = cov.row(mid_t)
    notches = profile_notches(cov.theta[i_mid], cov.elev, cov.r[i_mid], frame, ep, em)
    for k, v in est.items():
        if k in lm_ang:
            kp[k] = lm_ang[k]
        elif k in notches:
            kp[k] = (mid_t, notches[k])
            sources[k] = "profile"
        else:
            kp[k] = v
            sources[k] = "estimated"
    if "stomion" not in lm_ang and "cheilion_left" in lm_ang and "cheilion_right" in lm_ang:
        a, b = lm_ang["cheilion_left"], lm_ang["cheilion_right"]
        kp["stomion"] = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        st = kp["stomion"]
        specs = {
            f"cheilion_{side}": (st, sgn * _MOUTH_HALF_WIDTH * scale, 0.0),
            f"exocanthion_{side}": (kp["nasion"], sgn * _EXOCANTHION[0] * scale, _EXOCANTHION[1] * scale),
            f"endocanthion_{side}": (kp["nasion"], sgn * _ENDOCANTHION[0] * scale, _ENDOCANTHION[1] * scale),
        }
        for k, (p, dx, dy) in specs.items():
            if k in lm_ang:
                kp[k] = lm_ang[k]
            else:
                kp[k] = chart.offset(p, dx, dy)
                sources[k] = "estimated"


def _host(chart: FaceChart, shape: tuple[int, ...], lm_ang: dict[str, tuple[float, float]], dtype, device,
          info: dict, check: bool) -> tuple[HermiteMesh, dict[str, tuple[int, np.ndarray]]]:
    """The host continuum (structured mesh of φ, groups ``skin`` and ``deep``) and its landmarks; its volume and
    depth range go into ``info``."""
    host = structured_mesh(chart.phi, shape, dtype=dtype, device=device)
    host.groups["skin"] = host.groups["xi3_1"]
    host.groups["deep"] = host.groups["xi3_0"]
    landmarks_out = _skin_landmarks(chart, shape, lm_ang)
    host.markers = [Marker(n, e, xi) for n, (e, xi) in landmarks_out.items()]
    (t0, t1), (e0, e1), (n1, n2) = chart.azimuth, chart.elevation, chart.grid
    with torch.no_grad():
        info["volume_mm3"] = float(host.volume())
        tt = torch.linspace(t0, t1, 4 * n1 * 4 + 1, dtype=torch.float64)
        ee = torch.linspace(e0, e1, 4 * n2 * 4 + 1, dtype=torch.float64)
        TT, EE = torch.meshgrid(tt, ee, indexing="ij")
        dep = chart.depth(*chart.s_of_angles(TT.reshape(-1), EE.reshape(-1)))
        info["depth_mm"] = [float(dep.min()), float(dep.max())]
        rmin = float(chart.skin_radius(*chart.s_of_angles(TT.reshape(-1), EE.reshape(-1))).min())
    if rmin <= info["depth_mm"][1] + 1.0:
        raise TemplateError(f"the soft tissue ({info['depth_mm'][1]:.1f} mm) is deeper than the chart radius ({rmin:.1f} mm)")
    if check:
        host.check_inverted()
    return host, landmarks_out


def _skin_landmarks(chart: FaceChart, shape: tuple[int, ...], lm_ang: dict[str, tuple[float, float]]
                    ) -> dict[str, tuple[int, np.ndarray]]:
    """Landmarks as material points on the skin (ξ₃ = 1) at their chart position; those outside the region
    (e.g. the preauricular points) are not part of the model."""
    kp = chart.keypoints
    landmarks_out: dict[str, tuple[int, np.ndarray]] = {}
    names = list(dict.fromkeys(list(MODEL_LANDMARKS) + list(lm_ang)))
    for k in names:
        a = kp.get(k, lm_ang.get(k))
        if a is None:
            continue
        s1, s2 = chart.s_of_angles(a[0], a[1])
        if not (-1e-9 <= s1 <= 1 + 1e-9 and -1e-9 <= s2 <= 1 + 1e-9):
            log.info("landmark %r lies outside the face region; not in the model", k)
            continue
        landmarks_out[k] = _material_point(shape, min(max(s1, 0.0), 1.0), min(max(s2, 0.0), 1.0), 1.0)
    return landmarks_out


def _muscles(chart: FaceChart, host: HermiteMesh, shape: tuple[int, ...], dtype, device, info: dict, check: bool
             ) -> dict[str, HermiteMesh]:
    """The muscles' meshes (their mid-line lengths go into ``info``); with ``check``, each one uninverted and
    embedded in the host."""
    out_muscles: dict[str, HermiteMesh] = {}
    lengths = {}
    for spec in muscle_specs(chart):
        out_muscles[spec.name], lengths[spec.name] = muscle_mesh(chart, spec, host, shape, dtype, device)
    info["muscle_length_mm"] = lengths
    if check:
        for name, m in out_muscles.items():
            try:
                m.check_inverted()
            except FacemorphError as exc:
                raise type(exc)(f"muscle {name!r}: {exc}") from exc
        from ..hostmesh import embed_many

        embed_many(host, out_muscles, outside="error")
    return out_muscles


def _material_point(shape, s1: float, s2: float, s3: float) -> tuple[int, np.ndarray]:
    """Host element index and ξ of grid coordinates s (structured numbering, direction 1 fastest)."""
    n = shape
    idx, xi = [], []
    for s, m in zip((s1, s2, s3), n):
        i = min(math.floor(s * m), m - 1)
        idx.append(i)
        xi.append(s * m - i)
    e = idx[0] + n[0] * (idx[1] + n[1] * idx[2])
    return e, np.asarray(xi, dtype=np.float64)
