"""Run configurations: YAML files → a typed, frozen :class:`RunConfig` (the edge of ``facemorph fit``).

A run config has these sections (every key optional; defaults below)::

    include: base.yaml            # or a list; merged first, this file's keys win (paths resolve per file)
    name: demo                    # run name (default: the config file's stem); run dirs are runs/<name>-<time>
    model:                        # the face model: exactly one of builtin, host, folder
      builtin: shell              # shell (a face-like shell + two embedded muscles) | fsaverage (facemorph.template)
      shape: [8, 6, 1]            # elements of the builtin shell
      host: host.exf              # the host (superficial fascia) mesh
      muscles: [zyg.exf, oo.exf]  # embedded muscle meshes: files, or a folder of .exf files
      folder: model/              # a FaceModel folder written by facemorph.template.FaceModel.write
      landmarks: null             # fsaverage only: a landmark file of positions on the head (mm), projected onto
                                  # its skin, that place the muscles and are the model's landmarks (else estimated)
      field: coordinates
    scan:                         # the skin data: exactly one of path, dataset, synthetic
      path: scan.ply              # .ply .obj .stl .off .xyz .pcd .pts
      dataset: james              # james | mean_face | afm_template | mediapipe_face (real faces fetched by
                                  # facemorph.data; the last two are average-face templates)
      units: auto                 # auto | mm | m | cm | um
      landmarks: scan.ljson       # scan landmarks (in the scan file's units), for registration
      max_points: null            # keep at most this many points (seeded random subset)
      normals: true               # use the scan's normals for the normal-compatibility test
      muscle_data: {}             # {muscle name: points file}: segmented muscle data for Table 1's muscle rows
      synthetic:                  # a synthetic scan of a known, volume-preserving deformation of the host
        case: sag                 # sag | cheek (facemorph.synthetic)
        points: 5000
        noise: 0.2                # mm
        seed: null                # default: the run's seed
        attachments: 40           # material points on the deep surface pulled to their true positions
        material_points: 2000     # volume points for the truth material-point RMS
        muscle_points: 1000       # truth points on each muscle's surface for its projection RMS
        scale: [1, 1, 1]          # then scale about the host's centre: another subject (not volume preserving)
    registration:                 # scan -> model, when the scan has landmarks or a transform is given
      enabled: true
      model_landmarks: auto       # auto (face model landmarks, else the host's EX markers) | markers | model | a file
      transform: null             # a transform JSON (facemorph register -o) to use instead of registering
      map: null                   # CSV of scan_name,model_name pairs
      scale: true                 # ... and any other field of facemorph.registration.RegistrationOptions
    fit: {}                       # any field of facemorph.fit.FitOptions (group, volume_local, max_outer, ...)
    transfer:
      outside: error              # muscle points outside the host: error | nearest | extrapolate
      method: full                # full (all derivatives, DESIGN §7) | first_order (the paper's eq. 5-6)
    output:
      dir: null                   # the run directory (default runs/<name>-<YYYYmmdd-HHMMSS>)
      overwrite: false            # reuse an existing run directory (only one that holds a facemorph run)
      figures: true
      formats: [exf, vtu, vtp]    # of the customized host and muscles: exf vtu vtp ply obj stl
      resolution: 4               # tessellation per element side for surfaces and figures
      window_size: [1200, 900]    # figure size in pixels
    device: cpu                   # cpu | cuda | cuda:N | auto
    dtype: float64                # float64 | float32
    threads: auto                 # torch + BLAS threads: N, or auto (1 for problems where more do not pay)
    seed: 0

**Paths.** Input paths (``model.host``, ``model.muscles``, ``model.folder``, ``scan.path``,
``scan.landmarks``, ``scan.muscle_data``, ``registration.model_landmarks``, ``registration.transform``,
``registration.map``) are relative to the YAML file that names them, or to the working directory when
given on the command line; ``output.dir`` is relative to the working directory. ``~`` and ``$VARS`` are
expanded. The resolved config (what :func:`dump_config` writes) holds absolute paths and every default.

**Overrides.** ``key=value`` strings with dotted keys (``fit.volume_local=10``,
``scan.synthetic.points=2000``) are applied after all files; values are YAML.

**Errors.** An unknown key (with the closest known ones suggested, also from other sections), a value of
the wrong type or outside its choices, a malformed or missing YAML file, an include cycle, and conflicting
keys raise :class:`~facemorph.config.ConfigError` naming the key and the file (or "command line") it came
from. :func:`check_inputs` reports every missing input file at once.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import os
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from .config import ConfigError, _check, construct, load_yaml, parse_overrides
from .errors import FacemorphError, FileFormatError
from .fit import FitOptions
from .registration import RegistrationOptions

__all__ = [
    "RunConfig",
    "ModelConfig",
    "ScanConfig",
    "SyntheticScan",
    "RegistrationConfig",
    "TransferConfig",
    "OutputConfig",
    "ConfigError",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "with_overrides",
    "check_inputs",
    "input_paths",
    "expand_path",
    "expand_path_value",
    "merge_includes",
    "flatten",
    "is_path_key",
    "PATH_KEYS",
    "LANDMARK_WORDS",
    "RESUMABLE_KEYS",
]


@dataclass(frozen=True)
class SyntheticScan:
    """A synthetic scan of a known deformation of the host (:func:`facemorph.synthetic.make_case`)."""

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
            raise ValueError(f"points must be >= 1, got {self.points}")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        for name in ("attachments", "material_points", "muscle_points"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if min(self.scale) <= 0:
            raise ValueError(f"scale must be positive, got {list(self.scale)}")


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
            raise ValueError(f"shape must be positive element counts, got {list(self.shape)}")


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
            raise ValueError(f"max_points must be >= 1, got {self.max_points}")


@dataclass(frozen=True)
class RegistrationConfig:
    """Scan → model registration; the fields of :class:`RegistrationOptions` sit flat beside these in YAML."""

    enabled: bool = True
    model_landmarks: str = "auto"
    transform: str | None = None
    map: str | None = None
    attach: bool = True  # pull the model's landmarks (skin material points) to the registered scan's in the fit
    options: RegistrationOptions = RegistrationOptions()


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
            raise ValueError(f"resolution must be >= 1, got {self.resolution}")
        if min(self.window_size) < 16:
            raise ValueError(f"window_size must be at least 16 x 16 pixels, got {list(self.window_size)}")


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
    fit: FitOptions = FitOptions()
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


# ------------------------------------------------------------------------------------------- the schema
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
_FLAT = {RegistrationConfig: ("options", RegistrationOptions)}  # sections with a dataclass laid flat in YAML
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
    if dataclasses.is_dataclass(tp):
        return tp
    for a in typing.get_args(tp):
        if dataclasses.is_dataclass(a):
            return a
    return None


def _unknown(dotted: str, names: Sequence[str], where: str) -> ConfigError:
    section, _, leaf = dotted.rpartition(".")
    close = difflib.get_close_matches(leaf, names, n=3, cutoff=0.6)
    close = [f"{section}.{c}" if section else c for c in close]
    if not close:  # perhaps a key of another section (fit.outside -> transfer.outside)
        everything = _all_keys()
        leaves = {}
        for k in everything:
            leaves.setdefault(k.rpartition(".")[2], []).append(k)
        for c in difflib.get_close_matches(leaf, list(leaves), n=3, cutoff=0.75):
            close += [k for k in leaves[c] if k != dotted]
        close += [c for c in difflib.get_close_matches(dotted, everything, n=2, cutoff=0.75) if c not in close]
    hint = f"; did you mean {' or '.join(close[:3])}?" if close else f"; known keys here: {', '.join(names)}"
    return ConfigError(f"{where}: unknown key {dotted!r}{hint}")


def _choice(dotted: str, value: Any, where: str) -> None:
    if dotted not in CHOICES or value is None:
        return
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if v not in CHOICES[dotted]:
            close = difflib.get_close_matches(str(v), CHOICES[dotted], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{where}: {dotted} must be one of {', '.join(CHOICES[dotted])}, got {v!r}{hint}")


_EXP_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _exponent_floats(tp: Any, value: Any) -> Any:
    """PyYAML (YAML 1.1) reads ``1e-5`` (no dot) as a string: take such strings as numbers where a float is due."""
    def wants_float(t) -> bool:
        return t is float or float in typing.get_args(t)

    if isinstance(value, str) and wants_float(tp) and _EXP_FLOAT.fullmatch(value.strip()):
        return float(value)
    if isinstance(value, list) and typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if args and all(a is float or a is Ellipsis for a in args):
            return [float(v) if isinstance(v, str) and _EXP_FLOAT.fullmatch(v.strip()) else v for v in value]
    return value


def _build(cls: type, data: Any, prefix: str, sources: Mapping[str, str]):
    where = _where(sources, prefix)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix or 'the config'} must be a mapping of keys, got {data!r}")
    hints = typing.get_type_hints(cls)
    own = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in _INTERNAL]
    flat_attr, flat_cls = _FLAT.get(cls, (None, None))
    flat_names = [f.name for f in dataclasses.fields(flat_cls)] if flat_cls else []
    kwargs: dict[str, Any] = {}
    flat_kwargs: dict[str, Any] = {}
    for key, value in data.items():
        key = str(key)
        dotted = f"{prefix}.{key}" if prefix else key
        kw = _where(sources, dotted)
        if key in own and key != flat_attr:
            tp = hints[key]
            target = kwargs
        elif key in flat_names:
            tp = typing.get_type_hints(flat_cls)[key]
            target = flat_kwargs
        else:
            raise _unknown(dotted, _fields(cls), kw)
        sub = _dataclass_of(tp)
        if sub is not None:
            optional = type(None) in typing.get_args(tp)
            target[key] = None if (value is None and optional) else _build(sub, value, dotted, sources)
            continue
        if typing.get_origin(tp) is dict:
            value = {} if value is None else value
            if not isinstance(value, Mapping) or not all(isinstance(v, str) for v in value.values()):
                raise ConfigError(f"{kw}: {dotted} must be a mapping of names to strings, got {value!r}")
            target[key] = {str(k): v for k, v in value.items()}
            continue
        value = _exponent_floats(tp, value)
        if tp is tuple:  # a bare ``tuple`` annotation (RegistrationOptions.icp_region): any list of names
            value = tuple(value) if isinstance(value, (list, tuple)) else (value,)
        try:
            checked = _check(dotted, tp, value)
        except ConfigError as exc:
            raise ConfigError(f"{kw}: {exc}") from None
        _choice(dotted, checked, kw)
        target[key] = checked
    def at(key: str | None) -> str:  # the message prefix of a key's value (its file and line) or the section's
        if key is None:
            return f"{where}: {prefix or 'config'}: "
        return f"{_where(sources, f'{prefix}.{key}' if prefix else key)}: " + (f"{prefix}." if prefix else "")

    if flat_cls is not None:
        kwargs[flat_attr] = construct(flat_cls, flat_kwargs, at)
    return construct(cls, kwargs, at)


def _validate(cfg: RunConfig) -> None:
    """Cross-key rules (exactly-one groups, device syntax)."""

    def one_of(section: str, keys: tuple[str, ...], obj) -> None:
        given = [k for k in keys if getattr(obj, k) not in (None, "", ())]
        if len(given) == 1:
            return
        names = ", ".join(f"{section}.{k}" for k in keys)
        if not given:
            raise ConfigError(f"{cfg.where(section)}: {section} needs one of {names}; got none")
        got = ", ".join(f"{section}.{k} (from {cfg.where(f'{section}.{k}')})" for k in given)
        raise ConfigError(f"{section} needs exactly one of {names}; got {got}: set the others to null")

    one_of("model", ("builtin", "host", "folder"), cfg.model)
    if cfg.model.muscles and not cfg.model.host:
        raise ConfigError(f"{cfg.where('model.muscles')}: model.muscles go with model.host (a builtin or folder model "
                          "brings its own muscles)")
    if cfg.model.landmarks and cfg.model.builtin != "fsaverage":
        raise ConfigError(f"{cfg.where('model.landmarks')}: model.landmarks places the landmarks of the builtin fsaverage "
                          "model; a host or folder model brings its own (or give registration.model_landmarks)")
    one_of("scan", ("path", "dataset", "synthetic"), cfg.scan)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", cfg.name or "") or cfg.name in (".", ".."):
        raise ConfigError(f"{cfg.where('name')}: name must be letters, digits, '_', '.' or '-' (it names the run "
                          f"directory), got {cfg.name!r}")
    dev = cfg.device
    if dev != "auto":
        import torch

        try:
            torch.device(dev)
        except (RuntimeError, ValueError):
            raise ConfigError(f"{cfg.where('device')}: device must be cpu, cuda, cuda:N or auto, got {dev!r}") from None
    from .threads import resolve

    try:
        resolve(cfg.threads)
    except FacemorphError as exc:
        raise ConfigError(f"{cfg.where('threads')}: {exc}") from None


# ------------------------------------------------------------------------------------------- loading
def flatten(d: Mapping, prefix: str = "", *, stop: Sequence[str] = (), sections: bool = False) -> dict[str, Any]:
    """A nested mapping as ``{dotted key: value}``: its leaves (an empty mapping, or one whose dotted key is in
    ``stop``, is a leaf); ``sections=True`` keeps every mapping's own key too, before its leaves."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v and key not in stop:
            if sections:
                out[key] = v
            out.update(flatten(v, key + ".", stop=stop, sections=sections))
        else:
            out[key] = v
    return out


def _key_lines(d: Mapping, prefix: str = "") -> dict[str, int]:
    """Dotted key → line of a layer read by :func:`facemorph.config.load_yaml` (mappings that know their lines)."""
    out = {}
    lines = getattr(d, "lines", None) or {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if k in lines:
            out[key] = lines[k]
        if isinstance(v, Mapping):
            out.update(_key_lines(v, key + "."))
    return out


def _record(sources: dict[str, str], layer: Mapping, where: str) -> None:
    """Note where each key of ``layer`` came from (``file:line`` where the layer knows its lines): leaves
    always, sections only where not yet known."""
    lines = _key_lines(layer)
    for k, v in flatten(layer, sections=True).items():
        w = f"{where}:{lines[k]}" if k in lines else where
        if isinstance(v, Mapping):
            sources.setdefault(k, w)
        else:
            sources[k] = w


def _merge(base: dict, top: Mapping) -> dict:
    """``top`` over ``base``, recursively for mappings (lists and scalars are replaced)."""
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def expand_path(p: str, base: Path | None) -> str:
    """``p`` with ``~`` and environment variables expanded, made absolute against ``base`` (default: the
    working directory) and normalised: how every input path of a config file is read."""
    q = Path(os.path.expandvars(os.path.expanduser(p)))
    if not q.is_absolute():
        q = (base or Path.cwd()) / q
    return str(Path(os.path.normpath(q)))


def expand_path_value(v: Any, base: Path | None) -> Any:
    """A path value resolved against ``base``: a string, each string of a list, or each string value of a
    mapping; anything else unchanged (left for the type check)."""
    if isinstance(v, str):
        return expand_path(v, base)
    if isinstance(v, list):
        return [expand_path(x, base) if isinstance(x, str) else x for x in v]
    if isinstance(v, Mapping):
        return {k: expand_path(x, base) if isinstance(x, str) else x for k, x in v.items()}
    return v


def _resolve_paths(d: dict, base: Path | None) -> dict:
    """Resolve the input path keys of one layer (a file's content or the overrides) against ``base``;
    ``output.dir`` against the working directory. Values of the wrong type are left for the type check."""
    out = copy.deepcopy(d)
    for key in PATH_KEYS:
        sec, _, leaf = key.partition(".")
        node = out.get(sec)
        if not isinstance(node, dict):
            continue
        if leaf.endswith(".*"):
            inner = node.get(leaf[:-2])
            if isinstance(inner, dict):
                node[leaf[:-2]] = expand_path_value(inner, base)
            continue
        v = node.get(leaf)
        if key == "registration.model_landmarks" and v in LANDMARK_WORDS:
            continue
        if isinstance(v, (str, list)):
            node[leaf] = expand_path_value(v, base)
    output = out.get("output")
    if isinstance(output, dict) and isinstance(output.get("dir"), str):
        output["dir"] = expand_path(output["dir"], None)
    return out


def _read_yaml(path: Path) -> dict:
    data = load_yaml(path, "config")
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise FileFormatError(path, None, f"a config must be a mapping of keys at the top level, got {type(data).__name__}")
    return data


def _load_layers(path: Path, stack: tuple[Path, ...], sources: dict[str, str]) -> dict:
    path = Path(os.path.normpath(path.absolute()))
    if path in stack:
        chain = " -> ".join(str(p) for p in stack + (path,))
        raise ConfigError(f"{stack[-1]}: include cycle: {chain}")
    return merge_includes(_read_yaml(path), path.parent, str(path), sources, stack=stack + (path,))


def merge_includes(data: Mapping, base: Path | None, source: str, sources: dict[str, str], *,
                   where: str | None = None, key: str = "include", stack: tuple[Path, ...] = ()) -> dict:
    """One layer of a run config (a file's content, or an inline mapping such as a batch's ``run:``) merged
    over the files its ``include`` names (each read with its own includes; this layer's keys win), its input
    paths resolved against ``base``; ``sources`` learns where each key came from (``source``, with lines where
    ``data`` knows them). Errors name ``where`` (default ``source``) and ``key`` (the include key's name there).

    Raises:
        ConfigError: a bad or missing include, an include cycle (through ``stack``); FileFormatError.
    """
    where = source if where is None else where
    data = copy.copy(data)  # a shallow copy keeps a YAML mapping's lines
    inc = data.pop("include", None)
    includes = [] if inc is None else ([inc] if isinstance(inc, str) else inc)
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError(f"{where}: {key} must be a file name or a list of file names, got {inc!r}")
    merged: dict = {}
    for i in includes:
        ipath = Path(expand_path(i, base))
        if not ipath.exists():
            raise ConfigError(f"{where}: {key}: no such file {ipath}")
        merged = _merge(merged, _load_layers(ipath, stack, sources))
    data = _resolve_paths(data, base)
    _record(sources, data, source)
    return _merge(merged, data)


def _set_dotted(d: dict, key: str, value: Any) -> dict:
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"command line: bad key {key!r}")
    if parts[0] == "include":
        raise ConfigError("command line: include cannot be overridden; name the file in the config")
    out = dict(d)
    node = out
    for i, p in enumerate(parts[:-1]):
        nxt = node.get(p)
        if nxt is None:
            nxt = {}
        elif not isinstance(nxt, Mapping):
            raise ConfigError(f"command line: cannot set {key!r}: {'.'.join(parts[: i + 1])} is {nxt!r}, not a section")
        node[p] = dict(nxt)
        node = node[p]
    node[parts[-1]] = value
    return out


def _apply_overrides(data: dict, overrides: Mapping[str, Any] | Sequence[str], sources: dict[str, str]) -> dict:
    ov = parse_overrides(list(overrides)) if not isinstance(overrides, Mapping) else dict(overrides)
    layer: dict = {}
    for key, value in ov.items():
        layer = _set_dotted(layer, key, value)
    layer = _resolve_paths(layer, None)
    _record(sources, layer, "command line")
    out = data
    for key in ov:
        parts = key.split(".")
        node = layer
        for p in parts:
            node = node[p]
        out = _set_dotted(out, key, node)
    return out


def config_from_dict(
    data: Mapping[str, Any],
    overrides: Mapping[str, Any] | Sequence[str] = (),
    *,
    base: str | os.PathLike | None = None,
    name: str | None = None,
    source: str | None = None,
    sources: Mapping[str, str] | None = None,
) -> RunConfig:
    """A :class:`RunConfig` from a mapping (as a YAML file would hold, without ``include``).

    Args:
        data: the config; relative input paths resolve against ``base`` (default: the working directory).
        overrides: ``["fit.volume_local=10", ...]`` or ``{"fit.volume_local": 10}``.
        name: the default run name when ``data`` has none.

    Raises:
        ConfigError: unknown keys, wrong types, conflicting keys.
    """
    srcs = dict(sources or {})
    data = dict(data)
    if "include" in data:
        raise ConfigError(f"{source or 'config'}: include works in files only (use load_config)")
    if sources is None:
        data = _resolve_paths(data, Path(base) if base else None)
        _record(srcs, data, source or "config")
    data = _apply_overrides(data, overrides, srcs)
    known = [f.name for f in dataclasses.fields(RunConfig) if f.init and f.name not in _INTERNAL]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        key = str(key)
        if key in _SECTIONS:
            kwargs[key] = _build(_SECTIONS[key], value, key, srcs)
        elif key in known:
            tp = typing.get_type_hints(RunConfig)[key]
            try:
                kwargs[key] = _check(key, tp, value)
            except ConfigError as exc:
                raise ConfigError(f"{_where(srcs, key)}: {exc}") from None
            _choice(key, kwargs[key], _where(srcs, key))
        else:
            raise _unknown(key, known, _where(srcs, key))
    if kwargs.get("name") is None:
        kwargs["name"] = name or "run"
    cfg = RunConfig(**kwargs, source=source, sources=srcs)
    _validate(cfg)
    return cfg


def load_config(path: str | os.PathLike, overrides: Mapping[str, Any] | Sequence[str] = ()) -> RunConfig:
    """Read a YAML run config (with its includes), apply ``key=value`` overrides, check it.

    Raises:
        FileNotFoundError: no such config file.
        FileFormatError: malformed YAML (file and line).
        ConfigError: unknown keys, wrong types, conflicts, include problems (each naming key and file).
    """
    p = Path(path)
    sources: dict[str, str] = {}
    data = _load_layers(p, (), sources)
    return config_from_dict(data, overrides, name=p.stem, source=str(p.absolute()), sources=sources)


def with_overrides(cfg: RunConfig, overrides: Mapping[str, Any] | Sequence[str]) -> RunConfig:
    """A copy of ``cfg`` with ``key=value`` overrides applied (and checked)."""
    if not overrides:
        return cfg
    return config_from_dict(config_to_dict(cfg), overrides, source=cfg.source, sources=dict(cfg.sources))


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def config_to_dict(cfg: RunConfig) -> dict:
    """The resolved config as plain YAML-ready data (every key, defaults included; registration flattened)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if f.name in _INTERNAL:
            continue
        v = getattr(cfg, f.name)
        if isinstance(v, RegistrationConfig):
            d = _plain(v)
            opts = d.pop("options")
            d.update(opts)
            out[f.name] = d
        else:
            out[f.name] = _plain(v)
    return out


def dump_config(cfg: RunConfig) -> str:
    """The resolved config as YAML text (loads back to an equal :class:`RunConfig`)."""
    import yaml

    head = f"# facemorph resolved run config (from {cfg.source or 'a mapping'}); every default is explicit\n"
    return head + yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None, width=100)


def input_paths(cfg: RunConfig) -> list[tuple[str, str]]:
    """``[(dotted key, path)]`` of every input file the config names."""
    out = []
    m, s, r = cfg.model, cfg.scan, cfg.registration
    for key, v in (("model.host", m.host), ("model.folder", m.folder), ("model.landmarks", m.landmarks),
                   ("scan.path", s.path), ("scan.landmarks", s.landmarks),
                   ("registration.transform", r.transform), ("registration.map", r.map)):
        if v:
            out.append((key, v))
    out += [("model.muscles", p) for p in m.muscles]
    out += [(f"scan.muscle_data.{k}", v) for k, v in s.muscle_data.items()]
    if r.model_landmarks not in LANDMARK_WORDS:
        out.append(("registration.model_landmarks", r.model_landmarks))
    return out


def check_inputs(cfg: RunConfig) -> None:
    """Raise one :class:`ConfigError` listing every missing input file (with its key and config file)."""
    missing = []
    for key, p in input_paths(cfg):
        path = Path(p)
        if key in ("model.folder",) and not path.is_dir():
            missing.append(f"{key}: no such folder {p} (set in {cfg.where(key)})")
        elif not path.exists():
            missing.append(f"{key}: no such file {p} (set in {cfg.where(key)})")
        elif key == "model.muscles" and path.is_dir() and not any(path.glob("*.exf")):
            missing.append(f"{key}: folder {p} holds no .exf files (set in {cfg.where(key)})")
    if missing:
        raise ConfigError("missing input: " + "; ".join(missing))
