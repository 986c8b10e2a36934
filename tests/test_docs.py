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


def test_every_suite_part_is_named_in_the_performance_page():
    """`wick bench --suite-only TAGS` takes the names of the suite's parts: docs/performance.md
    lists every one of them (a row added to the suite without its name there could not be
    found by a reader), each as `tag` in one piece."""
    import wick.pipeline.bench as bench

    text = (ROOT / "docs" / "performance.md").read_text()
    tags = {r[0] for r in bench.SUITE} | {r[0] for r in bench.SUITE_BUILDS} | {"determinism"}
    assert len(tags) >= 20
    missing = sorted(t for t in tags if f"`{t}`" not in text)
    assert not missing, missing
