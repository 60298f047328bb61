"""Generated documents stay in step with the code that generates them."""

from __future__ import annotations

from conftest import ROOT


def test_openapi_yaml_is_current():
    from service.openapi import render

    assert (ROOT / "openapi.yaml").read_text() == render(), "openapi.yaml is stale: run `make openapi`"


def test_openapi_documents_binary_media_types():
    import yaml

    spec = yaml.safe_load((ROOT / "openapi.yaml").read_text())
    content = spec["paths"]["/v1/disparity"]["post"]["responses"]["200"]["content"]
    assert content["image/png"]["schema"]["format"] == "binary"
    assert content["application/x-npy"]["schema"]["format"] == "binary"
    body = spec["paths"]["/v1/depth"]["post"]["requestBody"]["content"]
    assert "multipart/form-data" in body


def test_settings_table_is_current():
    from service.settings import settings_table

    assert settings_table() in (ROOT / "docs/api.md").read_text(), "docs/api.md's settings table is stale"


def test_errors_table_is_generated_from_the_problem_types():
    from service.problems import PROBLEMS, errors_table

    text = (ROOT / "docs/api.md").read_text()
    block = text[text.index("<!-- errors -->"):text.index("<!-- /errors -->")]
    assert errors_table() in block, "docs/api.md's errors table is stale: python -m bench.report --write"
    assert all(f"/problems/{slug}" in block for slug in PROBLEMS)


def test_readme_is_a_short_users_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, f"README has {len(lines)} lines"
    text = "\n".join(lines)
    for page in ("docs/api.md", "docs/models.md", "docs/deployment.md", "docs/development.md", "docs/benchmarks.md"):
        assert page in text and (ROOT / page).exists(), page
    assert (ROOT / "CHANGELOG.md").read_text().startswith("# Changelog")


def test_the_page_screenshot_shows_the_shipped_model():
    import json

    from dbstereo.manifest import Manifest
    from service.settings import Settings

    shown = json.loads((ROOT / "docs/page.json").read_text())
    default = Settings().default_model
    shipped = Manifest.read(ROOT / "model_store" / default / "model.json")
    assert (shown["model"], shown["version"]) == (shipped.name, shipped.version), \
        "docs/page.png shows another model: make screenshots"


def test_readme_starts_with_the_two_commands():
    head = (ROOT / "README.md").read_text().split("\n\n", 3)[:3]
    assert any("make serve" in part and "make test" in part for part in head)


def test_results_match_their_sources():
    from bench.report import render, render_summary

    assert render() in (ROOT / "docs/benchmarks.md").read_text(), "benchmarks page stale: python -m bench.report --write"
    assert render_summary() in (ROOT / "README.md").read_text(), "README summary stale: python -m bench.report --write"


def test_report_rounds_against_us():
    from bench.report import down, up

    assert up(24.601, 1) == "24.7" and down(37.199, 1) == "37.1"
    assert up(0.6646, 2) == "0.67" and down(0.7799, 2) == "0.77"
    assert up(3.39, 2) == "3.39" and down(8.0, 2) == "8.00"  # exact values stay as they are
    assert up(484.1, 0) == "485"


def test_latency_timings_take_turns():
    """bench.latency times everything in one interleaved loop: each function gets one warm-up
    and exactly ``repeats`` timed runs, in turns of ``block``, so drift hits all alike."""
    from bench.latency import interleaved

    calls: list[str] = []
    fns = [lambda name=name: calls.append(name) for name in "abc"]
    times = interleaved(fns, repeats=5, block=2, settle_s=0.0)
    assert [len(t) for t in times] == [5, 5, 5] and all(x >= 0 for t in times for x in t)
    assert calls == list("abc") + list("aabbcc") * 2 + list("abc")
