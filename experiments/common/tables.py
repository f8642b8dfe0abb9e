"""One small table renderer for the reports, and the reports' tables as data.

`render(columns, rows)` is the markdown table every new report writes (docs/reproduction.md,
the selection tables). `parse(markdown)` reads every table of a report back as
{"columns": [...], "rows": [[...], ...]} keyed by the section it is in ("Table 3.1: ..."),
so that `write_json` can give each chapter report a JSON twin (docs/chapter3.json,
docs/chapter4.json) that docs/reproduction.md is generated from. A section's second table
is keyed "<section> (2)", and so on.
"""
from __future__ import annotations

import json
import re
from pathlib import Path


def _cell(v) -> str:
    return "" if v is None else str(v).replace("|", "\\|").replace("\n", " ")


def render(columns, rows) -> list[str]:
    """Markdown lines of a table: a header, the separator, one line a row."""
    out = ["| " + " | ".join(_cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        if len(r) != len(columns):
            raise ValueError(f"row {r!r} has {len(r)} cells; the table has {len(columns)} columns")
        out.append("| " + " | ".join(_cell(c) for c in r) + " |")
    return out


def _split(line: str) -> list[str]:
    cells = re.split(r"(?<!\\)\|", line.strip())[1:-1]
    return [c.strip().replace("\\|", "|") for c in cells]


def parse(md: str) -> dict:
    """Every table of a markdown report, by section heading."""
    tables: dict = {}
    section = ""
    lines = md.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            section = line.lstrip("#").strip()
        if line.startswith("|") and i + 1 < len(lines) and re.match(r"^\|(\s*:?-+:?\s*\|)+\s*$", lines[i + 1]):
            cols = _split(line)
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(_split(lines[i]))
                i += 1
            key, k = section, 2
            while key in tables:
                key, k = f"{section} ({k})", k + 1
            tables[key] = {"columns": cols, "rows": rows}
            continue
        i += 1
    return tables


def table(tables: dict, prefix: str) -> dict:
    """The first table whose section starts with `prefix` (e.g. "Table 3.1")."""
    for k, v in tables.items():
        if k.startswith(prefix):
            return v
    raise KeyError(f"no table under a section starting {prefix!r} (sections: {', '.join(tables)})")


def cell(t: dict, row_label: str, column: str) -> str:
    """The cell of the row whose first cell is `row_label`, in the column named `column`."""
    j = t["columns"].index(column)
    for r in t["rows"]:
        if r[0] == row_label:
            return r[j]
    raise KeyError(f"no row {row_label!r} (rows: {', '.join(r[0] for r in t['rows'])})")


def write_json(md_path: Path, extra: dict | None = None) -> Path:
    """docs/chapterN.md -> docs/chapterN.json: its tables as data (and `extra`)."""
    md_path = Path(md_path)
    out = md_path.with_suffix(".json")
    data = {}
    if out.exists():  # what an earlier write put beside the tables (the run's timing) stays
        data = {k: v for k, v in json.loads(out.read_text()).items() if k != "tables"}
    data.update({"source": md_path.name, **(extra or {})})
    data["tables"] = parse(md_path.read_text())
    out.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n")
    return out


# ---- the one doc patcher: a section between its markers, rewritten in place --------------------
SELECT_BEGIN, SELECT_END = "<!-- select: {name} (written by `robograft select --patch-docs` from docs/selection.json) -->", \
    "<!-- /select: {name} -->"


def placeholder(name: str) -> list[str]:
    """The markers for `name` around a line saying nothing was measured yet: what `robograft lfd`
    (table-3.4) and `robograft adapt` (migration) write, so that `--patch-docs` can fill them in
    a chapter they have just written (`robograft reproduce` runs it right after them)."""
    return [SELECT_BEGIN.format(name=name), "*Not measured yet: `robograft select`, then `robograft select --patch-docs`.*",
            SELECT_END.format(name=name)]


def patch(doc: Path, name: str, lines: list[str], begin: str = SELECT_BEGIN, end: str = SELECT_END) -> None:
    """Put `lines` between the doc's markers for `name` (the markers must be there)."""
    b, e = begin.format(name=name), end.format(name=name)
    text = Path(doc).read_text()
    if b not in text or e not in text:
        raise ValueError(f"{doc}: no markers for {name!r} ({b} ... {e})")
    head, rest = text.split(b, 1)
    _, tail = rest.split(e, 1)
    Path(doc).write_text(head + b + "\n" + "\n".join(lines) + "\n" + e + tail)


def between(doc: Path, begin: str, end: str) -> list[str]:
    """The lines `patch` put between `begin` and `end` in `doc`; none if either is missing."""
    doc = Path(doc)
    text = doc.read_text() if doc.exists() else ""
    if begin not in text or end not in text.split(begin, 1)[1]:
        return []
    inner = text.split(begin, 1)[1].split(end, 1)[0]
    return inner.removeprefix("\n").removesuffix("\n").split("\n") if inner.strip() else []


# ---- a report's prose as data -------------------------------------------------------------
BLOCK = re.compile(r"^<!-- block: (\S+) -->\n", re.M)


def prose_blocks(path: Path) -> dict[str, str]:
    """A template of a report's run-independent prose: each block runs from its
    `<!-- block: NAME -->` line to the next one (the line before that is the file's, not the
    block's); text before the first block is a note to its reader."""
    parts = BLOCK.split(Path(path).read_text())
    return {name: text.removesuffix("\n") for name, text in zip(parts[1::2], parts[2::2])}


def fill(blocks: dict[str, str], name: str, **values) -> str:
    """Block `name` with the run's `values` in its {fields}; a block or a field that is not
    there is an error naming it, not a page with a hole."""
    if name not in blocks:
        raise KeyError(f"no prose block {name!r} (blocks: {', '.join(blocks)})")
    try:
        return blocks[name].format_map(values)
    except KeyError as e:
        raise KeyError(f"prose block {name!r} needs the value {e.args[0]!r}; given: {', '.join(values) or 'none'}") from None
