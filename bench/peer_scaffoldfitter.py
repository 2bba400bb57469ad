"""facemorph against ABI's scaffoldfitter on one problem with a known, exactly volume-preserving answer.

Prints ONE JSON line ``{"bench": "peer_scaffoldfitter", "machine": ..., "points": N, "facemorph": {...},
"scaffoldfitter": {...}, "scaffoldfitter_1iteration": {...}, "speedup": ..., ...}``.

    python bench/peer_scaffoldfitter.py [--points 5000] [--elements 6 4 1] [--noise 0.2] [--seed 0]
                                        [--repeat 2] [--fm-repeat 3] [--threads 1] [--sweep] [--keep DIR]

The problem
    *Reference*: scaffoldmaker's ``MeshType_3d_box1`` (tricubic Hermite, no cross derivatives), ``--elements``
    6 × 4 × 1, scaled to 120 × 80 × 15 mm (x, y, thickness z), written as EX by Zinc with faces and a face
    group ``top`` (the exterior ξ₃ = 1 faces: the "skin").
    *Truth*: the shear φ(X) = (X, Y, Z + f(X, Y)), f a Gaussian bump of amplitude ``--amplitude`` (5 mm) and
    width σ = 25 mm. det ∇φ = 1: volume is preserved exactly; every column of tissue moves rigidly up.
    *Data*: ``--points`` points area-uniform on the deformed top surface z = 15 + f(x, y) (rejection on
    √(1 + |∇f|²)), plus isotropic Gaussian noise of ``--noise`` mm, written as a Zinc ``datapoints`` EX file
    whose points are in a group ``top`` (scaffoldfitter projects a data group onto the model group of the
    same name). *Material points*: 2000 random (element, ξ) in the volume and 500 on the skin (ξ₃ = 1); their
    true deformed positions are φ of their reference positions. ``truth_data_rms`` is the RMS distance of the
    points to the exact deformed surface: a fit below it is fitting the noise.

The fits, each timed (wall clock and process CPU; best of ``--repeat`` for scaffoldfitter and of all
facemorph runs, ``--fm-repeat`` of which precede each scaffoldfitter run so that both peers' bests come from
the same stretch of a shared machine's load) from reading its inputs to holding the fitted mesh, imports
excluded (facemorph first does a tiny warm-up fit so that torch's lazy imports, e.g.
``torch._dynamo`` on the first L-BFGS, are not timed; Zinc has none):
    *scaffoldfitter* 0.11: ``Fitter(model.exf, data.exf)``, ``load()``, one ``FitterStepFit`` with
    ``SF_SETTINGS``, ``run()``. It is Zinc's Newton solver, single-threaded.
    *facemorph*: ``facemorph.io.exformat.read_ex(model.exf)``, ``facemorph.fit.fit_surface`` on ``top``
    with ``FM_OPTIONS``. torch runs with ``--threads`` (1) intra-op threads: like Zinc, one core; and on this
    shared 2-core machine two OpenMP threads made every small kernel ~10× slower (measured: one objective +
    gradient 2.4 ms CPU with 1 thread, 22 ms with 2; one 5000-point projection 0.1 s vs 1.1 s).

Both fitted meshes are measured by the same code: the fitted scaffoldfitter model is written by Zinc
(outside the timing, field ``coordinates``) and read back with ``read_ex``; data RMS is the RMS distance of
all N points to the ``top`` faces (:func:`facemorph.fit.projection.project_to_faces`), volume is
``HermiteMesh.volume`` (exact Gauss rule), material RMS is against φ.

scaffoldfitter settings (``SF_SETTINGS``; chosen by the sweep ``--sweep`` reruns, on this problem):
    Its defaults (no strain and no curvature penalty) are ill-posed for a volume fitted on one face: the deep
    surface floats (with strain 0 the sweep gave volume changes of 10²–10⁵ % and inverted elements). With a
    strain penalty 1e-6…1e-3 and curvature ≤ 1 every setting reaches data RMS 0.2011–0.2013 mm, and the
    penalties decide the interior (material RMS, 3 iterations): strain 1e-4 with curvature 1e-2 / 0.1 / 1 /
    10 → 0.46 / 0.26 / 0.11 / 0.10 mm (the last at data RMS 0.2020); strain 1e-5 → 0.26 / 0.11 / 0.099;
    strain 1e-6, curvature 0.1 / 1 → 0.10 / 0.099; strain 1e-3 → 0.51 / 0.46 / ... We use the best material
    RMS at the lowest data RMS: strain 1e-5, curvature 1.0 (volume −0.17 %), the default sliding factor 0.1,
    Newton sub-iterations 1, and 3 iterations (re-projections): "a few", and the number of ICP rounds
    facemorph's default tolerance takes here. Its result hardly changes after the first iteration (data RMS
    0.20129 → 0.20123 mm, material RMS 0.094 → 0.099 mm over 1 → 3), so ``scaffoldfitter_1iteration`` is
    run and reported too, the cheapest fair scaffoldfitter, with ``speedup_vs_1iteration`` against it.

facemorph settings (``FM_OPTIONS``; anything not listed is the :class:`~facemorph.fit.FitOptions` default):
    ``exclude_boundary=False``: the data span the skin patch exactly, so points whose closest point is on its
    edge are real data (noise pushes them beyond); excluding them lost 21 points and 0.03 mm material RMS.
    ``tol=1e-3``: stop when the data RMS changes, or another round is predicted to change it, by < 0.1 %
    (2 rounds when the rule was the change alone; since the prediction, 1).
    ``sliding=0.3``: a point-to-point data term anchors each point to the material point it projected to,
    so ICP creeps (a mesh edge grows towards the ~20 points beyond it a fraction of the way per round: 15
    point-to-point rounds still gained); with the tangential residual weighted by 0.3² (points beyond the
    free edge slide only along it) two rounds get there. scaffoldfitter's own sliding factor is 0.1.
    ``alpha = beta = 1e-5``: the default surface smoothing (1e-3) is stiffer than scaffoldfitter's penalties
    and kept the interior 0.0007 mm RMS above it; 1e-5 follows the data as closely. Sweep on this problem
    (2 rounds; data RMS / material RMS mm): sliding 0.1: 0.20114 / 0.061; 0.3: 0.20119 / 0.044 (used);
    1 (point-to-point): 0.20131 / 0.038 (with α = β = 1e-6 it reaches 0.20123 after 8 rounds); the
    defaults (α = β = 1e-3, sliding 1): 0.20197 / 0.028. Below ``truth_data_rms`` a lower data RMS is noise
    fitted, so these settings trade a little material accuracy (still less than half scaffoldfitter's
    error) for scaffoldfitter's data RMS. The defaults also include ``volume_smoothing=1e-5`` (the deep
    surface is free here and neither data nor the volume term fix its sliding; scaffoldfitter's strain
    penalty acts over the volume likewise) and the dense Cholesky preconditioner (840 unknowns).

Measured 2026-12-22 (Intel Xeon, 2 cores, load 0.9; docs/benchmarks.md), commit 5ba4563: facemorph 0.227 s,
1 round, 4 evaluations, data RMS 0.20126 mm (0.015 % above scaffoldfitter's), volume −0.0012 %, material RMS
0.041 mm; scaffoldfitter 9.88 s: 43.5×. The first run, commit 891d684:
    facemorph 0.278 s wall / 0.278 s CPU, best of 12 (slowest 0.305 s; 2 ICP rounds, 6 L-BFGS evaluations),
    data RMS 0.20119 mm, volume −0.00006 %, material RMS 0.044 mm; scaffoldfitter (3 iterations) 6.84 s,
    0.20123 mm, −0.17 %, 0.099 mm; scaffoldfitter (1 iteration) 2.34 s, 0.20129 mm, +0.10 %, 0.094 mm;
    truth_data_rms 0.2026 mm. Speedup 24.6× against 3 iterations (CPU 24.6×), 8.4× against 1; every goal
    met. Where facemorph's time goes: 3 projections of the 5,000 points 0.14 s, 3 dense factorizations
    0.07 s, 2 data assemblies 0.03 s, 6 objective + gradient evaluations and L-BFGS 0.02 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench/cases.py

SIZE = (120.0, 80.0, 15.0)  # mm: x, y, thickness z
SIGMA = 25.0  # mm: width of the bump
GROUP = "top"
N_MATERIAL = (2000, 500)  # material points in the volume, on the skin

#: scaffoldfitter settings of the reported run (see the module docstring and ``--sweep``).
SF_SETTINGS = {
    "strain_penalty": 1e-5,
    "curvature_penalty": 1.0,
    "sliding_factor": 0.1,
    "iterations": 3,
    "max_sub_iterations": 1,
}

#: facemorph FitOptions for the flat box (everything else is the default; reasons in the docstring): the
#: point-to-point term with sliding, whose anchoring is the right prior for this truth (no tangential motion).
FM_OPTIONS = {"data": "point", "sliding": 0.3, "smoothing_units": "xi", "alpha": (1e-5, 1e-5), "beta": (1e-5, 1e-5, 1e-5),
              "volume_local": 100.0, "volume_smoothing": 1e-5, "exclude_boundary": False, "tol": 1e-3,
              "decrease_tol": 0.0}
#: ... and for the curved shell: facemorph's defaults (the point-to-surface term).
FM_OPTIONS_SHELL: dict = {}


# ---------------------------------------------------------------------------------------------- the problem
def bump(x: np.ndarray, y: np.ndarray, amplitude: float) -> np.ndarray:
    cx, cy = SIZE[0] / 2, SIZE[1] / 2
    return amplitude * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * SIGMA**2))


def bump_grad(x: np.ndarray, y: np.ndarray, amplitude: float) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = SIZE[0] / 2, SIZE[1] / 2
    f = bump(x, y, amplitude)
    return -f * (x - cx) / SIGMA**2, -f * (y - cy) / SIGMA**2


def phi(X: np.ndarray, amplitude: float) -> np.ndarray:
    """The true deformation ``(..., 3) -> (..., 3)``: a shear along the thickness, det ∇φ = 1."""
    out = np.array(X, dtype=np.float64, copy=True)
    out[..., 2] += bump(X[..., 0], X[..., 1], amplitude)
    return out


def sample_skin(n: int, amplitude: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` points area-uniform on the deformed top surface z = T + f(x, y), plus Gaussian noise (mm)."""
    out, have = [], 0
    gmax = amplitude / SIGMA * math.exp(-0.5)  # max |∇f| of a Gaussian
    wmax = math.sqrt(1 + gmax**2)
    while have < n:
        m = 2 * n
        x = rng.uniform(0, SIZE[0], m)
        y = rng.uniform(0, SIZE[1], m)
        gx, gy = bump_grad(x, y, amplitude)
        keep = rng.uniform(0, wmax, m) < np.sqrt(1 + gx**2 + gy**2)
        x, y = x[keep], y[keep]
        out.append(np.stack([x, y, SIZE[2] + bump(x, y, amplitude)], 1))
        have += len(x)
    pts = np.concatenate(out)[:n]
    return pts + rng.normal(0.0, noise, pts.shape)


def truth_distance(points: np.ndarray, amplitude: float, iterations: int = 30) -> np.ndarray:
    """Distance of ``points`` to the exact deformed top surface (Gauss–Newton on its (x, y) graph)."""
    p = np.asarray(points, dtype=np.float64)
    xy = p[:, :2].copy()
    for _ in range(iterations):
        fx, fy = bump_grad(xy[:, 0], xy[:, 1], amplitude)
        z = SIZE[2] + bump(xy[:, 0], xy[:, 1], amplitude)
        r = np.stack([xy[:, 0] - p[:, 0], xy[:, 1] - p[:, 1], z - p[:, 2]], 1)
        # J = [[1, 0], [0, 1], [fx, fy]]: solve (JᵀJ) δ = −Jᵀr in closed form (2 × 2)
        a, b, c = 1 + fx * fx, fx * fy, 1 + fy * fy
        g1, g2 = r[:, 0] + fx * r[:, 2], r[:, 1] + fy * r[:, 2]
        det = a * c - b * b
        xy -= np.stack([(c * g1 - b * g2) / det, (a * g2 - b * g1) / det], 1)
    surf = np.stack([xy[:, 0], xy[:, 1], SIZE[2] + bump(xy[:, 0], xy[:, 1], amplitude)], 1)
    return np.linalg.norm(surf - p, axis=1)


def make_reference(path: str, elements: tuple[int, int, int]) -> None:
    """scaffoldmaker box scaled to ``SIZE``, with faces and the face group ``top`` (ξ₃ = 1), written by Zinc."""
    from cmlibs.zinc.context import Context
    from cmlibs.zinc.element import Element
    from cmlibs.zinc.field import FieldGroup
    from scaffoldmaker.meshtypes.meshtype_3d_box1 import MeshType_3d_box1
    from scaffoldmaker.scaffoldpackage import ScaffoldPackage

    ctx = Context("reference")
    region = ctx.getDefaultRegion()
    settings = {f"Number of elements {i + 1}": int(n) for i, n in enumerate(elements)}
    sp = ScaffoldPackage(MeshType_3d_box1, {"scaffoldSettings": settings, "scale": list(SIZE)})
    sp.generate(region, applyTransformation=True)  # generateMesh defines all faces
    fm = region.getFieldmodule()
    fm.beginChange()
    group = fm.createFieldGroup()
    group.setName(GROUP)
    group.setManaged(True)
    group.setSubelementHandlingMode(FieldGroup.SUBELEMENT_HANDLING_MODE_FULL)  # faces bring their lines, nodes
    top = group.createMeshGroup(fm.findMeshByDimension(2))
    top.addElementsConditional(fm.createFieldAnd(fm.createFieldIsOnFace(Element.FACE_TYPE_XI3_1),
                                                 fm.createFieldIsExterior()))
    fm.endChange()
    if top.getSize() != elements[0] * elements[1]:
        raise RuntimeError(f"top group has {top.getSize()} faces, expected {elements[0] * elements[1]}")
    region.writeFile(path)


def write_datapoints(path: str, points: np.ndarray, group_name: str = GROUP) -> None:
    """Zinc ``datapoints`` with coordinate field ``data_coordinates``, all in group ``group_name``."""
    from cmlibs.zinc.context import Context
    from cmlibs.zinc.field import Field

    ctx = Context("data")
    region = ctx.getDefaultRegion()
    fm = region.getFieldmodule()
    fm.beginChange()
    coords = fm.createFieldFiniteElement(3)
    coords.setName("data_coordinates")
    coords.setTypeCoordinate(True)
    coords.setManaged(True)
    datapoints = fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_DATAPOINTS)
    nt = datapoints.createNodetemplate()
    nt.defineField(coords)
    group = fm.createFieldGroup()
    group.setName(group_name)
    group.setManaged(True)
    ng = group.createNodesetGroup(datapoints)
    cache = fm.createFieldcache()
    for i, p in enumerate(points.tolist()):
        node = datapoints.createNode(i + 1, nt)
        cache.setNode(node)
        coords.assignReal(cache, p)
        ng.addNode(node)
    fm.endChange()
    region.writeFile(path)


class Problem:
    """Files, data, material points and truth of one comparison (see the module docstring)."""

    group = GROUP
    case = "box"

    def __init__(self, tmp: str, elements=(6, 4, 1), n_points=5000, amplitude=5.0, noise=0.2, seed=0,
                 n_material=N_MATERIAL):
        import torch

        from facemorph.io.exformat import read_ex

        rng = np.random.default_rng(seed)
        os.makedirs(tmp, exist_ok=True)
        self.tmp, self.elements, self.amplitude, self.noise = tmp, tuple(elements), amplitude, noise
        self.model_path = os.path.join(tmp, "reference.exf")
        self.data_path = os.path.join(tmp, "data.exf")
        make_reference(self.model_path, self.elements)
        self.points = sample_skin(n_points, amplitude, noise, rng)
        write_datapoints(self.data_path, self.points)
        self.ref = ref = read_ex(self.model_path)
        n_top = self.elements[0] * self.elements[1]
        if GROUP not in ref.groups or len(ref.groups[GROUP].faces) != n_top:
            raise RuntimeError(f"read_ex did not give group {GROUP!r} the {n_top} top faces: "
                               f"{ {k: v.sizes() for k, v in ref.groups.items()} }")
        nv, ns = n_material
        self.mat_el = np.concatenate([rng.integers(0, ref.n_elements, nv),
                                      rng.choice(ref.groups[GROUP].faces[:, 0], ns)])
        self.mat_xi = rng.uniform(0, 1, (nv + ns, 3))
        self.mat_xi[nv:, 2] = 1.0
        self.skin = slice(nv, nv + ns)
        with torch.no_grad():
            X = ref.evaluate(torch.as_tensor(self.mat_el), torch.as_tensor(self.mat_xi, dtype=ref.dtype)).numpy()
            self.V0 = float(ref.volume())
        self.truth = phi(X, amplitude)
        self.truth_data_rms = float(np.sqrt(np.mean(truth_distance(self.points, amplitude) ** 2)))

    def ensure_group(self, mesh, notes: list | None = None) -> None:
        """Give a fitted ``mesh`` the reference's face group ``top`` (by element identifier) if its file lacks it.

        scaffoldfitter's fitted model keeps the reference's topology and identifiers, so the faces carry over.
        """
        from facemorph.mesh import MeshGroup

        g = mesh.groups.get(self.group)
        if g is not None and len(g.faces):
            return
        rg = self.ref.groups[self.group]
        el = mesh.element_index(self.ref.element_ids[rg.faces[:, 0]])
        mesh.groups[self.group] = MeshGroup(faces=np.stack([el, rg.faces[:, 1]], 1), nodes=rg.nodes)
        if notes is not None:
            notes.append(f"the fitted scaffoldfitter file holds only its coordinate field, no groups: group {self.group!r} "
                         "was taken from the reference by element identifier")

    def measure(self, mesh) -> dict:
        """Data RMS / max (all points, to ``top``), volume change, material-point RMS, min det J."""
        import torch

        from facemorph.fit.projection import project_to_faces

        with torch.no_grad():
            pr = project_to_faces(mesh, torch.as_tensor(self.points, dtype=mesh.dtype), group=self.group)
            d = pr.distance
            x = mesh.evaluate(torch.as_tensor(self.mat_el), torch.as_tensor(self.mat_xi, dtype=mesh.dtype)).numpy()
            V = float(mesh.volume())
            minj = float(mesh.min_jacobians().min())
        err = np.linalg.norm(x - self.truth, axis=1)
        return {
            "data_rms": float(d.pow(2).mean().sqrt()),
            "data_max": float(d.max()),
            "volume_change_percent": 100 * (V - self.V0) / self.V0,
            "material_rms": float(np.sqrt(np.mean(err**2))),
            "material_rms_skin": float(np.sqrt(np.mean(err[self.skin] ** 2))),
            "material_rms_interior": float(np.sqrt(np.mean(err[: self.skin.start] ** 2))),
            "min_jacobian": minj,
        }


class ShellProblem(Problem):
    """The curved case: a patch of scaffoldmaker's ``3D Sphere Shell 1`` with cross derivatives (6 × 4 × 2
    elements, 840 parameters, outer radius 100 mm, wall 15 mm, written by Zinc; ``bench/cases.py``) under
    the isochoric twist-and-bulge of :func:`facemorph.mesh.synthetic.twist_bulge_map` (as much tangential skin
    motion as normal, ~5 mm each); ``points`` noisy points area-uniform on the deformed skin, which they
    cover exactly; material points in the volume and on the skin. ``truth_data_rms`` is the RMS distance of
    the points to the exact deformed skin."""

    group = "skin"
    case = "shell"

    def __init__(self, tmp: str, n_points=3000, noise=0.2, seed=0, n_material=N_MATERIAL, markers: int = 0):
        import torch
        from cases import shell_case, sphere_shell_patch

        from facemorph.io.exformat import read_ex, write_ex
        from facemorph.io.exformat import write_datapoints as fm_write_datapoints
        from facemorph.mesh import Marker
        from facemorph.mesh.synthetic import sample_surface

        os.makedirs(tmp, exist_ok=True)
        self.tmp, self.noise = tmp, noise
        self.model_path = os.path.join(tmp, "shell.exf")
        self.data_path = os.path.join(tmp, "shell_data.exf")
        sphere_shell_patch(self.model_path)
        self.ref = ref = read_ex(self.model_path)
        c = shell_case(ref, n_points, noise, seed, n_material=n_material)
        self.points = c.points.numpy()
        self.markers = markers
        if markers:
            # Markers: skin material points of the model (EX marker_location + marker_name, a 'marker' group)
            # and their true deformed positions in the data file (the data's 'marker' group): what both
            # scaffoldfitter and facemorph take from the files.
            g = torch.Generator().manual_seed(1000 + seed)
            _, me, mxi = sample_surface(ref, self.group, markers, None, generator=g)
            names = [f"marker{i + 1}" for i in range(markers)]
            with torch.no_grad():
                targets = c.phi(ref.evaluate(me, mxi)).numpy()
            ref.markers = [Marker(n, int(e), x.numpy()) for n, e, x in zip(names, me, mxi)]
            write_ex(ref, self.model_path)
            fm_write_datapoints(self.data_path, self.points, dict(zip(names, targets)),
                                {self.group: np.arange(len(self.points))})
        else:
            write_datapoints(self.data_path, self.points, self.group)
        el, xi = c.material
        self.mat_el, self.mat_xi = el.numpy(), xi.numpy()
        self.skin = c.skin
        with torch.no_grad():
            self.V0 = float(ref.volume())
        self.truth = c.material_truth().numpy()
        self.truth_data_rms = c.noise_floor


# ---------------------------------------------------------------------------------------------- the peers
def run_scaffoldfitter(model_path: str, data_path: str, out_path: str, s: dict, stem: str | None = None) -> dict:
    """Fit with scaffoldfitter; afterwards (untimed) write the fitted model, field ``coordinates``, to ``out_path``.

    With ``stem`` scaffoldfitter also writes the model after every iteration to ``{stem}_fit{i}.exf`` (field
    ``fitted coordinates``), inside its timing: for the sweep only.
    """
    from cmlibs.zinc.field import Field
    from scaffoldfitter.fitter import Fitter
    from scaffoldfitter.fitterstepfit import FitterStepFit

    t0, c0 = time.perf_counter(), time.process_time()
    fitter = Fitter(model_path, data_path)
    fitter.load()  # reads both files, first data projections
    t_load = time.perf_counter() - t0
    fit = FitterStepFit()
    fitter.addFitterStep(fit)
    fit.setGroupDataSlidingFactor(None, float(s["sliding_factor"]))
    fit.setGroupStrainPenalty(None, [float(s["strain_penalty"])])
    fit.setGroupCurvaturePenalty(None, [float(s["curvature_penalty"])])
    fit.setNumberOfIterations(int(s["iterations"]))
    fit.setMaximumSubIterations(int(s["max_sub_iterations"]))
    fit.run(stem)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    rms, mx = fitter.getDataRMSAndMaximumProjectionError()

    region = fitter.getRegion()  # the model coordinates field holds the fitted geometry
    sir = region.createStreaminformationRegion()
    sir.setRecursionMode(sir.RECURSION_MODE_OFF)
    srf = sir.createStreamresourceFile(out_path)
    sir.setResourceFieldNames(srf, [fitter.getModelCoordinatesField().getName()])
    sir.setResourceDomainTypes(srf, Field.DOMAIN_TYPE_NODES | Field.DOMAIN_TYPE_MESH1D
                               | Field.DOMAIN_TYPE_MESH2D | Field.DOMAIN_TYPE_MESH3D)
    if region.write(sir) != 1:  # RESULT_OK
        raise RuntimeError(f"Zinc could not write {out_path}")
    fitter.cleanup()
    return {"time_s": elapsed, "cpu_s": cpu, "load_s": t_load, "own_rms": rms, "own_max": mx}


def run_facemorph(model_path: str, points: np.ndarray, options: dict, group: str = GROUP,
                  data_path: str | None = None) -> tuple[dict, object]:
    """Read the model with ``read_ex`` and fit it with ``fit_surface``; returns (timings + metrics, mesh). With
    ``data_path``, the data file's named markers are the landmarks of the model's markers of those names."""
    import torch

    from facemorph.fit import FitOptions, Landmarks, fit_surface
    from facemorph.io.exformat import read_datapoints, read_ex

    opts = FitOptions(group=group, **options)
    t0, c0 = time.perf_counter(), time.process_time()
    mesh = read_ex(model_path)
    landmarks = None
    if data_path is not None and mesh.markers:
        dm = read_datapoints(data_path).markers
        mk = [m for m in mesh.markers if m.name in dm]
        if mk:
            landmarks = Landmarks(torch.as_tensor([m.element for m in mk]),
                                  torch.as_tensor(np.stack([m.xi for m in mk]), dtype=torch.float64),
                                  torch.as_tensor(np.stack([dm[m.name] for m in mk]), dtype=torch.float64),
                                  tuple(m.name for m in mk))
    res = fit_surface(mesh, torch.as_tensor(points, dtype=torch.float64), opts, landmarks=landmarks)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    m = res.metrics
    return {"time_s": elapsed, "cpu_s": cpu, "fit_time_s": m["time_s"], "iterations": m["iterations"],
            "rounds": m["rounds"], "converged": m["converged"], "stop_reason": m["stop_reason"],
            "evaluations": m["evaluations"], "points_used": m["points_used"], "own_rms": m["rms_final"]}, res.mesh


def _best(runs: list[dict]) -> dict:
    best = dict(min(runs, key=lambda r: r["time_s"]))
    best["time_s_all"] = [r["time_s"] for r in runs]
    best["cpu_s"] = min(r["cpu_s"] for r in runs)
    return best


def compare(prob: Problem, repeat: int = 2, sf_settings: dict | None = None, fm_options: dict | None = None,
            one_iteration: bool = True, fm_repeat: int = 3) -> dict:
    """Run both peers on ``prob``; returns the result dictionary (without machine information).

    The timed runs are interleaved, ``fm_repeat`` facemorph fits before each of the ``repeat`` scaffoldfitter
    fits, so that both peers' best times come from the same stretch of a shared machine's load.
    """
    from facemorph.io.exformat import read_ex

    sf_settings = dict(SF_SETTINGS if sf_settings is None else sf_settings)
    fm_options = dict(FM_OPTIONS if fm_options is None else fm_options)
    notes: list[str] = []

    # warm-up: torch's lazy imports (torch._dynamo on the first L-BFGS step, scipy's KD-tree) are not timed
    run_facemorph(prob.model_path, prob.points[:200], dict(fm_options, max_outer=1, max_inner=2), prob.group)
    variants = [("scaffoldfitter", sf_settings)]
    if one_iteration and sf_settings["iterations"] != 1:
        variants.append(("scaffoldfitter_1iteration", dict(sf_settings, iterations=1)))
    fm_runs: list[dict] = []
    sf_runs: dict[str, list[dict]] = {name: [] for name, _ in variants}
    mesh = None
    for _ in range(max(1, repeat)):
        for name, s in variants:
            for _ in range(max(1, fm_repeat)):
                info, mesh = run_facemorph(prob.model_path, prob.points, fm_options, prob.group,
                                           prob.data_path if getattr(prob, "markers", 0) else None)
                fm_runs.append(info)
            path = os.path.join(prob.tmp, f"{name}_fitted.exf")
            sf_runs[name].append(run_scaffoldfitter(prob.model_path, prob.data_path, path, s))
    fm = _best(fm_runs)
    fm["options"] = fm_options
    fm.update(prob.measure(mesh))
    out = {"facemorph": fm}
    if fm_options:  # facemorph's defaults too, timed once
        info, m_def = run_facemorph(prob.model_path, prob.points, {}, prob.group)
        out["facemorph_defaults"] = {**info, **prob.measure(m_def)}
    if getattr(prob, "markers", 0):  # the same fit without its markers, timed once
        info, m_nom = run_facemorph(prob.model_path, prob.points, fm_options, prob.group)
        out["facemorph_without_markers"] = {**info, **prob.measure(m_nom)}
    for name, s in variants:
        path = os.path.join(prob.tmp, f"{name}_fitted.exf")
        sf = _best(sf_runs[name])
        sf["settings"] = s
        fitted = read_ex(path)
        prob.ensure_group(fitted, notes)
        sf.update(prob.measure(fitted))
        out[name] = sf
    out["speedup"] = out["scaffoldfitter"]["time_s"] / fm["time_s"]
    out["speedup_cpu"] = out["scaffoldfitter"]["cpu_s"] / fm["cpu_s"]
    if "scaffoldfitter_1iteration" in out:
        out["speedup_vs_1iteration"] = out["scaffoldfitter_1iteration"]["time_s"] / fm["time_s"]
    sfm = out["scaffoldfitter"]
    out["goal"] = {
        "faster_20x": out["speedup"] >= 20,
        "data_rms_equal_or_better": fm["data_rms"] <= sfm["data_rms"],
        "smaller_volume_change": abs(fm["volume_change_percent"]) < abs(sfm["volume_change_percent"]),
        "lower_material_rms": fm["material_rms"] < sfm["material_rms"],
        "data_rms_within_1pct_of_noise_floor": abs(fm["data_rms"] / prob.truth_data_rms - 1) <= 0.01,
    }
    if prob.case == "shell":
        out["goal"].update({"rounds_le_3": fm["rounds"] <= 3, "fit_le_1s": fm["fit_time_s"] <= 1.0,
                            "volume_change_le_0.01pct": abs(fm["volume_change_percent"]) <= 0.01})
        if "facemorph_without_markers" in out:
            out["goal"]["markers_lower_material_rms"] = (
                fm["material_rms"] < out["facemorph_without_markers"]["material_rms"])
    else:
        out["goal"]["material_rms_le_0.05mm"] = fm["material_rms"] <= 0.05
    out["notes"] = sorted(set(notes))
    return out


def sweep(prob: Problem) -> None:
    """One JSON line per scaffoldfitter setting and iteration: how ``SF_SETTINGS`` was chosen."""
    from facemorph.io.exformat import read_ex

    for strain in (0.0, 1e-6, 1e-5, 1e-4, 1e-3):
        for curv in (1e-2, 1e-1, 1.0, 10.0):
            s = dict(SF_SETTINGS, strain_penalty=strain, curvature_penalty=curv, iterations=3)
            stem = os.path.join(prob.tmp, f"sweep_{strain:g}_{curv:g}")
            try:
                info = run_scaffoldfitter(prob.model_path, prob.data_path, stem + "_out.exf", s, stem=stem)
            except Exception as exc:  # a setting that fails is a result of the sweep
                print(json.dumps({"sweep": s, "error": repr(exc)}), flush=True)
                continue
            for it in range(1, s["iterations"] + 1):
                m = read_ex(f"{stem}_fit{it}.exf", field="fitted coordinates")
                prob.ensure_group(m)
                print(json.dumps({"sweep": dict(s, iterations=it), "time_s_3_iterations": info["time_s"],
                                  **prob.measure(m)}), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=["box", "shell"], default="box",
                    help="box: the flat scaffoldmaker box; shell: the curved sphere-shell patch with cross derivatives")
    ap.add_argument("--points", type=int, default=None, help="skin points (default: 5000 box, 3000 shell)")
    ap.add_argument("--markers", type=int, default=0,
                    help="shell: this many skin markers in the model and data files (both peers use them)")
    ap.add_argument("--elements", type=int, nargs=3, default=[6, 4, 1])
    ap.add_argument("--amplitude", type=float, default=5.0, help="mm")
    ap.add_argument("--noise", type=float, default=0.2, help="mm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=2, help="timed runs of each scaffoldfitter variant (best is reported)")
    ap.add_argument("--fm-repeat", type=int, default=3,
                    help="facemorph runs before each scaffoldfitter run (best of all is reported)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads for facemorph")
    ap.add_argument("--sweep", action="store_true", help="sweep scaffoldfitter penalties instead (slow)")
    ap.add_argument("--keep", default=None, help="directory for the EX files (default: a temporary one)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="peer_sf_") as scratch:
        if args.case == "box":
            prob = Problem(args.keep or scratch, args.elements, args.points or 5000, args.amplitude, args.noise, args.seed)
        else:
            prob = ShellProblem(args.keep or scratch, args.points or 3000, args.noise, args.seed, markers=args.markers)
        if args.sweep:
            sweep(prob)
            return
        res = compare(prob, repeat=args.repeat, fm_repeat=args.fm_repeat,
                      fm_options=FM_OPTIONS if args.case == "box" else FM_OPTIONS_SHELL)
    import cmlibs.zinc.context
    import scaffoldfitter

    zinc_version = cmlibs.zinc.context.Context("v").getVersionString()
    result = {
        "bench": "peer_scaffoldfitter",
        "machine": f"{platform.node()}, {platform.machine()}, {os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}, "
                   f"torch {torch.__version__} ({torch.get_num_threads()} threads), Zinc {zinc_version}, "
                   f"scaffoldfitter {getattr(scaffoldfitter, '__version__', '?')}",
        "case": args.case,
        "points": len(prob.points),
        "problem": ({"size_mm": SIZE, "elements": args.elements, "amplitude_mm": args.amplitude, "sigma_mm": SIGMA}
                    if args.case == "box" else {"mesh": "scaffoldmaker 3D Sphere Shell 1 patch", "elements": prob.ref.n_elements,
                                                "parameters": prob.ref.n_params, "deformation": "twist_bulge_map"})
                   | {"noise_mm": args.noise, "seed": args.seed, "material_points": sum(N_MATERIAL), "markers": args.markers,
                      "volume_mm3": prob.V0, "truth_data_rms": prob.truth_data_rms},
        **res,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
