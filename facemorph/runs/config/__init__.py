"""Run configurations: YAML files → a typed, frozen :class:`RunConfig` (the edge of ``facemorph fit``).

Every key, its default and meaning, and how paths, includes, overrides and errors work: docs/config.md.
``schema`` holds the dataclasses and key lists, ``layers`` the files, includes and overrides, ``build`` the
checks, ``load`` the entry points.
"""

from ...config import ConfigError
from .layers import expand_path, expand_path_value, flatten, merge_includes
from .load import (
    check_inputs,
    config_from_dict,
    config_to_dict,
    dump_config,
    input_paths,
    load_config,
    with_overrides,
)
from .schema import (
    CHOICES,
    LANDMARK_WORDS,
    PATH_KEYS,
    RESUMABLE_KEYS,
    ModelConfig,
    OutputConfig,
    RegistrationConfig,
    RunConfig,
    ScanConfig,
    SyntheticScan,
    TransferConfig,
    is_path_key,
)

__all__ = [
    "CHOICES",
    "LANDMARK_WORDS",
    "PATH_KEYS",
    "RESUMABLE_KEYS",
    "ConfigError",
    "ModelConfig",
    "OutputConfig",
    "RegistrationConfig",
    "RunConfig",
    "ScanConfig",
    "SyntheticScan",
    "TransferConfig",
    "check_inputs",
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "expand_path",
    "expand_path_value",
    "flatten",
    "input_paths",
    "is_path_key",
    "load_config",
    "merge_includes",
    "with_overrides",
]
