"""Building a face model on a head or face surface: the frame, the region, the skin fit, the key points,
the host and the muscles (``docs/design.md``, the face model)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ..builders import structured_mesh
from ..errors import FacemorphError
from ..landmark_names import MODEL_LANDMARKS
from ..mesh import HermiteMesh, Marker
from .chart import FaceChart, field_design, fit_field
from .errors import TemplateError
from .frame import choose_frame, nose_azimuth, point_angles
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
        side = max(bad, key=bad.get)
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
        landmarks: optional ``{name: (3,)}`` in mm (canonical names, aliases or iBUG-68 ``lmNN``; see the
            module notes). ``nasion`` with ``lpa``/``rpa`` (or another left/right pair) fixes the frame;
            nasion, pronasale, menton, stomion, mouth and eye corners place the region, the depth field and
            the muscles. Landmarks inside the region become host material points on the skin.
        shape: host elements (azimuth, elevation, depth).
        thickness: nominal soft-tissue depth in mm (mouth, chin; about half over the forehead, a third over the
            nasal dorsum, a quarter more over the cheeks).
        forward, up: the face's forward and up directions when no landmarks give them (default: from the
            surface, see the module notes).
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

    # ---- coverage: a coarse ray grid over the forward hemisphere
    step = 1.0 * DEG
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

    def ang(p):
        t, e, _ = point_angles(centre, frame, p)
        return float(t[0]), float(e[0])

    lm_ang = {k: ang(v) for k, v in lms.items()}
    sources = {k: "given" for k in lms}
    # Midline azimuth: through the nasion / nose when known, else the nose found by protrusion.
    if "nasion" in lm_ang:
        mid_t = lm_ang["nasion"][0]
    elif "pronasale" in lm_ang:
        mid_t = lm_ang["pronasale"][0]
    else:
        mid_t = nose_azimuth(th_g, e_g, r_g, valid)
    prof = profile_keypoints(mid_t, th_g, e_g, r_g, frame, lm_ang)
    lower = [lm_ang[k][1] for k in ("stomion", "cheilion_left", "cheilion_right", "subnasale") if k in lm_ang]
    if lower and "menton" not in lm_ang and "menton" in prof:
        # An estimated menton stays a chin's height (~40 mm) below the mouth landmarks given.
        r_mid = np.nanmedian(r_g[int(np.argmin(np.abs(th_g - mid_t)))])
        prof["menton"] = min(prof["menton"], min(lower) - 40.0 / (r_mid if np.isfinite(r_mid) else 100.0))
    ev = e_g[valid[int(np.argmin(np.abs(th_g - mid_t)))]]
    if len(ev) == 0:
        raise TemplateError(
            f"no forward-facing region on the face's midline (azimuth {mid_t / DEG:.1f}°): no ray there finds skin "
            f"facing it; does the surface face the forward direction {np.round(frame[0], 3).tolist()}?"
        )
    def ordered(p):
        return all(k in p for k in ("menton", "pronasale", "nasion")) and p["menton"] < p["pronasale"] < p["nasion"]

    given = {k: lm_ang[k][1] for k in ("nasion", "pronasale", "menton") if k in lm_ang}
    if len(given) >= 2 and not ordered({"menton": -math.inf, "pronasale": 0.0, "nasion": math.inf, **given} if len(given) < 3 else given):
        g = ", ".join(f"{k} {v / DEG:.1f}°" for k, v in given.items())
        raise TemplateError(f"landmarks out of order on the face's midline (elevations {g}; expected menton < pronasale < nasion)")
    if not ordered(prof):
        # No nose found (a smooth surface) or estimates out of order: face proportions of the covered
        # midline (or of the region asked for), keeping the landmarks given.
        if elevation is not None:
            lo_e, hi_e = float(elevation[0]) * DEG, float(elevation[1]) * DEG
        else:
            lo_e, hi_e = max(float(ev.min()), -70 * DEG), min(float(ev.max()), 70 * DEG)
        prof = dict(given)
        prof.setdefault("menton", lo_e)
        prof.setdefault("nasion", prof["menton"] + (hi_e - prof["menton"]) / 1.6)
        prof.setdefault("pronasale", prof["nasion"] - 0.33 * (prof["nasion"] - prof["menton"]))
        log.info("no nose found on the midline: face proportions of the covered region are used")
        if not ordered(prof):
            raise TemplateError(
                f"cannot place the face on the midline: menton {prof['menton'] / DEG:.1f}°, pronasale "
                f"{prof['pronasale'] / DEG:.1f}°, nasion {prof['nasion'] / DEG:.1f}° (elevations; expected increasing)"
            )
    e_n, e_m = prof["nasion"], prof["menton"]
    # ---- region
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
    box = [int(np.ceil((t0 - th_g[0]) / step - 1e-9)), int(np.floor((t1 - th_g[0]) / step + 1e-9)),
           int(np.ceil((e0 - e_g[0]) / step - 1e-9)), int(np.floor((e1 - e_g[0]) / step + 1e-9))]
    try:
        i0, i1, j0, j1 = _shrink_to_valid(valid, box, (20, 20))
    except TemplateError:
        raise TemplateError(
            f"no forward-facing region of at least 20° × 20° in the face region (azimuth {t0 / DEG:.0f}..{t1 / DEG:.0f}°, "
            f"elevation {e0 / DEG:.0f}..{e1 / DEG:.0f}°): the surface does not cover the front of a face there"
        ) from None
    if [i0, i1, j0, j1] != box:
        t0, t1 = max(t0, th_g[i0]), min(t1, th_g[i1])
        e0, e1 = max(e0, e_g[j0]), min(e1, e_g[j1])
        log.info("face region shrunk to the surface's forward-facing part: azimuth %.1f..%.1f°, elevation %.1f..%.1f°",
                 t0 / DEG, t1 / DEG, e0 / DEG, e1 / DEG)
    info["region_deg"] = {"azimuth": [float(t0 / DEG), float(t1 / DEG)], "elevation": [float(e0 / DEG), float(e1 / DEG)]}

    # ---- skin radius: rays on a fine grid, least-squares Hermite field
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

    # ---- key points (chart angles): given, or from the midline and proportions
    def radius_at(t, e):
        s1, s2 = (t - t0) / (t1 - t0), (e - e0) / (e1 - e0)
        return float((field_design(n1, n2, np.clip([s1], 0, 1), np.clip([s2], 0, 1)) @ D.reshape(-1))[0])

    mean_r = float(np.median(r_f[ok]))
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
    chart = FaceChart(centre, frame, (t0, t1), (e0, e1), (n1, n2), D, float(thickness), kp, scale, mean_r)
    kp = chart.keypoints  # (the chart's own copy, plain floats)
    em, ep = kp["menton"][1], kp["pronasale"][1]
    est = {
        "subnasale": (mid_t, ep - 0.12 * (ep - em)),
        "stomion": (mid_t, ep - 0.33 * (ep - em)),
    }
    i_mid = int(np.argmin(np.abs(th_g - mid_t)))
    notches = profile_notches(th_g[i_mid], e_g, r_g[i_mid], frame, ep, em)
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
    info["landmark_sources"] = sources
    chart.depth_dofs = chart.depth_nodal()

    # ---- host
    host = structured_mesh(chart.phi, shape, dtype=dtype, device=device)
    host.groups["skin"] = host.groups["xi3_1"]
    host.groups["deep"] = host.groups["xi3_0"]
    # Landmarks: material points on the skin (ξ₃ = 1) at their chart position; those outside the region
    # (e.g. the preauricular points) are not part of the model.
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
    host.markers = [Marker(n, e, xi) for n, (e, xi) in landmarks_out.items()]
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

    # ---- muscles
    out_muscles: dict[str, HermiteMesh] = {}
    if muscles:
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
    model = FaceModel(host, out_muscles, landmarks_out, chart, info)
    log.info("face model: %d host elements, %.0f mm³, skin fit RMS %.3f mm, %d muscles", host.n_elements,
             info["volume_mm3"], info["fit_rms_mm"], len(out_muscles))
    return model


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
