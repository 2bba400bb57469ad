"""The run config's schema: the frozen section dataclasses, :class:`RunConfig`, and the key lists (choices,
input paths, resumable keys). Every key, its default and meaning: docs/config.md."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ...errors import ConfigError
from ...fit import FitOptions
from ...scan.registration import RegistrationOptions


@dataclass(frozen=True)
class SyntheticScan:
    """A synthetic scan of a known deformation of the host (:func:`facemorph.mesh.synthetic.make_case`)."""

    case: str = "sag"
    points: int = 5000
    noise: float = 0.2
    seed: int | None = None
    attachments: int = 40
    material_points: int = 2000
    muscle_points: int = 1000
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if self.points < 1:
            raise ConfigError(f"points must be >= 1, got {self.points}")
        if self.noise < 0:
            raise ConfigError(f"noise must be >= 0, got {self.noise}")
        for name in ("attachments", "material_points", "muscle_points"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if min(self.scale) <= 0:
            raise ConfigError(f"scale must be positive, got {list(self.scale)}")


@dataclass(frozen=True)
class ModelConfig:
    """The face model: a builtin one, a host file with muscle files, or a FaceModel folder."""

    builtin: str | None = None
    shape: tuple[int, int, int] = (8, 6, 1)
    host: str | None = None
    muscles: tuple[str, ...] = ()
    folder: str | None = None
    landmarks: str | None = None
    field: str = "coordinates"

    def __post_init__(self) -> None:
        if min(self.shape) < 1:
            raise ConfigError(f"shape must be positive element counts, got {list(self.shape)}")


@dataclass(frozen=True)
class ScanConfig:
    """The skin data: a scan file, a named real data set, or a synthetic scan."""

    path: str | None = None
    dataset: str | None = None
    units: str = "auto"
    landmarks: str | None = None
    max_points: int | None = None
    normals: bool = True
    muscle_data: dict[str, str] = field(default_factory=dict)
    synthetic: SyntheticScan | None = None

    def __post_init__(self) -> None:
        if self.max_points is not None and self.max_points < 1:
            raise ConfigError(f"max_points must be >= 1, got {self.max_points}")


@dataclass(frozen=True)
class RegistrationConfig:
    """Scan → model registration; the fields of :class:`RegistrationOptions` sit flat beside these in YAML."""

    enabled: bool = True
    model_landmarks: str = "auto"
    transform: str | None = None
    map: str | None = None
    attach: bool = True  # pull the model's landmarks (skin material points) to the registered scan's in the fit
    options: RegistrationOptions = RegistrationOptions()  # noqa: RUF009 (frozen: one shared default is safe)


@dataclass(frozen=True)
class TransferConfig:
    """How the host's deformation is carried into the muscles (:mod:`facemorph.hostmesh`)."""

    outside: str = "error"
    method: str = "full"


@dataclass(frozen=True)
class OutputConfig:
    """Where and what a run writes."""

    dir: str | None = None
    overwrite: bool = False
    figures: bool = True
    formats: tuple[str, ...] = ("exf", "vtu", "vtp")
    resolution: int = 4
    window_size: tuple[int, int] = (1200, 900)

    def __post_init__(self) -> None:
        if self.resolution < 1:
            raise ConfigError(f"resolution must be >= 1, got {self.resolution}")
        if min(self.window_size) < 16:
            raise ConfigError(f"window_size must be at least 16 x 16 pixels, got {list(self.window_size)}")


@dataclass(frozen=True)
class RunConfig:
    """A whole run, typed and frozen. Build it with :func:`load_config` or :func:`config_from_dict`.

    ``source`` is the config file (``None`` when built from a dict); ``sources`` maps dotted keys to the file
    (or ``"command line"``) that set them, for error messages. Neither takes part in comparisons.
    """

    name: str | None = None
    model: ModelConfig = ModelConfig()
    scan: ScanConfig = ScanConfig()
    registration: RegistrationConfig = RegistrationConfig()
    fit: FitOptions = FitOptions()  # noqa: RUF009 (frozen: one shared default is safe)
    transfer: TransferConfig = TransferConfig()
    output: OutputConfig = OutputConfig()
    device: str = "cpu"
    dtype: str = "float64"
    seed: int = 0
    threads: int | str = "auto"
    source: str | None = field(default=None, compare=False)
    sources: dict = field(default_factory=dict, compare=False, repr=False)

    def where(self, key: str) -> str:
        """The file (or ``"command line"``) that set ``key`` or its closest parent, else ``"defaults"``."""
        w = _where(self.sources, key)
        return self.source if w == "defaults" and self.source else w


#: Keys whose values are checked against a fixed set of choices.
CHOICES: dict[str, tuple[str, ...]] = {
    "model.builtin": ("shell", "fsaverage"),
    "scan.dataset": ("james", "mean_face", "afm_template", "mediapipe_face"),
    "scan.units": ("auto", "mm", "m", "cm", "um"),
    "scan.synthetic.case": ("sag", "cheek"),
    "transfer.outside": ("error", "nearest", "extrapolate"),
    "transfer.method": ("full", "first_order"),
    "output.formats": ("exf", "vtu", "vtp", "ply", "obj", "stl"),
    "dtype": ("float64", "float32"),
    "fit.robust": ("none", "huber", "cauchy", "tukey"),
    "registration.icp_kernel": ("tukey", "huber", "none"),
}

#: Input path keys, resolved against the file that names them (``*``: every value of a mapping).
PATH_KEYS = (
    "model.host",
    "model.muscles",
    "model.folder",
    "model.landmarks",
    "scan.path",
    "scan.landmarks",
    "scan.muscle_data.*",
    "registration.model_landmarks",
    "registration.transform",
    "registration.map",
)
#: Values of ``registration.model_landmarks`` that are not paths.
LANDMARK_WORDS = ("auto", "markers", "model")


def is_path_key(key: str) -> bool:
    """Whether the dotted ``key`` is one of :data:`PATH_KEYS` or lies below one (``scan.muscle_data.zyg``)."""
    return any(key == k or key.startswith(k + ".") for k in (p.removesuffix(".*") for p in PATH_KEYS))


#: Keys that may differ between a checkpointed run and its ``--resume`` (everything else must match): the
#: round budget and the stopping tolerances (a resumed run re-decides from its last round whether it has
#: converged under them), where to write, and the name.
RESUMABLE_KEYS = ("fit.max_outer", "fit.tol", "fit.decrease_tol", "output.", "name")

_SECTIONS: dict[str, type] = {
    "model": ModelConfig,
    "scan": ScanConfig,
    "registration": RegistrationConfig,
    "fit": FitOptions,
    "transfer": TransferConfig,
    "output": OutputConfig,
}
# sections with a dataclass laid flat in YAML: section class -> (its attribute holding it, that dataclass)
_FLAT: dict[type, tuple[str, type]] = {RegistrationConfig: ("options", RegistrationOptions)}
_INTERNAL = ("source", "sources")


def _where(sources: Mapping[str, str], key: str) -> str:
    k = key
    while k:
        if k in sources:
            return sources[k]
        k = k.rpartition(".")[0]
    return sources.get("", "defaults")


def _fields(cls: type) -> list[str]:
    names = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in _INTERNAL]
    if cls in _FLAT:
        attr, inner = _FLAT[cls]
        names = [n for n in names if n != attr] + [f.name for f in dataclasses.fields(inner)]
    return names


def _all_keys(cls: type = RunConfig, prefix: str = "") -> list[str]:
    """Every dotted key of the schema."""
    out = []
    hints = typing.get_type_hints(cls)
    flat = _FLAT.get(cls)
    for f in dataclasses.fields(cls):
        if not f.init or f.name in _INTERNAL:
            continue
        if flat and f.name == flat[0]:
            out += [f"{prefix}{g.name}" for g in dataclasses.fields(flat[1])]
            continue
        sub = _dataclass_of(hints[f.name])
        key = f"{prefix}{f.name}"
        out.append(key)
        if sub is not None:
            out += _all_keys(sub, key + ".")
    return out


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass in ``tp`` (``X`` or ``X | None``), or None."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return tp
    for a in typing.get_args(tp):
        if isinstance(a, type) and dataclasses.is_dataclass(a):
            return a
    return None
