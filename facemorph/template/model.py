"""A built face model: host, muscles and landmarks, and its folder on disk."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..mesh import HermiteMesh, Marker
from .chart import FaceChart
from .errors import TemplateError

__all__ = ["FaceModel", "jsonable"]

_NAME_OK = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass
class FaceModel:
    """A face model: host continuum, embedded muscles and landmarks.

    Attributes:
        host: the tricubic Hermite continuum, groups ``skin`` (faces ξ₃ = 1) and ``deep`` (ξ₃ = 0), with the
            landmarks as markers.
        muscles: name -> tricubic Hermite muscle mesh (inside the host).
        landmarks: name -> material point ``(element index, ξ (3,))`` of the host.
        chart: the map the host was built from (None for a model read without one).
        info: what the builder measured (fit residuals, volume, depth range, where the frame came from, ...).
    """

    host: HermiteMesh
    muscles: dict[str, HermiteMesh]
    landmarks: dict[str, tuple[int, np.ndarray]]
    chart: FaceChart | None = None
    info: dict = field(default_factory=dict)

    def landmark_positions(self) -> dict[str, np.ndarray]:
        """Positions ``{name: (3,)}`` (mm) of the landmarks on the host."""
        if not self.landmarks:
            return {}
        names = list(self.landmarks)
        el = torch.as_tensor([int(self.landmarks[n][0]) for n in names], device=self.host.device)
        xi = torch.as_tensor(np.stack([self.landmarks[n][1] for n in names]), dtype=self.host.dtype, device=self.host.device)
        with torch.no_grad():
            x = self.host.evaluate(el, xi).detach().cpu().double().numpy()
        return {n: x[i] for i, n in enumerate(names)}

    def embed(self, **kw):
        """:func:`facemorph.hostmesh.embed_many` of the muscles in the host (``outside="error"`` by default)."""
        from ..hostmesh import embed_many

        kw.setdefault("outside", "error")
        return embed_many(self.host, self.muscles, **kw)

    def summary(self) -> dict:
        """Sizes and measures: host elements/volume, each muscle's elements, volume and length."""
        with torch.no_grad():
            out = {
                "host": {"elements": self.host.n_elements, "nodes": self.host.n_nodes,
                         "volume_mm3": float(self.host.volume()), "groups": sorted(self.host.groups)},
                "muscles": {n: {"elements": m.n_elements, "volume_mm3": float(m.volume()),
                                "length_mm": self.info.get("muscle_length_mm", {}).get(n)}
                            for n, m in self.muscles.items()},
                "landmarks": sorted(self.landmarks),
            }
        out.update({k: v for k, v in self.info.items() if k in ("fit_rms_mm", "fit_max_mm", "depth_mm", "frame_from")})
        return out

    # ---------------------------------------------------------------- files
    def write(self, folder: str | Path) -> Path:
        """Write the model into ``folder``: ``host.exf`` (landmarks as markers), ``muscles/<name>.exf``,
        ``landmarks.csv`` (name,x,y,z), ``landmarks_material.csv`` (name,element_id,xi1,xi2,xi3) and
        ``model.json`` (the manifest: muscle names, chart, info), each file atomically and the manifest
        last, so a reader sees either the previous model's manifest or the whole new one.

        Raises:
            TemplateError: a muscle or landmark name that cannot be a file name / CSV field.
        """
        from ..io.atomic import atomic_write_text
        from ..io.exformat import write_ex
        from ..io.landmarks import write_landmarks

        folder = Path(folder)
        for name in self.muscles:
            if not _NAME_OK.match(name):
                raise TemplateError(f"muscle name {name!r} is not usable as a file name (letters, digits, _ . - only)")
        for name in self.landmarks:
            if not name or any(c in name for c in ',"\n\r'):
                raise TemplateError(f"landmark name {name!r} cannot be written to CSV (no commas, quotes or line breaks)")
        folder.mkdir(parents=True, exist_ok=True)
        host = self.host.with_params(self.host.params)
        host.markers = [Marker(n, int(e), np.asarray(xi, dtype=np.float64)) for n, (e, xi) in self.landmarks.items()]
        write_ex(host, folder / "host.exf")
        for name, m in self.muscles.items():
            write_ex(m, folder / "muscles" / f"{name}.exf")
        write_landmarks(self.landmark_positions(), folder / "landmarks.csv")
        lines = ["name,element_id,xi1,xi2,xi3"]
        for n, (e, xi) in self.landmarks.items():
            lines.append(",".join([n, str(int(self.host.element_ids[int(e)]))] + [repr(float(c)) for c in xi]))
        atomic_write_text(folder / "landmarks_material.csv", "\n".join(lines) + "\n")
        manifest = {
            "format": "facemorph-face-model",
            "version": 1,
            "host": "host.exf",
            "muscles": {n: f"muscles/{n}.exf" for n in self.muscles},
            "landmarks": "landmarks_material.csv",
            "landmark_positions": "landmarks.csv",
            "chart": None if self.chart is None else self.chart.to_json(),
            "info": jsonable(self.info),
        }
        atomic_write_text(folder / "model.json", json.dumps(manifest, indent=1) + "\n")
        return folder

    @classmethod
    def read(cls, folder: str | Path, dtype: torch.dtype = torch.float64, device=None) -> FaceModel:
        """Read a model written by :meth:`write` (``model.json`` lists the files; without it, ``host.exf``,
        every ``muscles/*.exf`` and ``landmarks_material.csv`` when present).

        Raises:
            FileNotFoundError: no ``host.exf``. FileFormatError: a malformed file.
        """
        from ..io.exformat import read_ex
        from ..io.landmarks import read_material_points

        folder = Path(folder)
        man_path = folder / "model.json"
        man = json.loads(man_path.read_text(encoding="utf-8")) if man_path.exists() else {}
        host_path = folder / man.get("host", "host.exf")
        if not host_path.exists():
            raise FileNotFoundError(2, "no host mesh in the model folder", str(host_path))
        host = read_ex(host_path).to(device=device, dtype=dtype)
        if "muscles" in man:
            paths = {n: folder / p for n, p in man["muscles"].items()}
        else:
            paths = {p.stem: p for p in sorted((folder / "muscles").glob("*.exf"))}
        muscles = {n: read_ex(p).to(device=device, dtype=dtype) for n, p in paths.items()}
        lm_path = folder / man.get("landmarks", "landmarks_material.csv")
        landmarks: dict[str, tuple[int, np.ndarray]] = {}
        if lm_path.exists():
            pts = read_material_points(lm_path)
            idx = host.element_index([e for e, _ in pts.values()])
            landmarks = {n: (int(i), np.asarray(xi, dtype=np.float64)) for (n, (_, xi)), i in zip(pts.items(), idx)}
        elif host.markers:
            landmarks = {m.name: (int(m.element), np.asarray(m.xi, dtype=np.float64)) for m in host.markers}
        chart = FaceChart.from_json(man["chart"]) if man.get("chart") else None
        return cls(host, muscles, landmarks, chart, dict(man.get("info", {})))


def jsonable(d):
    """``d`` made plain for :func:`json.dumps`: keys as strings, numpy arrays and scalars as Python lists and
    numbers (floats as they are: ``model.json`` keeps a NaN as ``NaN``)."""
    if isinstance(d, dict):
        return {str(k): jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, (np.floating, np.integer)):
        return d.item()
    return d
