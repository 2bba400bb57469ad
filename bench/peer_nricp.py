"""facemorph against trimesh's ``nricp_amberg`` on a real face scan: menpo3d's james.obj.

Prints ONE JSON line ``{"bench": "peer_nricp", "machine": ..., "model": ..., "registration": {...},
"points": N, "initial": {...}, "facemorph": {...}, "facemorph_low_smoothing": {...}, "nricp": {...},
"nricp_tuned": {...}, "notes": [...], ...}``.

    python bench/peer_nricp.py [--resolution 4] [--crop 25] [--max-points 0] [--max-outer 8] [--threads 1]
                               [--model auto|fsaverage|shell] [--face james|afm_template|mediapipe_face]

The problem
    *Scan*: ``facemorph.io.data.james()``: a real textured face scan (6,393 vertices, mm) and its 68 landmarks,
    renamed to iBUG-68 order (``lm00 .. lm67``).
    *Model*: ``facemorph.template.fsaverage_face_model()`` (the MRI-derived fsaverage head of the mne wheel,
    docs/design.md#data-sources; host 10 × 8 × 2 tricubic elements, 80 skin faces, 7 muscles, 11 skin landmarks). Fallback
    (``--model shell``, or ``auto`` when ``facemorph.template`` does not import): the builtin shell model of
    :func:`facemorph.runs.shell_face_model`, whose landmarks are *derived*: James's landmarks placed in the
    shell's frame by their anatomical frame (eye corners, nasion, chin), then the closest skin material points.
    *Landmarks*: :data:`MODEL_TO_IBUG`, an explicit map from the model's canonical names to James's iBUG
    names; only names both have are used (all 11 of fsaverage's: nasion, pronasale, subnasale, stomion =
    mean of lm62 and lm66, menton, mouth corners, inner and outer eye corners).
    *Registration*: :func:`facemorph.scan.registration.register` with scale (similarity), robust rejection, no ICP,
    on those landmarks: scan → model (landmarks it rejects are left out of both fits). Everything below is in
    the model's frame (mm).
    *Face region*: the registered scan's vertices whose closest point on the model's skin is not on the
    skin's boundary and lies within ``--crop`` mm: the points both methods fit and every metric uses. nricp's
    target is the registered scan's triangles among them (a cropped ``trimesh.Trimesh``); facemorph fits the
    points with the scan's vertex normals. (``--max-points`` fits and measures a random subset; nricp's target
    stays the whole region.)
    *Template*: the model's ``skin`` face group tessellated at ``--resolution`` (``facemorph.io.meshes
    .to_trimesh``, vertices shared by faces merged): nricp deforms this triangle mesh; facemorph deforms the
    Hermite host, whose skin this tessellation samples. The landmarks are the model landmarks' material
    points: for facemorph ``(element, ξ)`` attachments pulled to the registered scan landmarks; for nricp
    ``(triangle, barycentric)`` of their closest points on the template, with the same targets.

The methods, each timed (wall clock and process CPU) around the one call that fits (inputs prepared before):
    *facemorph*: ``fit_surface(host, points, FitOptions(group="skin", max_outer=8, ...), normals=...,
    landmarks=...)``: the point-to-surface data term + Sobolev smoothing + local volume (incompressibility)
    + the landmark term (each landmark weighs as the data within 10 mm, along the skin, Cauchy loss), torch
    float64, ``--threads`` (1) threads; a tiny untimed warm-up fit first. ``facemorph`` uses the FitOptions
    defaults otherwise (dimensionless α = β = 0.01); ``facemorph_low_smoothing`` α = β = 1e-3;
    ``facemorph_no_landmarks`` the skin alone.
    *nricp*: ``trimesh.registration.nricp_amberg(template, target, source_landmarks=(tri, bary),
    target_positions=..., steps=..., distance_threshold=0.1)`` (Amberg et al. 2007: an affine transform per
    vertex, stiffness and landmark terms, sparse normal equations by SciPy's SuperLU, single-threaded).
    ``nricp``: trimesh's default schedule (:data:`NRICP_DEFAULT_STEPS`), whose last step drops the landmarks
    (wl = 0); ``nricp_tuned``: :data:`NRICP_TUNED_STEPS`, the landmarks kept to the end and the stiffness
    relaxed to 0.001. ``distance_threshold`` is in units of the template's bounding-box diagonal (trimesh
    normalises by it): 0.1 ≈ 26 mm here.

Metrics (one code path for every result):
    ``data_rms`` / ``data_p95`` / ``data_max``: distances of the face-region points to the result's own
    surface: facemorph's fitted Hermite skin (exact closest points, :func:`facemorph.fit.projection
    .project_to_faces`), nricp's deformed triangle mesh (``trimesh.proximity.closest_point``).
    ``data_rms_tri``: for fairness both measured the same way, to a triangle mesh at the same
    ``--resolution`` (facemorph's fitted skin through ``to_trimesh``: the same vertex grid and triangles as
    nricp's). ``data_rms_tri_interior``: the same without the points whose closest point is on the mesh's
    free edge (``boundary_points_tri`` of them: points beyond the result's border). ``landmark_rms``: the
    model landmarks on the result (Hermite material points; barycentric points of the deformed triangles)
    against the registered scan landmarks. ``volume_change_percent``: facemorph's host volume (nricp deforms
    a surface: it has no volume). ``initial``: the registered model before fitting.

Settings (sweeps run by hand on this problem; all data RMS in mm):
    ``--crop 25``: the boundary test decides here: all 3,207 points not beyond the skin's edge lie within
    20 mm (15 mm would drop 178 points on the lateral cheeks). ``--resolution 4``: 1,353 template vertices,
    mean edge 6.5 mm (the scan's is 4.9 mm); nricp (default schedule) gave 1.351 / 1.357 / 1.362 at
    resolutions 4 / 6 / 8 in 4.3 / 8.5 / 21.6 s, so a finer template does not help it. facemorph
    ``max_outer=8``: after the first round the data RMS falls ~1 % a round; 15 rounds (0.990) or
    ``max_inner=200`` gave the same data RMS as 8 (0.989, crop 15) in twice the time; ``normal_angle=None``,
    ``exclude_boundary=False`` or ``robust="huber"`` changed it by < 0.1. facemorph smoothing α = β =
    1e-2 / 1e-3 / 1e-4 / 1e-5: 1.50 / 0.99 / 0.76 / 0.69 (volume change ≤ 0.01 % throughout). nricp's final
    stiffness 0.003 / 0.001 / 0.0003 (tuned schedule): 1.004 / 0.965 / 0.961.

Measured here (2 shared cores, load ≈ 1.0, 1 thread; 28 s in all, 4.3 s of it the model build and setup):
    registration: scale 0.802, landmark RMS 4.54 mm, none rejected; 3,207 face-region points; initial data
    RMS 7.51 mm. Data RMS / to triangles / interior triangles / landmark RMS / time:
    facemorph 0.982 / 1.022 / 0.983 / 0.163 mm / 8.7 s, volume −0.0002 %, min det J 925;
    facemorph_low_smoothing 0.743 / 0.790 / 0.771 / 0.085 mm / 7.2 s, volume −0.006 %;
    nricp 1.283 / 1.283 / 1.091 / 4.01 mm / 3.0 s; nricp_tuned 0.965 / 0.965 / 0.683 / 1.09 mm / 3.3 s.
    At the defaults facemorph fits closer than nricp overall and holds the landmarks (nricp's default last
    step, wl = 0, lets them drift back to ~4 mm). nricp pulls its vertices to the scan rather than the scan
    to its surface, so its border stops short of the region's edge: 198–216 points lie beyond it (facemorph:
    25–52), and 36 of its 38 errors above 4 mm are such points. Tuned, nricp fits the interior tighter
    (0.68 vs 0.77 mm): 1,353 free affine vertices against facemorph's 80 bicubic skin faces (~26 mm a side),
    which must smooth over detail at that scale. facemorph preserves the volume to 10⁻⁴–10⁻² % and gives a
    deformed volume for the muscles; nricp has neither. nricp is 2.2–2.9× faster here (a second run at load
    1.9: 10.8 / 11.1 / 3.9 / 4.2 s).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from dataclasses import dataclass, field

import numpy as np

GROUP = "skin"

#: Model landmark name (facemorph.template's canonical names) -> James's iBUG-68 name(s); a tuple means the
#: mean of those points. Only names the model defines are used. ``stomion`` (the midpoint of the closed lips'
#: line) is the mean of the inner-lip midpoints lm62 (upper) and lm66 (lower). Side is the subject's.
MODEL_TO_IBUG: dict[str, str | tuple[str, ...]] = {
    "nasion": "lm27",
    "pronasale": "lm30",
    "subnasale": "lm33",
    "stomion": ("lm62", "lm66"),
    "menton": "lm08",
    "cheilion_right": "lm48",
    "cheilion_left": "lm54",
    "exocanthion_right": "lm36",
    "exocanthion_left": "lm45",
    "endocanthion_right": "lm39",
    "endocanthion_left": "lm42",
}

#: The iBUG landmarks the shell fallback derives model landmarks for (nose bridge and tip, eye corners,
#: mouth corners and lips, chin).
SHELL_LANDMARKS = ("lm08", "lm27", "lm30", "lm33", "lm36", "lm39", "lm42", "lm45", "lm48", "lm51", "lm54", "lm57")

#: facemorph FitOptions passed explicitly (everything else is the FitOptions default; see the module notes).
FM_OPTIONS = {"group": GROUP, "max_outer": 8}

#: The facemorph runs reported: name -> FitOptions overrides of FM_OPTIONS (``"_landmarks": "attachments"``:
#: the landmarks as plain attachment points, as before the landmark term).
FM_VARIANTS = {
    "facemorph": {},
    "facemorph_low_smoothing": {"alpha": (1e-3, 1e-3), "beta": (1e-3, 1e-3, 1e-3)},
    "facemorph_no_landmarks": {"_landmarks": "none"},
}

#: trimesh's default nricp_amberg schedule (ws smoothness, wl landmarks, wn normals, max_iter), spelled out.
NRICP_DEFAULT_STEPS = [[0.01, 10, 0.5, 10], [0.02, 5, 0.5, 10], [0.03, 2.5, 0.5, 10], [0.01, 0, 0.0, 10]]
#: A tuned schedule: trimesh's first three steps, then the landmarks kept (wl 2.5, then 1) while the
#: stiffness is relaxed (ws 0.01, then 0.001). See the module notes.
NRICP_TUNED_STEPS = [[0.01, 10, 0.5, 10], [0.02, 5, 0.5, 10], [0.03, 2.5, 0.5, 10], [0.01, 2.5, 0.5, 10],
                     [0.001, 1, 0.5, 10]]
#: The nricp runs reported: name -> steps (None: trimesh's default, i.e. NRICP_DEFAULT_STEPS).
NRICP_VARIANTS = {"nricp": None, "nricp_tuned": NRICP_TUNED_STEPS}
#: nricp_amberg's match distance, in units of the template's bounding-box diagonal (trimesh's default 0.1).
NRICP_THRESHOLD = 0.1


# ---------------------------------------------------------------------------------------------- the model
@dataclass
class FaceCase:
    """The host, its muscles and its landmarks as host material points ``{name: (element index, ξ (3,))}``."""

    host: object
    muscles: dict
    landmarks: dict
    source: str
    mapping: dict  # {model landmark name: iBUG name or names (their mean)}
    notes: list = field(default_factory=list)


def scan_landmarks(case: FaceCase, lms: dict) -> dict:
    """The scan's counterparts ``{model name: (3,)}`` of the model landmarks (:data:`MODEL_TO_IBUG` means)."""
    out = {}
    for k, v in case.mapping.items():
        names = (v,) if isinstance(v, str) else tuple(v)
        out[k] = np.mean([np.asarray(lms[n], dtype=np.float64) for n in names], axis=0)
    return out


def fsaverage_case() -> FaceCase:
    """``facemorph.template.fsaverage_face_model()`` with its landmarks mapped to iBUG names."""
    from facemorph import template

    fm = template.fsaverage_face_model()
    lms = {k: (int(e), np.asarray(xi, dtype=np.float64)) for k, (e, xi) in fm.landmarks.items()}  # element index, ξ
    mapping = {k: MODEL_TO_IBUG[k] for k in lms if k in MODEL_TO_IBUG}
    unmapped = sorted(set(lms) - set(mapping))
    notes = [f"{len(mapping)} of the model's {len(lms)} landmarks have iBUG counterparts (MODEL_TO_IBUG)"
             + (f"; not used: {unmapped}" if unmapped else "")]
    return FaceCase(fm.host, dict(fm.muscles), {k: lms[k] for k in mapping}, "fsaverage (facemorph.template)", mapping,
                    notes)


def _anatomical_frame(lms: dict) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``(3, 3)`` (rows: the face's right→left, forward, up axes) and centre of iBUG landmarks."""
    x = lms["lm45"] - lms["lm36"]  # subject's right outer eye corner -> left
    up = lms["lm27"] - lms["lm08"]  # chin -> nasion
    x = x / np.linalg.norm(x)
    up = up - x * (up @ x)
    up = up / np.linalg.norm(up)
    fwd = np.cross(up, x)
    eyes = 0.5 * (lms["lm36"] + lms["lm45"])
    if (lms["lm30"] - eyes) @ fwd < 0:  # the nose points forward
        fwd, x = -fwd, -x
    return np.stack([x, fwd, up]), 0.5 * (lms["lm27"] + lms["lm08"])


def shell_case(scan_landmarks: dict) -> FaceCase:
    """Fallback: the builtin shell face model, its landmarks derived from the scan's (see the module notes)."""
    import torch

    from facemorph.fit.projection import project_to_faces
    from facemorph.runs import shell_face_model

    host, muscles = shell_face_model((8, 6, 1))
    R, c = _anatomical_frame(scan_landmarks)
    # The shell looks along +y with z up; its skin is the sphere of radius 100 mm. Put the face's centre
    # (midway nasion-chin) on the skin at (0, 100, 0), the face looking along +y, at scale 1; then take the
    # closest skin material points.
    P = np.stack([scan_landmarks[k] for k in SHELL_LANDMARKS])
    Q = (P - c) @ R.T + np.array([0.0, 100.0, 0.0])  # (x, forward, up) is right-handed: a rotation
    with torch.no_grad():
        pr = project_to_faces(host, torch.as_tensor(Q), group=GROUP)
    lms = {k: (int(pr.elements[i]), pr.xi[i].numpy().copy()) for i, k in enumerate(SHELL_LANDMARKS)}
    return FaceCase(host, muscles, lms, "builtin shell (facemorph.runs.shell_face_model (8, 6, 1)); fallback",
                    {k: k for k in SHELL_LANDMARKS},
                    ["fallback: the model is the builtin shell, not facemorph.template's; its landmarks are "
                     "the closest skin material points to James's landmarks placed in the shell's frame by their "
                     "anatomical frame (eye corners, nasion, chin), scale 1"])


def load_case(kind: str, scan_landmarks: dict) -> FaceCase:
    """``kind``: ``fsaverage``, ``shell``, or ``auto`` (fsaverage when ``facemorph.template`` imports)."""
    if kind in ("auto", "fsaverage"):
        try:
            return fsaverage_case()
        except ImportError as exc:
            if kind == "fsaverage":
                raise
            case = shell_case(scan_landmarks)
            case.notes.append(f"facemorph.template: {exc}")
            return case
    if kind == "shell":
        return shell_case(scan_landmarks)
    raise ValueError(f"unknown model {kind!r}")


def landmark_positions(mesh, landmarks: dict) -> dict:
    """``{name: (3,)}`` of material points ``{name: (element index, ξ)}`` on ``mesh`` (mm)."""
    import torch

    names = list(landmarks)
    el = torch.as_tensor([landmarks[k][0] for k in names])
    xi = torch.as_tensor(np.stack([landmarks[k][1] for k in names]), dtype=mesh.dtype)
    with torch.no_grad():
        x = mesh.evaluate(el, xi).detach().cpu().numpy()
    return {k: x[i] for i, k in enumerate(names)}


# ---------------------------------------------------------------------------------------------- the problem
@dataclass
class Problem:
    """Everything both methods get: registered scan, face-region points, template, landmarks."""

    case: FaceCase
    transform: object  # facemorph.scan.registration.Transform, scan -> model
    scan: object  # the registered Scan (model frame)
    region: np.ndarray  # (N_scan,) bool: the face region
    keep: np.ndarray  # (N_scan,) bool: the points fitted and measured (the region, or a subset of it)
    points: np.ndarray  # (N, 3) face-region scan points (model frame)
    normals: np.ndarray  # (N, 3) their vertex normals
    target: object  # the face-region scan as a trimesh.Trimesh (nricp's target)
    template: object  # the template skin tessellation, trimesh.Trimesh
    names: list  # model landmark names used
    targets: np.ndarray  # (L, 3) registered scan landmarks (model names' iBUG counterparts)
    lm_tri: np.ndarray  # (L,) template triangles of the landmarks
    lm_bary: np.ndarray  # (L, 3) barycentric coordinates
    resolution: int
    crop: float


def make_problem(model: str = "auto", resolution: int = 4, crop: float = 25.0, max_points: int = 0,
                 seed: int = 0, face: str = "james") -> Problem:
    """Load the face (James by default) and the model, register, crop the face region, tessellate the
    template. ``face``: ``james`` (iBUG-68 landmarks, :data:`MODEL_TO_IBUG`) or a face of :mod:`facemorph.io.data`
    whose landmarks already carry the model's canonical names (``afm_template``, ``mediapipe_face``)."""
    import torch
    import trimesh

    from facemorph.fit.projection import project_to_faces
    from facemorph.io import data
    from facemorph.io.meshes import to_trimesh
    from facemorph.scan.registration import RegistrationOptions, register

    if face == "james":
        scan, lms = data.james()
        case = load_case(model, lms)
    else:
        if model == "shell":
            raise ValueError("--model shell derives its landmarks from James's iBUG ones: use it with --face james")
        scan, lms = getattr(data, face)()
        case = load_case("fsaverage", lms)
        shared = [k for k in case.landmarks if k in lms]
        case.landmarks = {k: case.landmarks[k] for k in shared}
        case.mapping = {k: k for k in shared}
        case.notes.append(f"face {face}: {len(shared)} landmarks shared with the model by name")
    host = case.host
    model_pos = landmark_positions(host, case.landmarks)
    scan_lms = scan_landmarks(case, lms)
    T = register(scan, scan_lms, model_pos, options=RegistrationOptions(scale=True, robust=True, icp=False))
    reg = T.apply(scan)
    reg_tm = reg.to_trimesh()
    normals_all = np.asarray(reg_tm.vertex_normals, dtype=np.float64)

    with torch.no_grad():
        pr = project_to_faces(host, torch.as_tensor(reg.points, dtype=host.dtype), group=GROUP)
    region = (~pr.on_boundary & (pr.distance <= crop)).numpy()
    target_scan = reg.select(region)
    target = trimesh.Trimesh(target_scan.points, target_scan.faces, process=False)
    keep = region.copy()
    if max_points and keep.sum() > max_points:  # a subset of the points; nricp's target stays the whole region
        sub = np.random.default_rng(seed).choice(np.flatnonzero(region), max_points, replace=False)
        keep = np.zeros_like(region)
        keep[sub] = True

    template = to_trimesh(host, GROUP, resolution)
    names = [k for k in case.landmarks if T.residuals.get(k) is not None and k not in T.rejected]
    targets = np.stack([T.apply(scan_lms[k]) for k in names])
    onsurf = np.stack([model_pos[k] for k in names])
    closest, _, tri = trimesh.proximity.closest_point(template, onsurf)
    bary = trimesh.triangles.points_to_barycentric(template.triangles[tri], closest)
    return Problem(case, T, reg, region, keep, reg.points[keep], normals_all[keep], target, template, names, targets,
                   np.asarray(tri, np.int64), bary, resolution, crop)


# ---------------------------------------------------------------------------------------------- the methods
def run_facemorph(prob: Problem, options: dict | None = None) -> tuple[dict, object]:
    """``fit_surface`` on the problem; returns (timings + fit metrics, FitResult)."""
    import torch

    from facemorph.fit import FitOptions, Landmarks, fit_surface

    options = dict(options or {})
    how = options.pop("_landmarks", "landmarks")
    opts = FitOptions(**dict(FM_OPTIONS, **options))
    el = torch.as_tensor([prob.case.landmarks[k][0] for k in prob.names])
    xi = torch.as_tensor(np.stack([prob.case.landmarks[k][1] for k in prob.names]), dtype=torch.float64)
    lm = Landmarks(el, xi, torch.as_tensor(prob.targets, dtype=torch.float64), tuple(prob.names))
    pts = torch.as_tensor(prob.points, dtype=torch.float64)
    nrm = torch.as_tensor(prob.normals, dtype=torch.float64)
    t0, c0 = time.perf_counter(), time.process_time()
    res = fit_surface(prob.case.host, pts, opts, normals=nrm, landmarks=lm if how == "landmarks" else None)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    m = res.metrics
    return {"time_s": elapsed, "cpu_s": cpu, "iterations": m["iterations"], "evaluations": m["evaluations"],
            "points_used": m["points_used"], "own_rms": m["rms_final"],
            "volume_change_percent": m["volume_change_percent"], "min_jacobian": m["min_jacobian"]}, res


def run_nricp(prob: Problem, steps=None, distance_threshold: float = NRICP_THRESHOLD) -> tuple[dict, np.ndarray]:
    """``nricp_amberg`` of the template onto the face-region scan; returns (timings, deformed vertices)."""
    from trimesh.registration import nricp_amberg

    src = prob.template.copy()
    tgt = prob.target.copy()
    t0, c0 = time.perf_counter(), time.process_time()
    V = nricp_amberg(src, tgt, source_landmarks=(prob.lm_tri, prob.lm_bary), target_positions=prob.targets.copy(),
                     steps=steps, distance_threshold=distance_threshold)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"time_s": elapsed, "cpu_s": cpu, "steps": steps if steps is not None else "trimesh default",
            "distance_threshold": distance_threshold}, np.asarray(V, dtype=np.float64)


# ---------------------------------------------------------------------------------------------- metrics
def _rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(d))))


def tri_distances(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances ``(N,)`` of ``points`` to a triangle mesh (``trimesh.proximity.closest_point``), and whether
    each closest point lies on a boundary edge of the mesh ``(N,)`` (the point is beyond the surface's edge)."""
    import trimesh

    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(triangles, dtype=np.int64)
    tm = trimesh.Trimesh(V, F, process=False)
    c, d, tri = trimesh.proximity.closest_point(tm, points)
    e = np.sort(np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], 1), axis=-1)  # (T, 3, 2)
    uniq, inv, cnt = np.unique(e.reshape(-1, 2), axis=0, return_inverse=True, return_counts=True)
    on_edge = (cnt[inv.reshape(-1)] == 1).reshape(-1, 3)[tri]  # (N, 3): the closest triangle's free edges
    a, b = V[e[tri, :, 0]], V[e[tri, :, 1]]  # (N, 3, 3) edge end points
    ab = b - a
    t = np.clip(((c[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1)
    gap = np.linalg.norm(a + t[..., None] * ab - c[:, None], axis=-1)
    boundary = (on_edge & (gap <= 1e-6 * np.linalg.norm(ab, axis=-1))).any(1)
    return np.asarray(d, dtype=np.float64), boundary


def tri_landmarks(prob: Problem, vertices: np.ndarray) -> np.ndarray:
    """The landmarks' barycentric points ``(L, 3)`` on a deformed template."""
    tri = prob.template.faces[prob.lm_tri]
    return np.einsum("lk,lkc->lc", prob.lm_bary, vertices[tri])


def measure_hermite(prob: Problem, mesh) -> dict:
    """Data RMS to the Hermite skin and to its tessellation, landmark RMS (see the module notes)."""
    import torch

    from facemorph.fit.projection import project_to_faces
    from facemorph.io.meshes import to_trimesh

    with torch.no_grad():
        pr = project_to_faces(mesh, torch.as_tensor(prob.points, dtype=mesh.dtype), group=GROUP)
    d = pr.distance.numpy()
    tm = to_trimesh(mesh, GROUP, prob.resolution)
    if not np.array_equal(np.asarray(tm.faces), np.asarray(prob.template.faces)):
        raise RuntimeError("the fitted skin's tessellation differs from the template's")
    dt, bt = tri_distances(np.asarray(tm.vertices), np.asarray(tm.faces), prob.points)
    lm = landmark_positions(mesh, {k: prob.case.landmarks[k] for k in prob.names})
    el = np.linalg.norm(np.stack([lm[k] for k in prob.names]) - prob.targets, axis=1)
    return {"data_rms": _rms(d), "data_p95": float(np.percentile(d, 95)), "data_max": float(d.max()),
            "data_rms_tri": _rms(dt), "data_max_tri": float(dt.max()), "data_rms_tri_interior": _rms(dt[~bt]),
            "boundary_points": int(pr.on_boundary.sum()), "boundary_points_tri": int(bt.sum()),
            "landmark_rms": _rms(el), "landmark_errors": {k: float(v) for k, v in zip(prob.names, el)}}


def measure_triangles(prob: Problem, vertices: np.ndarray) -> dict:
    """Data RMS to a deformed template triangle mesh and its landmark RMS."""
    d, bt = tri_distances(vertices, np.asarray(prob.template.faces), prob.points)
    el = np.linalg.norm(tri_landmarks(prob, vertices) - prob.targets, axis=1)
    return {"data_rms": _rms(d), "data_p95": float(np.percentile(d, 95)), "data_max": float(d.max()),
            "data_rms_tri": _rms(d), "data_max_tri": float(d.max()), "data_rms_tri_interior": _rms(d[~bt]),
            "boundary_points_tri": int(bt.sum()), "landmark_rms": _rms(el),
            "landmark_errors": {k: float(v) for k, v in zip(prob.names, el)}}


def compare(prob: Problem, variants: dict | None = None, nricp_variants: dict | None = None) -> dict:
    """Run every variant of both methods on ``prob``; returns the result dictionary (no machine information).

    ``variants``: ``{name: FitOptions overrides}`` (default :data:`FM_VARIANTS`); ``nricp_variants``:
    ``{name: steps}`` (default :data:`NRICP_VARIANTS`).
    """
    import torch

    from facemorph.fit import FitOptions, fit_surface

    variants = FM_VARIANTS if variants is None else variants
    nricp_variants = NRICP_VARIANTS if nricp_variants is None else nricp_variants
    T = prob.transform
    initial = measure_hermite(prob, prob.case.host)
    out = {
        "model": prob.case.source,
        "registration": {"scale": T.scale, "rotation_deg": T.angle_deg, "landmark_rms": T.landmark_rms,
                         "rejected": list(T.rejected), "residuals": T.residuals},
        "landmarks": {k: prob.case.mapping[k] for k in prob.names},
        "points": int(len(prob.points)),
        "face_region_points": int(prob.region.sum()),
        "scan_points": int(len(prob.region)),
        "crop_mm": prob.crop,
        "resolution": prob.resolution,
        "template": {"vertices": int(len(prob.template.vertices)), "triangles": int(len(prob.template.faces)),
                     "mean_edge_mm": float(prob.template.edges_unique_length.mean()),
                     "host_elements": int(prob.case.host.n_elements),
                     "skin_faces": int(len(prob.case.host.faces_of(GROUP)))},
        "initial": {k: initial[k] for k in ("data_rms", "data_p95", "data_rms_tri", "landmark_rms")},
    }
    # warm-up (untimed): torch's lazy imports on the first L-BFGS step
    # (all the points: a fit to a sparse subset is ill-posed and may fold elements, which FitError reports)
    warm = FitOptions(**dict(FM_OPTIONS, max_outer=1, max_inner=2))
    fit_surface(prob.case.host, torch.as_tensor(prob.points), warm)
    for name, over in variants.items():
        fm, res = run_facemorph(prob, over)
        fm["options"] = {k: v for k, v in dict(FM_OPTIONS, **over).items()}
        fm.update(measure_hermite(prob, res.mesh))
        fm["rms_per_round"] = [h["rms"] for h in res.history]
        out[name] = fm
    for name, steps in nricp_variants.items():
        nr, V = run_nricp(prob, steps)
        nr.update(measure_triangles(prob, V))
        out[name] = nr
    out["notes"] = list(prob.case.notes)
    return out


def _rounded(x, digits: int = 4):
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    if isinstance(x, dict):
        return {k: _rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v, digits) for v in x]
    return x


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="auto", choices=["auto", "fsaverage", "shell"])
    ap.add_argument("--resolution", type=int, default=4, help="template tessellation per face side")
    ap.add_argument("--crop", type=float, default=25.0, help="mm: the face region's largest distance to the template")
    ap.add_argument("--max-points", type=int, default=0, help="fit and measure at most this many points (0: all)")
    ap.add_argument("--max-outer", type=int, default=FM_OPTIONS["max_outer"], help="facemorph's ICP rounds")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--face", default="james", choices=["james", "afm_template", "mediapipe_face"],
                    help="the face to fit (facemorph.io.data; default james)")
    args = ap.parse_args(argv)
    import torch
    import trimesh

    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    prob = make_problem(args.model, args.resolution, args.crop, args.max_points, face=args.face)
    t_setup = time.perf_counter() - t0
    out = {"bench": "peer_nricp", "face": args.face,
           "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                       "cpus": os.cpu_count(), "threads": args.threads, "torch": torch.__version__,
                       "trimesh": trimesh.__version__, "load_1min": os.getloadavg()[0]}}
    variants = {k: dict(v, max_outer=args.max_outer) for k, v in FM_VARIANTS.items()}
    out.update(compare(prob, variants))
    out["setup_s"] = t_setup
    out["total_s"] = time.perf_counter() - t0
    print(json.dumps(_rounded(out)))


if __name__ == "__main__":
    main()
