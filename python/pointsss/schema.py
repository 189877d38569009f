"""Load and apply the JSON Schemas in schemas/.

Every record pointsss writes carries ``"schema": "<Name>.<int version>"``
(e.g. ``"PointCloud.1"``, ``"Stats.1"``). ``validate`` checks a record against
the schema of its name and raises an ``InputError`` naming the first problem.
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from typing import Any

from .errors import InputError

# schema name -> file in schemas/
SCHEMA_FILES = {
    "PointCloud": "pointcloud.schema.json",
    "Stats": "stats.schema.json",
    "Study": "study.schema.json",
}


@functools.cache
def load_schema(name: str) -> dict[str, Any]:
    if name not in SCHEMA_FILES:
        raise InputError(f"unknown record schema {name!r}: expected one of {sorted(SCHEMA_FILES)}")
    text = resources.files("pointsss.schemas").joinpath(SCHEMA_FILES[name]).read_text()
    # the schemas themselves are checked against the metaschema by the tests (check_schemas), not by every
    # process that reads a record: that check costs each evaluate process about 0.1 CPU-s
    return json.loads(text)


def check_schemas() -> None:
    """Every schema in SCHEMA_FILES against the JSON Schema metaschema (jsonschema's SchemaError if not)."""
    for name in SCHEMA_FILES:
        _validator_class().check_schema(load_schema(name))


@functools.cache
def _validator_class() -> Any:
    # imported on first use: jsonschema (and referencing, rpds, attrs) cost a task ~0.1 s of start-up
    import jsonschema

    return jsonschema.Draft202012Validator


@functools.cache
def _validator(name: str) -> Any:
    return _validator_class()(load_schema(name))


def validate(record: Any, name: str, *, what: str = "record") -> None:
    """Raise InputError unless ``record`` conforms to schema ``name``."""
    if not isinstance(record, dict):
        raise InputError(f"{what} is not a JSON object (got {type(record).__name__})")
    validator = _validator(name)
    errors = sorted(validator.iter_errors(record), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise InputError(f"{what} is not a valid {name} record: at {where}: {err.message}")
