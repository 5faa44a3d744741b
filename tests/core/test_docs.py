"""Docs derive from the schemas: docs/manifests.md is the generated reference. (The docs' code blocks run as tests
of their own: see tests/docs_env.py.)"""

from pathlib import Path

import jsonschema

from piv3etl.store.schema import TABLES, json_schema, layout_schema, markdown_reference

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "docs" / "manifests.md"


def test_the_manifest_reference_is_generated_from_the_schemas():
    text = REFERENCE.read_text()
    block = text.split("<!-- schema:begin -->\n", 1)[1].split("<!-- schema:end -->", 1)[0]
    assert block == markdown_reference(), "regenerate with: python -m piv3etl.store.schema"


def test_schemas_are_valid_json_schemas():
    for table in TABLES:
        jsonschema.Draft202012Validator.check_schema(json_schema(table))
    jsonschema.Draft202012Validator.check_schema(layout_schema())


def test_layout_schema_rejects_a_wrong_dtype():
    validator = jsonschema.Draft202012Validator(layout_schema())
    good = {
        "path": "images/canon/000001/Canon_000001-0123456789/image",
        "kind": "image",
        "dtype": "uint8",
        "dimension_names": ["y", "x", "c"],
        "attributes": {"kind": "image"},
    }
    assert not list(validator.iter_errors(good))
    assert list(validator.iter_errors({**good, "dtype": "uint16"}))
    assert list(validator.iter_errors({**good, "path": "elsewhere/image"}))


def test_readme_stays_short_and_links_only_to_docs_that_exist():
    import re

    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    links = re.findall(r"\]\(([^)#]+)\)", text)
    assert len(links) >= 10 and all((REPO / link).is_file() for link in links), links
    docs = {p.relative_to(REPO).as_posix() for p in (REPO / "docs").glob("*.md")}
    assert docs <= set(links), f"docs pages the README does not link: {docs - set(links)}"
