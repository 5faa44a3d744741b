"""Manifest schemas: the JSON schemas in ``schemas/manifest/`` are the source of truth; Arrow schemas derive from
them, and rows are validated against them before they are written."""

from __future__ import annotations

import functools
import json
import re
from datetime import UTC, datetime
from importlib import resources
from typing import Any

import pyarrow as pa

from piv3etl.errors import SchemaError

TABLES = (
    "inputs",
    "images",
    "videos",
    "frames",
    "alignment",
    "depth",
    "poses",
    "calibration",
    "arrays",
    "failures",
    "runs",
    "stats_units",
    "stats_histograms",
    "depth_density",
    "detections",
    "registration",
    "cameras",
)
# Statistics summaries: whole-table snapshots in STORE/stats/<table>.parquet that each stats run rebuilds from the
# partial tables above (schemas in schemas/stats/).
SUMMARY_TABLES = (
    "summary",
    "time_of_day",
    "scene_times",
    "colour",
    "depth_histogram",
    "depth_density_scene",
    "flag_counts",
    "objects_per_scene",
    "class_counts",
)
# The manifest layout: 1 = Parquet part files (until piv3etl 0.1), 2 = one Delta Lake table per manifest table.
MANIFEST_LAYOUT = 2


def _package(table: str) -> str:
    if table in TABLES:
        return "piv3etl.schemas.manifest"
    if table in SUMMARY_TABLES:
        return "piv3etl.schemas.stats"
    raise SchemaError(
        f"unknown table {table!r}; manifest tables are {', '.join(TABLES)}; statistics tables "
        f"are {', '.join(SUMMARY_TABLES)}"
    )


@functools.cache
def schema_version(table: str) -> int:
    """The newest schema version of ``table`` shipped in ``schemas/`` (``<table>.v<N>.json``): what is written."""
    pattern = re.compile(rf"^{re.escape(table)}\.v(\d+)\.json$")
    found = [int(m.group(1)) for f in resources.files(_package(table)).iterdir() if (m := pattern.match(f.name))]
    if not found:
        raise SchemaError(f"no JSON schema for table {table!r} in {_package(table)}")
    return max(found)


@functools.cache
def json_schema(table: str, version: int | None = None) -> dict[str, Any]:
    """The JSON schema of ``table`` at ``version`` (default: the newest, which is what piv3etl writes)."""
    version = schema_version(table) if version is None else version
    text = resources.files(_package(table)).joinpath(f"{table}.v{version}.json").read_text()
    return json.loads(text)


def replace_key(table: str) -> tuple[str, ...] | None:
    """Columns identifying a row that later runs may rewrite (``x-replace-key``); the newest run's row wins."""
    key = json_schema(table).get("x-replace-key")
    return tuple(key) if key else None


@functools.cache
def added_columns(table: str) -> tuple[str, ...]:
    """Columns a later schema version added (``x-since``, always nullable): tables written before them gain them
    on their next commit, and older versions read them as nulls."""
    return tuple(name for name, prop in json_schema(table)["properties"].items() if "x-since" in prop)


@functools.cache
def layout_schema(version: int = 1) -> dict[str, Any]:
    return json.loads(resources.files("piv3etl.schemas").joinpath(f"zarr_layout.v{version}.json").read_text())


def _arrow_type(prop: dict[str, Any]) -> tuple[pa.DataType, bool]:
    types = prop.get("type")
    if types is None and "enum" in prop:
        types = "string"
    types = [types] if isinstance(types, str) else list(types or [])
    nullable = "null" in types
    base = next(t for t in types if t != "null")
    if base == "string":
        fmt = prop.get("format")
        if fmt == "date-time":
            return pa.timestamp("us", tz="UTC"), nullable
        if fmt == "date-time-local":
            return pa.timestamp("us"), nullable
        return pa.string(), nullable
    if base == "integer":
        return pa.int64(), nullable
    if base == "number":
        return pa.float64(), nullable
    if base == "boolean":
        return pa.bool_(), nullable
    if base == "array":
        item, _ = _arrow_type(prop["items"])
        return pa.list_(item), nullable
    raise SchemaError(f"JSON type {base!r} has no Arrow mapping")


@functools.cache
def arrow_schema(table: str, version: int | None = None) -> pa.Schema:
    doc = json_schema(table, version)
    fields = []
    for name, prop in doc["properties"].items():
        typ, nullable = _arrow_type(prop)
        fields.append(pa.field(name, typ, nullable=nullable, metadata={"description": prop.get("description", "")}))
    return pa.schema(fields, metadata={"piv3etl_table": table, "piv3etl_schema_version": str(doc["x-version"])})


def _coerce(value: Any, typ: pa.DataType) -> Any:
    if value is None:
        return None
    if pa.types.is_timestamp(typ) and isinstance(value, str):
        value = datetime.fromisoformat(value)
    if pa.types.is_timestamp(typ) and isinstance(value, datetime):
        if typ.tz is None and value.tzinfo is not None:
            raise SchemaError(f"local timestamp expected, got zone-aware {value.isoformat()}")
        if typ.tz is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
    return value


def to_table(table: str, rows: list[dict[str, Any]]) -> pa.Table:
    """Rows → Arrow table of the table's schema. Raises ``SchemaError`` naming the table, row and column."""
    schema = arrow_schema(table)
    doc = json_schema(table)
    required = set(doc["required"])
    names = set(schema.names)
    columns: dict[str, list[Any]] = {name: [] for name in schema.names}
    for index, row in enumerate(rows):
        extra = set(row) - names
        if extra:
            raise SchemaError(f"manifest {table}: row {index} has columns not in the schema: {sorted(extra)}")
        for field in schema:
            value = row.get(field.name)
            if value is None and (field.name in required or not field.nullable):
                raise SchemaError(f"manifest {table}: row {index} lacks required column {field.name!r}")
            enum = doc["properties"][field.name].get("enum")
            if enum is not None and value is not None and value not in enum:
                raise SchemaError(f"manifest {table}: row {index} column {field.name!r} = {value!r}, not in {enum}")
            columns[field.name].append(_coerce(value, field.type))
    try:
        arrays = [pa.array(columns[f.name], type=f.type) for f in schema]
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError) as exc:
        raise SchemaError(f"manifest {table}: a value does not fit the schema ({exc})") from exc
    return pa.Table.from_arrays(arrays, schema=schema)


def empty_table(table: str) -> pa.Table:
    return arrow_schema(table).empty_table()


def markdown_reference() -> str:
    """Markdown reference of every manifest and statistics table, from the JSON schemas (docs/manifests.md)."""
    lines = []
    for table in (*TABLES, *SUMMARY_TABLES):
        doc = json_schema(table)
        required = set(doc["required"])
        lines += [
            f"## `{table}` (v{doc['x-version']})",
            "",
            doc["description"],
            "",
            "| column | type | description |",
            "|---|---|---|",
        ]
        for name, field in zip(doc["properties"], arrow_schema(table)):
            typ = str(field.type) + ("" if name in required or not field.nullable else ", nullable")
            lines.append(f"| `{name}` | {typ} | {doc['properties'][name].get('description', '')} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":  # the block of docs/manifests.md between its schema markers
    print(markdown_reference(), end="")
