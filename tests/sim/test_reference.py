"""The generated reference pages are current, and the manual's relative links lead somewhere."""
import re
from pathlib import Path

import pytest

from bridge import daemon_config
from bridge.common.config import Key, Section
from bridge.params import PARAMS
from sim import reference, vehicle_config

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"


@pytest.mark.parametrize("name", sorted(reference.pages()))
def test_committed_page_is_what_the_schema_renders(name):
    """docs/<name> byte for byte as sim.reference renders it from the schema objects now."""
    want = reference.pages()[name]
    path = DOCS / name
    assert path.is_file(), f"docs/{name} is missing; write it with: {reference.REFRESH_COMMAND}"
    assert path.read_bytes() == want.encode("utf-8"), (
        f"docs/{name} is not what the schema gives; refresh it with: {reference.REFRESH_COMMAND}")


def _table_keys(text: str, heading: str) -> list[str]:
    """The first column (a `name`) of the table under a '### `[section]`' heading."""
    part = text.split(f"### `[{heading}]`\n", 1)[1].split("\n### ", 1)[0]
    return re.findall(r"^\| `([^`]+)` \|", part, re.M)


def test_the_config_reference_lists_every_key_of_both_schemas_once():
    text = reference.config_reference()
    sections = {s.name: s for s in (*daemon_config.SCHEMA, *vehicle_config.SCHEMA)}
    assert len(re.findall(r"^### ", text, re.M)) == len(sections)
    for name, sec in sections.items():
        assert _table_keys(text, name) == [k.name for k in sec.keys], name


def test_the_parameter_page_lists_every_parameter_with_its_config_key():
    rows = re.findall(r"^\| `([A-Z0-9_]+)` \| `\[(\w+)\] (\w+)` \|", reference.parameters(), re.M)
    assert rows == [(p.name, p.section, p.key) for p in PARAMS]


def test_a_row_shows_type_range_choices_default_and_doc():
    """Rendered from the Key alone: a new key needs nothing but its declaration."""
    sec = Section("demo", (
        Key("gain", float, 0.5, 0.0, 2.0, doc="a | gain"),
        Key("mode", str, "a", choices=("a", "b")),
        Key("channels", list, [3], 1, 18, item_type=int),
        Key("limit_n", float, None, 0.01, 10.0, nullable=True),
        Key("mass_kg", float),
    ), required=True)
    rows = reference._section_table(sec)
    assert "| `gain` | number | 0 .. 2 | `0.5` | a \\| gain |" in rows
    assert "| `mode` | string | `\"a\"`, `\"b\"` | `\"a\"` |  |" in rows
    assert "| `channels` | list of integer | each item 1 .. 18 | `[3]` |  |" in rows
    assert '| `limit_n` | number | 0.01 .. 10; `"auto"` or omitted | auto |  |' in rows
    assert "| `mass_kg` | number |  | required |  |" in rows
    assert "A required section." in "\n".join(rows)


def test_check_reports_a_stale_page(tmp_path, capsys):
    reference.main(["--write", str(tmp_path)])
    assert reference.main(["--check", str(tmp_path)]) == 0
    (tmp_path / reference.PARAMETERS).write_text("old\n")
    assert reference.main(["--check", str(tmp_path)]) == 1
    assert reference.REFRESH_COMMAND in capsys.readouterr().err


# --- links --------------------------------------------------------------------------------------
MANUAL = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", *DOCS.glob("*.md")])
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def relative_links(text: str) -> list[str]:
    """Targets of Markdown links and images that are files of this repository (no URL, no bare #anchor)."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)          # code blocks hold no links
    out = []
    for target in _LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def test_relative_links_are_found_in_markdown():
    text = "see [a](docs/a.md#x), ![p](p.png), [w](https://x.org), [s](#here)\n```\n[c](no.md)\n```\n"
    assert relative_links(text) == ["docs/a.md", "p.png"]


@pytest.mark.parametrize("doc", MANUAL, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file(doc):
    missing = [t for t in relative_links(doc.read_text(encoding="utf-8")) if not (doc.parent / t).exists()]
    assert not missing, f"{doc.relative_to(ROOT)} links to files that do not exist: {missing}"
