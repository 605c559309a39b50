"""The docs follow the sources: the generated pages (examples, module map, layers, benchmark
figures) match what ``docs/gen_pages.py`` makes of them now, every public name is in the API
reference, every example page is in the site's navigation, and the README stays short."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest
import yaml

import ikml

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def gen():
    return _load("ikml_docs_gen_pages", DOCS / "gen_pages.py")


def test_generated_pages_match_sources(gen):
    stale = gen.stale_pages(gen.pages())
    assert not stale, f"stale generated docs, run `python docs/gen_pages.py`: {stale}"


def test_stale_page_is_caught(gen):
    expected = gen.pages()
    page = DOCS / "generated" / "module_map.md"
    expected[page] = expected[page] + "| `ikml/new.py` | a module the committed map lacks |\n"
    assert gen.stale_pages(expected) == ["docs/generated/module_map.md"]


def test_module_map_has_every_module(gen):
    text = (DOCS / "generated" / "module_map.md").read_text()
    listed = set(re.findall(r"^\| `(ikml/[\w/]+\.py)` \|", text, re.M))
    src = ROOT / "src"
    modules = {p.relative_to(src).as_posix() for p in (src / "ikml").rglob("*.py")}
    assert listed == modules


def test_summary_is_the_first_sentence(gen):
    assert gen.summary("IK target samplers: paper eq. 3-5 (Figs.).\n\nMore.") == (
        "IK target samplers: paper eq. 3-5 (Figs.)."
    )
    assert gen.summary("A first line\nwrapped. Second sentence.") == "A first line wrapped."
    assert gen.summary("`ikml.solve`: the API. `ikml.IK` next.") == "`ikml.solve`: the API."


def test_every_example_has_a_page(gen):
    for script in (ROOT / "examples").glob("*.py"):
        page = (DOCS / "examples" / f"{script.stem}.md").read_text()
        code = script.read_text()
        body = code.split('"""', 2)[2].strip("\n")  # the script after its docstring
        assert f"```python\n{body}\n```" in page, script.name


def _nav_pages(nav) -> list[str]:
    out: list[str] = []
    for item in nav:
        if isinstance(item, str):
            out.append(item)
        elif isinstance(item, dict):
            for value in item.values():
                out += _nav_pages(value) if isinstance(value, list) else [value]
    return out


def test_every_page_is_in_the_nav():
    nav = _nav_pages(yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"])
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")
             if "generated" not in p.relative_to(DOCS).parts}  # fmt: skip
    assert pages == set(nav)
    stems = {p.stem for p in (ROOT / "examples").glob("*.py")}
    assert {f"examples/{s}.md" for s in stems} <= set(nav)


def test_api_reference_has_every_public_name():
    text = "\n".join(p.read_text() for p in DOCS.glob("*.md"))
    referenced = set(re.findall(r"^::: ikml\.(\w+)\s*$", text, re.M))
    missing = sorted(set(ikml.__all__) - referenced)
    assert not missing, f"names of ikml.__all__ without `::: ikml.<name>` in docs/: {missing}"


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150; the rest: docs/)"


def test_benchmark_result_records_provenance(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    common = _load("_common", ROOT / "benchmarks" / "_common.py")
    monkeypatch.setattr(sys, "argv", [str(ROOT / "benchmarks" / "bench_x.py"), "--n", "3"])
    out = common.write_result(tmp_path / "b.json", {"meta": {"n": 3, "machine": "x86"}, "rows": []})
    meta = json.loads(out.read_text())["meta"]
    assert meta["command"] == "python benchmarks/bench_x.py --n 3"
    assert meta["n"] == 3
    assert set(meta["machine"]) == {"cpu", "cores"} and meta["machine"]["cores"] >= 1
    assert re.fullmatch(r"[0-9a-f]{40}|unknown", meta["commit"])
    assert re.match(r"\d{4}-\d\d-\d\dT", meta["date"])
    with pytest.raises(TypeError, match="payload must be a dict"):
        common.write_result(tmp_path / "c.json", [1, 2])


def test_every_snapshot_is_rendered_with_provenance(gen):
    page = (DOCS / "generated" / "benchmarks.md").read_text()
    for path in (DOCS / "benchmarks").glob("*.json"):
        section = page.split(f"### `{path.stem}`", 1)
        assert len(section) == 2, path.name
        head = section[1].split("### ", 1)[0]
        for field in ("| command |", "| commit |", "| machine |", "| date |"):
            assert field in head, (path.name, field)
