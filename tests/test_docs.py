"""The config reference in docs/config.md is generated from the schema and must stay current."""

from pathlib import Path

from wick.pipeline.config import schema_markdown

ROOT = Path(__file__).resolve().parents[1]


def test_config_reference_is_current():
    text = (ROOT / "docs" / "config.md").read_text()
    body = text.split("<!-- BEGIN GENERATED -->", 1)[1].split("<!-- END GENERATED -->", 1)[0]
    assert body == schema_markdown(), "docs/config.md is stale: regenerate with " \
        "python -c 'from wick.pipeline.config import schema_markdown; print(schema_markdown())'"


def test_every_doc_link_exists():
    import re

    for page in (ROOT / "docs").glob("*.md"):
        for target in re.findall(r"\]\(([^)#:]+\.md)\)", page.read_text()):
            assert (page.parent / target).exists(), f"{page.name} links to missing {target}"
