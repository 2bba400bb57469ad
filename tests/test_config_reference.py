"""docs/config.md is the run config's reference: it lists every key of the schema with the schema's default,
and no key the schema lacks."""

import re
from pathlib import Path

import yaml

from facemorph.runs.config import (
    RunConfig,
    ScanConfig,
    SyntheticScan,
    config_to_dict,
    flatten,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "config.md"
_ROW = re.compile(r"^\|\s*`([^`]+)`\s*\|\s*`([^`]*)`\s*\|")
NOT_SCHEMA = {"include"}  # read by the loader before the schema sees the config


def _schema() -> dict:
    """Every dotted key of the schema with its default (a synthetic scan given, so its keys show too)."""
    return flatten(config_to_dict(RunConfig(scan=ScanConfig(synthetic=SyntheticScan()))))


def _documented() -> dict[str, str]:
    rows = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = _ROW.match(line)
        if m:
            assert m.group(1) not in rows, f"docs/config.md lists {m.group(1)} twice"
            rows[m.group(1)] = m.group(2)
    return rows


def test_every_schema_key_is_documented_with_its_default():
    doc = _documented()
    schema = _schema()
    missing = sorted(set(schema) - set(doc))
    assert not missing, f"keys missing from docs/config.md: {missing}"
    wrong = {k: (doc[k], v) for k, v in schema.items() if yaml.safe_load(doc[k]) != v}
    assert not wrong, f"docs/config.md defaults differ from the schema's (doc, schema): {wrong}"


def test_the_reference_names_no_key_the_schema_lacks():
    extra = sorted(set(_documented()) - set(_schema()) - NOT_SCHEMA)
    assert not extra, f"docs/config.md lists keys the schema lacks: {extra}"
