"""Versioned table schemas, kept as data (``tables-v<N>.json``) and turned into Arrow schemas here.

Every writer and reader goes through `table_schema` / `check_table`, so a column that drifts in
name, type or nullability is caught at the boundary with the table and column named.
"""

from __future__ import annotations

import json
import re
from functools import cache
from pathlib import Path

import pyarrow as pa

SCHEMA_VERSION = 2  # 2: descriptions gained relation, relation_type, distractor_instance_ids (VLA-3D)
TABLES = ("scenes", "frames", "points", "instances", "descriptions")
_SCHEMA_DIR = Path(__file__).parent

_SCALARS = {
    "string": pa.string(),
    "binary": pa.binary(),
    "bool": pa.bool_(),
    "uint8": pa.uint8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
}


class SchemaError(ValueError):
    """A table does not match the schema version it claims."""


def _arrow_type(spec: str) -> pa.DataType:
    if spec in _SCALARS:
        return _SCALARS[spec]
    if m := re.fullmatch(r"list<(\w+)>", spec):
        return pa.list_(_SCALARS[m[1]])
    if m := re.fullmatch(r"fixed_list<(\w+),(\d+)>", spec):
        return pa.list_(_SCALARS[m[1]], int(m[2]))
    raise SchemaError(f"unknown column type {spec!r} in schemas/tables-v*.json")


@cache
def schema_document(version: int = SCHEMA_VERSION) -> dict:
    """The schema file as data (conventions, tables, columns with units and docs)."""
    path = _SCHEMA_DIR / f"tables-v{version}.json"
    if not path.exists():
        raise SchemaError(
            f"schema version {version} is not known to this g3dlf-data (no {path.name}); upgrade g3dlf-data"
        )
    return json.loads(path.read_text())


def version_mismatch(where: str, found: object) -> str:
    """The one-line refusal of data written with another schema version: what changed and what to do."""
    if isinstance(found, int) and found < SCHEMA_VERSION:
        return f"{where}: schema version {found}, older than this g3dlf-data's {SCHEMA_VERSION}: " + str(
            schema_document()["changes"]
        )
    return (
        f"{where}: schema version {found} but this g3dlf-data reads version {SCHEMA_VERSION}; "
        "install the g3dlf-data that wrote it (or a newer one)"
    )


@cache
def table_schema(table: str, version: int = SCHEMA_VERSION) -> pa.Schema:
    """Arrow schema of ``table``, with the schema version in its metadata."""
    doc = schema_document(version)
    if table not in doc["tables"]:
        raise SchemaError(f"no table {table!r} in schema v{version}; tables: {', '.join(doc['tables'])}")
    fields = [
        pa.field(col["name"], _arrow_type(col["type"]), nullable=bool(col.get("nullable", False)))
        for col in doc["tables"][table]["columns"]
    ]
    return pa.schema(fields, metadata={b"g3dlf.table": table.encode(), b"g3dlf.schema_version": str(version).encode()})


def check_table(table: str, data: pa.Table | pa.Schema, where: str = "", version: int = SCHEMA_VERSION) -> None:
    """Raise `SchemaError` naming the table, column and place unless ``data`` matches the schema."""
    expected = table_schema(table, version)
    actual = data if isinstance(data, pa.Schema) else data.schema
    place = f" in {where}" if where else ""
    if actual.names != expected.names:
        missing = [n for n in expected.names if n not in actual.names]
        extra = [n for n in actual.names if n not in expected.names]
        raise SchemaError(
            f"table {table}{place} does not match schema v{version}: missing columns {missing}, unexpected {extra}"
        )
    for want, got in zip(expected, actual):
        if not got.type.equals(want.type):
            raise SchemaError(
                f"table {table}{place}: column {want.name} is {got.type}, schema v{version} says {want.type}"
            )
    if isinstance(data, pa.Table):
        for want in expected:
            if not want.nullable and data.column(want.name).null_count:
                raise SchemaError(f"table {table}{place}: column {want.name} has nulls but is not nullable")
