"""Every code block of README.md and docs/*.md runs as a test (Sybil; see tests/docs_env.py)."""

from tests.docs_env import collector, docs_env, docs_workdir  # noqa: F401  (fixtures the blocks use)

pytest_collect_file = collector()


def pytest_collection_modifyitems(items):
    # The docs' blocks run on an ingested store: not part of `make test-fast`.
    import pytest

    for item in items:
        if item.__class__.__name__ == "SybilItem":
            item.add_marker(pytest.mark.slow)
