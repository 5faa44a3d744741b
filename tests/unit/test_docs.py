"""Docs derive from the schemas: the README's manifest reference is the generated one."""

from pathlib import Path

import jsonschema

from piv3etl.store.schema import TABLES, json_schema, layout_schema, markdown_reference

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_manifest_reference_is_generated_from_the_schemas():
    text = README.read_text()
    block = text.split("<!-- schema:begin -->\n", 1)[1].split("<!-- schema:end -->", 1)[0]
    assert block == markdown_reference(), "regenerate with: python -m piv3etl.store.schema"


def test_schemas_are_valid_json_schemas():
    for table in TABLES:
        jsonschema.Draft202012Validator.check_schema(json_schema(table))
    jsonschema.Draft202012Validator.check_schema(layout_schema())


def test_layout_schema_rejects_a_wrong_dtype():
    validator = jsonschema.Draft202012Validator(layout_schema())
    good = {"path": "images/canon/000001/Canon_000001-0123456789/image", "kind": "image", "dtype": "uint8",
            "dimension_names": ["y", "x", "c"], "attributes": {"kind": "image"}}
    assert not list(validator.iter_errors(good))
    assert list(validator.iter_errors({**good, "dtype": "uint16"}))
    assert list(validator.iter_errors({**good, "path": "elsewhere/image"}))


def _readme_sql() -> list[str]:
    """Every ``piv3etl sql STORE "…"`` line of the README's shell blocks, unquoted as a shell would."""
    import shlex

    queries = []
    for line in README.read_text().splitlines():
        if line.startswith('piv3etl sql STORE "'):
            queries.append(shlex.split(line)[3])
    return queries


def _readme_python() -> list[str]:
    text = README.read_text()
    return [block.split("```", 1)[0] for block in text.split("```python\n")[1:]]


def test_every_readme_query_runs_on_a_real_store(small_store):
    from piv3etl.store.query import connect, tables_in

    queries = _readme_sql()
    assert len(queries) >= 8
    for query in queries:
        con = connect(small_store, only=tables_in(query))
        assert con.execute(query).fetchall() is not None, query
    array_query = next(q for q in queries if "aligned_index = 100" in q)
    assert connect(small_store).execute(array_query).fetchall(), "the sample's set01 has an aligned frame 100"


def test_every_readme_python_block_runs_on_a_real_store(small_store):
    blocks = _readme_python()
    assert len(blocks) >= 2
    for block in blocks:
        scope: dict = {}
        exec(compile(block.replace("STORE", str(small_store)), "README.md", "exec"), scope)  # noqa: S102
    assert scope["per_camera"] and scope["alignment"].height == 3
