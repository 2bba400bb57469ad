"""Validation cases that need peers (cmlibs-zinc, scaffoldmaker): shared by the bench scripts and the tests.

``sphere_shell_patch`` writes a patch of scaffoldmaker's ``3D Sphere Shell 1`` (tricubic Hermite *with*
cross derivatives, several elements through the wall), cut out and written by Zinc, with face groups
``skin`` (outer wall, ξ₃ = 1) and ``deep`` (ξ₃ = 0). ``shell_case`` puts a known isochoric deformation on
it (:func:`facemorph.mesh.synthetic.twist_bulge_map`: as much tangential skin motion as normal motion) and samples
a noisy scan of the deformed skin that covers exactly the model's skin.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

SHELL = {"radius": 100.0, "thickness": 15.0, "around": 24, "up": 12, "wall": 2, "patch": (6, 4)}


def sphere_shell_patch(path, radius: float = SHELL["radius"], thickness: float = SHELL["thickness"],
                       around: int = SHELL["around"], up: int = SHELL["up"], wall: int = SHELL["wall"],
                       patch: tuple[int, int] = SHELL["patch"], cross: bool = True) -> Path:
    """Write a ``patch[0]`` × ``patch[1]`` × ``wall`` element patch of scaffoldmaker's sphere shell (outer
    radius ``radius`` mm, wall ``thickness`` mm, centred on the +y direction at the equator) as EX by Zinc,
    with faces and the face groups ``skin`` (exterior ξ₃ = 1) and ``deep`` (exterior ξ₃ = 0)."""
    from cmlibs.zinc.context import Context
    from cmlibs.zinc.element import Element
    from cmlibs.zinc.field import Field, FieldGroup
    from cmlibs.zinc.result import RESULT_OK
    from scaffoldmaker.meshtypes.meshtype_3d_sphereshell1 import MeshType_3d_sphereshell1 as T
    from scaffoldmaker.scaffoldpackage import ScaffoldPackage

    from facemorph.io.exformat import read_ex

    path = Path(path)
    ctx = Context("shell")
    region = ctx.getDefaultRegion()
    o = T.getDefaultOptions()
    o.update({"Number of elements around": around, "Number of elements up": up, "Number of elements through wall": wall,
              "Use cross derivatives": cross, "Wall thickness": thickness / (2 * radius)})
    ScaffoldPackage(T, {"scaffoldSettings": o, "scale": [2 * radius] * 3}).generate(region, applyTransformation=True)
    full = path.with_name(path.stem + "_full.exf")
    region.writeFile(str(full))
    m = read_ex(full)
    full.unlink()
    # Element centroids' directions: keep the patch around azimuth 90° (+y) at the equator.
    with torch.no_grad():
        c = m.evaluate(torch.arange(m.n_elements), torch.full((m.n_elements, 3), 0.5, dtype=torch.float64)).numpy()
    az = np.degrees(np.arctan2(c[:, 1], c[:, 0]))
    el = np.degrees(np.arcsin(c[:, 2] / np.linalg.norm(c, axis=1)))
    da, du = 360.0 / around, 180.0 / up
    keep = (np.abs(az - 90.0) < patch[0] * da / 2) & (np.abs(el) < patch[1] * du / 2)
    ids = m.element_ids[keep]
    if len(ids) != patch[0] * patch[1] * wall:
        raise RuntimeError(f"patch has {len(ids)} elements, expected {patch[0] * patch[1] * wall}")
    fm = region.getFieldmodule()
    fm.beginChange()
    mesh3d = fm.findMeshByDimension(3)
    keepg = fm.createFieldGroup()
    keepg.setSubelementHandlingMode(FieldGroup.SUBELEMENT_HANDLING_MODE_FULL)
    mg = keepg.createMeshGroup(mesh3d)
    for i in ids:
        mg.addElement(mesh3d.findElementByIdentifier(int(i)))
    notkeep = fm.createFieldNot(keepg)
    for dim in (3, 2, 1):  # scaffoldmaker defined the faces and lines: those of other elements go too
        fm.findMeshByDimension(dim).destroyElementsConditional(notkeep)
    fm.endChange()  # the elements go now; then their nodes are no longer in use
    fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_NODES).destroyNodesConditional(notkeep)
    del mg, keepg, notkeep
    fm.beginChange()
    fm.defineAllFaces()
    for name, face in (("skin", Element.FACE_TYPE_XI3_1), ("deep", Element.FACE_TYPE_XI3_0)):
        g = fm.createFieldGroup()
        g.setName(name)
        g.setManaged(True)
        g.setSubelementHandlingMode(FieldGroup.SUBELEMENT_HANDLING_MODE_FULL)
        faces = g.createMeshGroup(fm.findMeshByDimension(2))
        faces.addElementsConditional(fm.createFieldAnd(fm.createFieldIsOnFace(face), fm.createFieldIsExterior()))
        if faces.getSize() != patch[0] * patch[1]:
            raise RuntimeError(f"group {name} has {faces.getSize()} faces, expected {patch[0] * patch[1]}")
    fm.endChange()
    path.parent.mkdir(parents=True, exist_ok=True)
    if region.writeFile(str(path)) != RESULT_OK:
        raise RuntimeError(f"Zinc could not write {path}")
    return path


def sphere_shell_mesh(**patch):
    """:func:`sphere_shell_patch` (its keyword arguments) read back as a mesh, through a temporary EX file."""
    import tempfile

    from facemorph.io.exformat import read_ex

    with tempfile.TemporaryDirectory() as d:
        return read_ex(sphere_shell_patch(Path(d) / "shell.exf", **patch))


@dataclass
class ShellCase:
    """A reference mesh, a noisy scan of its known deformation ``phi``, material points and the noise floor."""

    mesh: object  # HermiteMesh (the reference)
    phi: object
    points: Tensor  # (N, 3) noisy skin points
    material: tuple[Tensor, Tensor]  # (elements, xi): material points in the volume and on the skin
    skin: slice  # which of them are on the skin
    noise: float
    noise_floor: float  # RMS distance of the points to the true deformed skin: a data RMS below it fits noise
    group: str = "skin"

    def material_truth(self) -> Tensor:
        with torch.no_grad():
            return self.phi(self.mesh.evaluate(*self.material))

    def material_rms(self, mesh) -> dict:
        with torch.no_grad():
            err = (mesh.evaluate(*self.material) - self.material_truth()).norm(dim=-1)
        return {"material_rms": float(err.pow(2).mean().sqrt()),
                "material_rms_skin": float(err[self.skin].pow(2).mean().sqrt()),
                "material_rms_interior": float(err[: self.skin.start].pow(2).mean().sqrt())}


def shell_case(mesh, n_points: int = 3000, noise: float = 0.2, seed: int = 0, n_material=(2000, 500),
               phi=None, group: str = "skin") -> ShellCase:
    """Noisy points area-uniform on the deformed skin of ``mesh`` (they cover exactly the model's skin), and
    material points (``n_material``: in the volume, on the skin) whose truth is ``phi`` (default
    :func:`facemorph.mesh.synthetic.twist_bulge_map`)."""
    from facemorph.mesh.synthetic import sample_surface, twist_bulge_map

    phi = twist_bulge_map() if phi is None else phi
    g = torch.Generator().manual_seed(seed)
    pts, _, _ = sample_surface(mesh, group, n_points, phi, generator=g)
    pts = pts + noise * torch.randn(pts.shape, dtype=pts.dtype, generator=g)
    nv, ns = n_material
    me = torch.randint(0, mesh.n_elements, (nv,), generator=g)
    mxi = torch.rand(nv, 3, dtype=mesh.dtype, generator=g)
    _, se, sxi = sample_surface(mesh, group, ns, None, generator=g)
    floor = float(true_surface_distance(mesh, group, phi, pts).pow(2).mean().sqrt())
    return ShellCase(mesh, phi, pts, (torch.cat([me, se]), torch.cat([mxi, sxi])), slice(nv, nv + ns), noise, floor,
                     group)


def true_surface_distance(mesh, group: str, phi, points: Tensor, resolution: int = 32, newton: int = 8) -> Tensor:
    """Distance ``(N,)`` of ``points`` to the exact deformed surface ``phi(group)``: the closest point of a fine
    triangulation (trimesh), refined by Gauss–Newton in the face's (u, v) on ``phi ∘ x`` (clamped to the face)."""
    import trimesh

    t = mesh.tessellate(group, resolution)
    with torch.no_grad():
        V = phi(t.vertices.detach())
    tm = trimesh.Trimesh(V.numpy(), t.triangles, process=False)
    closest, dist, tri = trimesh.proximity.closest_point(tm, points.numpy())
    bary = trimesh.triangles.points_to_barycentric(tm.triangles[tri], closest)
    vid = torch.as_tensor(t.triangles[tri])
    xi = (t.xi[vid] * torch.as_tensor(bary)[..., None]).sum(1)
    el = t.elements[vid[:, 0]]
    face = t.faces[vid[:, 0]]
    fixed = (face - 1) // 2  # the ξ direction the face holds fixed
    free = torch.stack([torch.tensor([i for i in range(3) if i != int(f)]) for f in range(3)])[fixed]  # (N, 2)
    p = points.to(xi)

    def x_of(xi_):
        return phi(mesh.evaluate(el, xi_))

    for _ in range(newton):
        xi_req = xi.detach().requires_grad_(True)
        x = x_of(xi_req)
        r = x - p
        cols = []
        for k in range(3):
            (gk,) = torch.autograd.grad(x[:, k].sum(), xi_req, retain_graph=k < 2)
            cols.append(gk)
        Jx = torch.stack(cols, 1)  # (N, 3, 3): ∂x_k/∂ξ_j
        Jf = Jx.gather(2, free[:, None, :].expand(-1, 3, 2))  # (N, 3, 2)
        JtJ = Jf.transpose(1, 2) @ Jf
        step = torch.linalg.solve(JtJ, -(Jf.transpose(1, 2) @ r.detach()[..., None]))[..., 0]
        xi = xi.detach().clone()
        xi.scatter_add_(1, free, step)
        xi = xi.clamp(0, 1)
    with torch.no_grad():
        d = (x_of(xi) - p).norm(dim=-1)
    return torch.minimum(d, torch.as_tensor(dist, dtype=d.dtype))
