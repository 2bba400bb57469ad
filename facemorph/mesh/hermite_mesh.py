"""The :class:`HermiteMesh` class: batched nodal parameters and a shared topology (docs/design.md, "Mesh core")."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import InvertedElementError, MeshError, check_shape
from . import faces as _faces
from . import hermite
from . import matrices as _matrices
from . import state as _state
from .measure import gauss_basis, gauss_dx_dxi, measure
from .parts import FIRST, InvertedReport, Marker, MeshGroup, Tessellation

__all__ = ["HermiteMesh"]


def _as_long(x, device) -> Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=torch.long, device=device)


class HermiteMesh:
    """A batched cubic Hermite / multilinear mesh with a shared topology.

    Args:
        params: ``(..., P, 3)`` global nodal parameters (mm), one row per (node, value label, version).
        basis: per ξ direction ``"hermite"`` or ``"linear"``; ``len(basis)`` is the element dimension
            (2: surface, 3: volume).
        dof_index: ``(E, L, J)`` long, rows of ``params`` feeding element-local DOF ``l`` (node-major,
            ``l = n * n_labels + k``, local node ``n = i₁ + 2 i₂ + 4 i₃``, label ``k = k₁ + 2 k₂ + 4 k₃``).
        dof_coef: ``(E, L, J)`` coefficients (scale factors, signs, 0 for unused terms / ``zero`` labels).
        element_nodes: ``(E, 2**dim)`` node indices of each element's local nodes (topology, faces).
        node_ids: ``(Nn,)`` EX node identifiers; default ``1..Nn``.
        param_node, param_label, param_version: ``(P,)`` node index, label index k (0..7) and version
            (1-based) of every parameter row. Default: 8 labels × 1 version per node, node-major.
        element_ids: ``(E,)`` EX element identifiers; default ``1..E``.
        groups: named :class:`MeshGroup` s.
        markers: named material points.
        datapoints: optional ``(M, 3)`` data point coordinates kept with the mesh (EX ``datapoints``).
        datapoint_ids: their identifiers.

    Raises:
        MeshError: inconsistent shapes or indices out of range.

    Example:
        >>> from facemorph.mesh.builders import box_mesh
        >>> m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0))
        >>> float(m.volume())
        2.0
    """

    def __init__(
        self,
        params: Tensor,
        basis: Sequence[str],
        dof_index,
        dof_coef,
        element_nodes,
        node_ids=None,
        param_node=None,
        param_label=None,
        param_version=None,
        element_ids=None,
        groups: dict[str, MeshGroup] | None = None,
        markers: Sequence[Marker] | None = None,
        datapoints=None,
        datapoint_ids=None,
    ) -> None:
        if not isinstance(params, Tensor):
            params = torch.as_tensor(np.asarray(params), dtype=torch.float64)
        check_shape("params", params, (..., "P", 3))
        self.basis = tuple(basis)
        for k in self.basis:
            if k not in hermite.BASIS_KINDS:
                raise MeshError(f"unknown basis kind {k!r}; expected one of {sorted(hermite.BASIS_KINDS)}")
        if len(self.basis) not in (1, 2, 3):
            raise MeshError(f"element dimension must be 1, 2 or 3, got {len(self.basis)}")
        dev = params.device
        self.params = params
        self.dof_index = _as_long(dof_index, dev)
        self.dof_coef = torch.as_tensor(
            dof_coef if isinstance(dof_coef, Tensor) else np.asarray(dof_coef), dtype=params.dtype, device=dev
        )
        if self.dof_index.dim() == 2:
            self.dof_index = self.dof_index[..., None]
            self.dof_coef = self.dof_coef[..., None]
        E, L = self.dof_index.shape[:2]
        if self.dof_coef.shape != self.dof_index.shape:
            raise MeshError(f"dof_coef shape {tuple(self.dof_coef.shape)} != dof_index {tuple(self.dof_index.shape)}")
        if L != self.n_local:
            raise MeshError(f"basis {self.basis} has {self.n_local} local DOFs, dof_index has {L}")
        P = params.shape[-2]
        if E and (int(self.dof_index.min()) < 0 or int(self.dof_index.max()) >= P):
            raise MeshError(f"dof_index out of range [0, {P})")
        self.element_nodes = np.asarray(element_nodes, dtype=np.int64).reshape(E, 2 ** self.dim)
        n_nodes = int(self.element_nodes.max()) + 1 if E else 0
        self.node_ids = np.arange(1, n_nodes + 1, dtype=np.int64) if node_ids is None else np.asarray(node_ids, np.int64)
        if E and self.element_nodes.max() >= len(self.node_ids):
            raise MeshError("element_nodes refers to nodes beyond node_ids")
        if param_node is None:
            nl = len(hermite.label_multi_indices(self.basis))
            param_node = np.repeat(np.arange(P // nl), nl)
            param_label = np.tile([hermite.label_index(m) for m in hermite.label_multi_indices(self.basis)], P // nl)
        self.param_node = np.asarray(param_node, dtype=np.int64)
        self.param_label = np.asarray(param_label, dtype=np.int64)
        self.param_version = (
            np.ones(P, dtype=np.int64) if param_version is None else np.asarray(param_version, dtype=np.int64)
        )
        for name, arr in (("param_node", self.param_node), ("param_label", self.param_label), ("param_version", self.param_version)):
            check_shape(name, arr, (P,))
        self.element_ids = np.arange(1, E + 1, dtype=np.int64) if element_ids is None else np.asarray(element_ids, np.int64)
        check_shape("element_ids", self.element_ids, (E,))
        self.groups: dict[str, MeshGroup] = dict(groups or {})
        self.markers: list[Marker] = list(markers or [])
        self.datapoints = None if datapoints is None else np.asarray(datapoints, dtype=np.float64).reshape(-1, 3)
        self.datapoint_ids = (
            None
            if self.datapoints is None
            else (np.arange(1, len(self.datapoints) + 1) if datapoint_ids is None else np.asarray(datapoint_ids, np.int64))
        )

    # ------------------------------------------------------------------ structure
    @property
    def dim(self) -> int:
        """Element dimension (number of ξ directions)."""
        return len(self.basis)

    @property
    def n_labels(self) -> int:
        """Value labels per local node of the basis (8 tricubic, 4 bicubic, 1 multilinear)."""
        return len(hermite.label_multi_indices(self.basis))

    @property
    def n_local(self) -> int:
        """Element-local DOFs per coordinate: ``2**dim * n_labels``."""
        return 2**self.dim * self.n_labels

    @property
    def n_elements(self) -> int:
        return int(self.dof_index.shape[0])

    @property
    def n_nodes(self) -> int:
        return len(self.node_ids)

    @property
    def n_params(self) -> int:
        return int(self.params.shape[-2])

    @property
    def batch_shape(self) -> torch.Size:
        return self.params.shape[:-2]

    @property
    def dtype(self) -> torch.dtype:
        return self.params.dtype

    @property
    def device(self) -> torch.device:
        return self.params.device

    def basis_name(self) -> str:
        """The EX basis description, e.g. ``c.Hermite*c.Hermite*c.Hermite``."""
        return "*".join(hermite.BASIS_KINDS[k] for k in self.basis)

    def with_params(self, params: Tensor) -> HermiteMesh:
        """Same topology, new parameters ``(..., P, 3)`` (cheap: topology arrays are shared, not copied)."""
        check_shape("params", params, (..., self.n_params, 3))
        new = object.__new__(HermiteMesh)
        new.__dict__.update(self.__dict__)
        new.params = params
        if params.dtype != self.dof_coef.dtype or params.device != self.dof_coef.device:
            new.dof_coef = self.dof_coef.to(dtype=params.dtype, device=params.device)
            new.dof_index = self.dof_index.to(device=params.device)
        new.groups = dict(self.groups)
        new.markers = list(self.markers)
        return new

    def to(self, *args, **kwargs) -> HermiteMesh:
        """The mesh on another device and/or in another floating dtype, in every form
        :meth:`torch.Tensor.to` takes: ``mesh.to("cuda")``, ``mesh.to(torch.float32)``,
        ``mesh.to("cpu", torch.float64)``, ``mesh.to(device=..., dtype=...)``, ``mesh.to(other_tensor)``.

        Raises:
            FacemorphError: CUDA (or another device) asked for where it is not available, or a dtype that is not
                floating point.
        """
        from ..errors import FacemorphError

        probe = torch.empty(0, dtype=self.dtype)  # Tensor.to's parsing, on an empty CPU tensor
        dev = kwargs.get("device")
        for a in args:
            if isinstance(a, (str, torch.device)):
                dev = a
            elif isinstance(a, Tensor):
                dev = a.device
        if dev is not None:
            d = torch.device(dev)
            if d.type == "cuda" and not torch.cuda.is_available():
                raise FacemorphError(f"mesh.to({str(dev)!r}): CUDA is not available in this torch build or machine "
                                     f"(torch {torch.__version__}); use 'cpu'")
            if d.type not in ("cpu", "cuda", "meta") and not getattr(torch, d.type, None):
                raise FacemorphError(f"mesh.to({str(dev)!r}): unknown device type")
        try:
            # the caller's arguments passed on as they came (torch's overloads decide what they mean)
            probe_args: list[Any] = [a if not isinstance(a, Tensor) else torch.empty(0, dtype=a.dtype) for a in args]
            target = probe.to(*probe_args, **{k: v for k, v in kwargs.items() if k != "device"})
        except (TypeError, RuntimeError) as exc:
            raise FacemorphError(f"mesh.to: {exc}") from None
        if not target.dtype.is_floating_point:
            raise FacemorphError(f"mesh.to: the parameters must stay floating point, got {target.dtype}")
        return self.with_params(self.params.to(device=dev if dev is not None else self.device, dtype=target.dtype))

    def float(self) -> HermiteMesh:
        """The mesh in float32 (same device)."""
        return self.to(torch.float32)

    def double(self) -> HermiteMesh:
        """The mesh in float64 (same device)."""
        return self.to(torch.float64)

    def cpu(self) -> HermiteMesh:
        return self.to("cpu")

    def cuda(self, device: int | str | None = None) -> HermiteMesh:
        """The mesh on a CUDA device (a clear :class:`FacemorphError` where there is none)."""
        return self.to("cuda" if device is None else (f"cuda:{device}" if isinstance(device, int) else device))

    def detach(self) -> HermiteMesh:
        """The same mesh with parameters detached from any autograd graph (shared storage)."""
        return self.with_params(self.params.detach())

    def clone(self) -> HermiteMesh:
        """An independent copy: parameters cloned, groups and markers copied."""
        new = self.with_params(self.params.clone())
        new.groups = {k: MeshGroup(g.elements.copy(), g.faces.copy(), g.nodes.copy()) for k, g in self.groups.items()}
        new.markers = [Marker(m.name, int(m.element), np.asarray(m.xi).copy()) for m in self.markers]
        return new

    def state_dict(self) -> dict:
        """Everything the mesh is, as tensors, strings and numbers only: what ``torch.save`` stores and
        ``torch.load(..., weights_only=True)`` reads back (:meth:`from_state_dict`)."""
        return _state.state_dict(self)

    @classmethod
    def from_state_dict(cls, state: dict) -> HermiteMesh:
        """The mesh of :meth:`state_dict`."""
        return _state.from_state_dict(cls, state)

    def __reduce_ex__(self, protocol):
        # Pickled (torch.save) as its state dict and a registered safe rebuild function, so that
        # torch.load(..., weights_only=True), torch's default, reads it back.
        return (_mesh_from_state, (self.state_dict(),))

    def same_topology(self, other: HermiteMesh) -> bool:
        """Whether ``other`` has the same basis, element DOF map and element nodes."""
        return (
            self.basis == other.basis
            and self.dof_index.shape == other.dof_index.shape
            and self.n_params == other.n_params
            and bool(torch.equal(self.dof_index.cpu(), other.dof_index.cpu()))
            and bool(torch.allclose(self.dof_coef.cpu().double(), other.dof_coef.cpu().double()))
            and np.array_equal(self.element_nodes, other.element_nodes)
        )

    def check_same_topology(self, other: HermiteMesh, what: str = "meshes") -> None:
        """Raise :class:`MeshError` unless ``other`` has the same topology."""
        if not self.same_topology(other):
            raise MeshError(
                f"{what} have different topology: {self.n_elements} elements/{self.n_params} parameters "
                f"({self.basis_name()}) vs {other.n_elements}/{other.n_params} ({other.basis_name()})"
            )

    def param_rows(self, node_ids=None, labels: Iterable[int] | None = None) -> np.ndarray:
        """Rows of ``params`` for the given EX node identifiers and/or label indices (all versions)."""
        mask = np.ones(self.n_params, dtype=bool)
        if node_ids is not None:
            idx = np.searchsorted(self.node_ids, np.asarray(node_ids))
            sorter = np.argsort(self.node_ids)
            idx = sorter[np.searchsorted(self.node_ids, np.asarray(node_ids), sorter=sorter)]
            mask &= np.isin(self.param_node, idx)
        if labels is not None:
            mask &= np.isin(self.param_label, np.asarray(list(labels)))
        return np.nonzero(mask)[0]

    def element_index(self, element_ids) -> np.ndarray:
        """Positions of EX element identifiers; raises :class:`MeshError` for unknown ones."""
        ids = np.asarray(element_ids, dtype=np.int64)
        sorter = np.argsort(self.element_ids)
        pos = np.searchsorted(self.element_ids, ids, sorter=sorter).clip(0, len(ids) and self.n_elements - 1)
        idx = sorter[pos] if self.n_elements else pos
        bad = ids[self.element_ids[idx] != ids] if self.n_elements else ids
        if len(bad):
            raise MeshError(f"unknown element identifiers: {bad[:10].tolist()}")
        return idx

    # ------------------------------------------------------------------ DOF map
    def element_dofs(self, params: Tensor | None = None, dofs: Tensor | None = None) -> Tensor:
        """Element-local DOFs ``(..., E, L, 3)`` from the DOF map; with ``dofs`` only those local DOFs
        ``(..., E, len(dofs), 3)`` (e.g. :meth:`live_dofs`)."""
        u = self.params if params is None else params
        idx, coef = self.dof_map(dofs)
        # index_select (backward: index_add) is much faster than advanced indexing under autograd.
        g = u.index_select(-2, idx.reshape(-1)).reshape(*u.shape[:-2], *idx.shape, 3)
        if idx.shape[-1] == 1:
            return g[..., 0, :] * coef
        return (g * coef[..., None]).sum(-2)

    def dof_map(self, dofs: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``dof_index``, ``dof_coef`` ``(E, L, J)``, or their rows for the local DOFs ``dofs``."""
        if dofs is None:
            return self.dof_index, self.dof_coef
        return self.dof_index.index_select(1, dofs), self.dof_coef.index_select(1, dofs)

    def live_dofs(self) -> Tensor | None:
        """Indices of the local DOFs that some element maps to a parameter ``(L',)``, or ``None`` when all
        are. A mesh without cross derivatives (as scaffoldmaker's) has half its tricubic local DOFs identically
        zero: forms restricted to the live ones (``dofs=`` in :mod:`facemorph.fit.objective`) cost 2–4× less."""
        live = (self.dof_coef != 0).any(-1).any(0)  # (L,)
        if bool(live.all()):
            return None
        return torch.nonzero(live).reshape(-1)

    def dof_matrix(self) -> Tensor:
        """The element DOF map as one sparse COO matrix ``(E*L, P)``: ``X_e.reshape(-1, 3) = M @ u``."""
        return _matrices.dof_matrix(self)

    def basis_matrix(
        self,
        elements: Tensor,
        xi: Tensor,
        derivs: Sequence[Sequence[int]] | None = None,
        layout: torch.layout = torch.sparse_csr,
        chunk: int = 1 << 16,
    ) -> Tensor:
        """The fixed linear map from parameters to values at material points: A = (basis rows) × (DOF map).

        Args:
            elements: ``(N,)`` element indices; xi: ``(N, dim)``.
            derivs: multi-indices; rows are point-major ``n * M + m`` (default: values only, ``M = 1``).
            layout: ``torch.sparse_csr`` (default) or ``torch.sparse_coo``.

        Returns:
            sparse ``(N * M, P)``; ``A @ params`` (params ``(P, 3)``) equals ``evaluate(...).reshape(-1, 3)``.
            Build it once for fixed points (projections, Gauss points) and reuse it.
        """
        return _matrices.basis_matrix(self, elements, xi, derivs, layout, chunk)

    # ------------------------------------------------------------------ evaluation
    def check_points(self, elements: Tensor, xi: Tensor) -> tuple[Tensor, Tensor]:
        """Material points ``(elements (..., N), xi (..., N, dim))`` checked and converted: long indices in
        range, ξ in the mesh's dtype and device.

        Raises:
            MeshError: non-integer or out-of-range elements, or shapes that do not match.
        """
        elements = torch.as_tensor(elements, device=self.device)
        if elements.dtype not in (torch.int32, torch.int64):
            raise MeshError(f"element indices must be integers, got {elements.dtype}")
        xi = torch.as_tensor(xi, dtype=self.dtype, device=self.device)
        if xi.shape[-1] != self.dim or xi.shape[:-1] != elements.shape:
            raise MeshError(
                f"xi must have shape (*, N, {self.dim}) matching elements (*, N); got xi {tuple(xi.shape)}, "
                f"elements {tuple(elements.shape)}"
            )
        # The range check reads the indices back (a device sync): skipped while torch.compile traces, where
        # it would break the graph (a compiled caller checks its inputs once, outside).
        if not torch.compiler.is_compiling() and elements.numel() and (
                int(elements.min()) < 0 or int(elements.max()) >= self.n_elements):
            raise MeshError(f"element indices out of range [0, {self.n_elements})")
        return elements.long(), xi

    def evaluate(
        self,
        elements: Tensor,
        xi: Tensor,
        derivs: Sequence[Sequence[int]] | None = None,
        params: Tensor | None = None,
        chunk: int = 1 << 16,
    ) -> Tensor:
        """Evaluate x or its ξ-derivatives at material points.

        Args:
            elements: ``(N,)`` element indices shared by the batch, or ``(..., N)`` matching the batch shape.
            xi: ``(N, dim)`` or ``(..., N, dim)`` local coordinates.
            derivs: ξ-derivative multi-indices; ``None`` gives positions only and drops the ``M`` axis.
            params: optional parameters ``(..., P, 3)`` to use instead of ``self.params``.
            chunk: points per chunk (bounds memory; autograd works across chunks).

        Returns:
            ``(..., N, M, 3)`` (or ``(..., N, 3)`` when ``derivs`` is None).
        """
        elements, xi = self.check_points(elements, xi)
        u = self.params if params is None else params
        squeeze = derivs is None
        derivs = [(0,) * self.dim] if derivs is None else [tuple(a) for a in derivs]
        X = self.element_dofs(u)  # (..., E, L, 3)
        batch = X.shape[:-3]
        shared = elements.dim() == 1
        if shared:
            # Fold batch and coordinates together: one batched matmul for all subjects.
            Xf = X.movedim(-3, 0).movedim(-2, 1).reshape(self.n_elements, self.n_local, -1)  # (E, L, B*3)
            outs = []
            for s in range(0, max(len(elements), 1), chunk):
                e, x = elements[s : s + chunk], xi[s : s + chunk]
                B = hermite.tensor_basis(self.basis, x, derivs)  # (n, M, L)
                outs.append(torch.bmm(B, Xf.index_select(0, e)))  # (n, M, B*3); index_select: fast backward
            out = torch.cat(outs, 0) if outs else Xf.new_zeros(0, len(derivs), Xf.shape[-1])
            out = out.reshape(len(elements), len(derivs), -1, 3).permute(2, 0, 1, 3)
            out = out.reshape(*batch, len(elements), len(derivs), 3)
        else:
            if elements.shape[:-1] != batch:
                raise MeshError(f"batched elements {tuple(elements.shape)} do not match batch {tuple(batch)}")
            Xb = X.reshape(-1, self.n_elements, self.n_local, 3)
            eb = elements.reshape(Xb.shape[0], -1)
            xb = xi.reshape(Xb.shape[0], -1, self.dim)
            bidx = torch.arange(Xb.shape[0], device=self.device)[:, None]
            outs = []
            for s in range(0, max(eb.shape[1], 1), chunk):
                B = hermite.tensor_basis(self.basis, xb[:, s : s + chunk], derivs)  # (b, n, M, L)
                outs.append(torch.einsum("bnml,bnlc->bnmc", B, Xb[bidx, eb[:, s : s + chunk]]))
            out = torch.cat(outs, 1).reshape(*batch, elements.shape[-1], len(derivs), 3)
        return out[..., 0, :] if squeeze else out

    def dx_dxi(self, elements: Tensor, xi: Tensor, params: Tensor | None = None) -> Tensor:
        """∂x/∂ξ as ``(..., N, 3, dim)`` (column i is ∂x/∂ξ_i)."""
        return self.evaluate(elements, xi, FIRST[self.dim], params=params).transpose(-1, -2)

    def jacobian(self, elements: Tensor, xi: Tensor, params: Tensor | None = None) -> Tensor:
        """det(∂x/∂ξ) ``(..., N)`` for a volume mesh (for a surface mesh: the area element ‖x,₁ × x,₂‖)."""
        return measure(self.dx_dxi(elements, xi, params))

    def deformation_gradient(self, reference: HermiteMesh, elements: Tensor, xi: Tensor) -> Tensor:
        """F = (∂x/∂ξ)(∂X/∂ξ)⁻¹ ``(..., N, 3, 3)`` of this mesh against ``reference`` (same topology)."""
        if self.dim != 3:
            raise MeshError("the deformation gradient needs a volume (3-D) mesh")
        self.check_same_topology(reference)
        dX = reference.dx_dxi(elements, xi)
        dx = self.dx_dxi(elements, xi)
        return torch.linalg.solve(dX.transpose(-1, -2), dx.transpose(-1, -2)).transpose(-1, -2)

    # ------------------------------------------------------------------ integrals
    def gauss_first(self, order: int, dofs: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """First-derivative basis ``(G, d, L)`` at the ``order``-point Gauss points (its ``dofs`` columns only,
        if given) and the weights ``(G,)``: built once per basis, order, dtype and device."""
        dB, w = gauss_basis(self.basis, order, self.dtype, str(self.device))
        return (dB if dofs is None else dB.index_select(-1, dofs)), w

    def element_volumes(self, order: int = 5, params: Tensor | None = None) -> Tensor:
        """∫ det(∂x/∂ξ) dξ per element ``(..., E)`` by a tensor Gauss rule (exact for tricubic at order 5).

        For a surface mesh this is the element area.
        """
        dB, w = self.gauss_first(order)  # (G, d, L), (G,)
        return (measure(gauss_dx_dxi(dB, self.element_dofs(params))) * w).sum(-1)

    def volume(self, order: int = 5, params: Tensor | None = None) -> Tensor:
        """Total volume ``(...)`` in mm³ (area in mm² for a surface mesh)."""
        return self.element_volumes(order, params).sum(-1)

    def sample_grid(self, n: int = 6, include_boundary: bool = False) -> Tensor:
        """A tensor grid of ξ sample points ``(n**dim, dim)``: cell centres, or with the boundary included."""
        t = (
            torch.linspace(0, 1, n, dtype=self.dtype, device=self.device)
            if include_boundary
            else (torch.arange(n, dtype=self.dtype, device=self.device) + 0.5) / n
        )
        g = torch.meshgrid(*([t] * self.dim), indexing="ij")
        return torch.stack([x.permute(*reversed(range(self.dim))).reshape(-1) for x in g], -1)

    def min_jacobians(self, n: int = 6, params: Tensor | None = None) -> Tensor:
        """Minimum sampled det J per element ``(..., E)`` over an ``n``-per-direction grid of cell centres.

        Cell centres avoid the element boundary on purpose: a collapsed apex element (scaffoldmaker's sphere
        shell) has det J = 0 on its collapsed edge and is not inverted.
        """
        xi = self.sample_grid(n)
        G = xi.shape[0]
        dB = hermite.tensor_basis(self.basis, xi, FIRST[self.dim])  # (G, d, L)
        X = self.element_dofs(params)
        return measure(gauss_dx_dxi(dB, X)).amin(-1) if G else X.new_zeros(X.shape[:-2])

    def inverted_elements(self, n: int = 6, params: Tensor | None = None) -> InvertedReport:
        """Elements with det J <= 0 at any of ``n**3`` sample points (any subject of a batch)."""
        mj = self.min_jacobians(n, params).detach()
        mj_all = mj.reshape(-1, self.n_elements).amin(0).cpu().numpy() if mj.numel() else np.zeros(0)
        bad = np.nonzero(mj_all <= 0)[0]
        return InvertedReport(bad, self.element_ids[bad], mj_all)

    def check_inverted(self, n: int = 6, params: Tensor | None = None) -> None:
        """Raise :class:`InvertedElementError` naming every inverted element."""
        if self.dim != 3:
            return
        rep = self.inverted_elements(n, params)
        if len(rep.elements):
            ids = rep.element_ids.tolist()
            raise InvertedElementError(
                f"{len(ids)} inverted element(s) (det J <= 0), identifiers {ids[:20]}"
                f"{' ...' if len(ids) > 20 else ''}; minimum det J {rep.min_jacobian.min():.6g}",
                elements=ids,
            )

    # ------------------------------------------------------------------ faces
    def face_nodes(self, face: int) -> np.ndarray:
        """Local node numbers (0-based) on hex face ``face`` (1..6), in face order (u fastest)."""
        d, v = divmod(face - 1, 2)
        return np.array([n for n in range(8) if (n >> d) & 1 == v])

    def external_faces(self) -> np.ndarray:
        """Faces used by exactly one element: ``(F, 2)`` rows ``(element index, face number)``.

        Faces are matched by their corner nodes; faces collapsed to an edge or a point (fewer than three
        distinct corner nodes) are never external.
        """
        return _faces.external_faces(self)

    def faces_of(self, group: str | None = None) -> np.ndarray:
        """Faces of a named group, or the external faces when ``group`` is None."""
        return _faces.faces_of(self, group)

    def face_points(self, faces: np.ndarray, uv: Tensor) -> tuple[Tensor, Tensor]:
        """Element indices ``(F*n,)`` and ξ ``(F*n, dim)`` of face coordinates ``uv`` ``(n, 2)`` on each face."""
        return _faces.face_points(self, faces, uv)

    def tessellate(self, group: str | None = None, resolution: int = 4, faces: np.ndarray | None = None) -> Tessellation:
        """Triangulate faces (a group's, the given ones, or the external faces) on a ``resolution`` grid.

        Returns a :class:`Tessellation`: vertices ``(..., V, 3)``, triangles ``(T, 3)``, and for every vertex
        its element index, face number and ξ. Vertices are per face (not merged across faces).
        """
        return _faces.tessellate(self, group, resolution, faces)

    def describe(self) -> dict:
        """A summary dictionary (what ``facemorph info --json`` prints)."""
        return _state.describe(self)

    def __repr__(self) -> str:
        return (
            f"HermiteMesh({self.n_elements} elements, {self.n_nodes} nodes, {self.n_params} parameters, "
            f"{self.basis_name()}, batch {tuple(self.batch_shape)}, groups {sorted(self.groups)})"
        )


def _mesh_from_state(state: dict) -> HermiteMesh:
    """Unpickling hook of :class:`HermiteMesh` (a safe global for ``torch.load(weights_only=True)``)."""
    return HermiteMesh.from_state_dict(state)


# Pickled under the name it had before mesh.py became a package, so that checkpoints written before and after
# read back alike (torch.load(weights_only=True) allows it by that name; facemorph.mesh re-exports it).
_mesh_from_state.__module__ = "facemorph.mesh"
torch.serialization.add_safe_globals([_mesh_from_state])
