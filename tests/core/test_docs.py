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


def test_the_documented_array_kinds_are_the_kinds_a_store_holds_and_verify_allows(small_store):
    """Issue 41: arrays.kind documented 4 values while the store had 8. ``small_store`` holds every kind but
    linear16, which only ``raw.linear16`` writes; verify rejects any kind the layout schema does not allow."""
    import re

    from piv3etl.store.manifest import Manifests

    allowed = set(layout_schema()["properties"]["kind"]["enum"])
    described = json_schema("arrays")["properties"]["kind"]["description"]
    documented = set(re.findall(r"(?:^|, |or |: )([a-z0-9]+) \(", described))
    held = set(Manifests(small_store / "manifests").read("arrays").column("kind").to_pylist())
    assert documented == allowed and held <= allowed and allowed - held == {"linear16"}, (held, allowed, documented)
    assert described in REFERENCE.read_text()


def test_no_doc_tells_readers_to_de_duplicate_replaced_rows():
    """The commit is a Delta MERGE on each table's replace key (docs/alignment.md): a doc that told readers to
    keep the newest row per key contradicted it (issue 41)."""
    texts = {p.name: p.read_text() for p in (REPO / "docs").glob("*.md")}
    for table in TABLES:
        doc = json_schema(table)
        if doc.get("x-replace-key"):
            assert "newest run's row" not in doc["description"], table
    assert not [name for name, text in texts.items() if "keep the newest run" in text]
