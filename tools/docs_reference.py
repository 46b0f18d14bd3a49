"""The docs site's generated references (an mkdocs hook): the configuration from the config dataclasses' own field
docstrings, the command line from the parser. A field or a flag added to the code appears on the site without
anyone editing the docs.

``mkdocs.yml`` lists this file under ``hooks:``; a page asks for a reference with a line ``<!-- generated: config -->``
or ``<!-- generated: cli -->``. ``python tools/docs_reference.py config|cli`` prints one.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import os
import re
import sys
import textwrap
import typing
from pathlib import Path
from typing import Any

MARKERS = ("config", "cli", "results")


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal that follows its annotation)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for stmt, after in itertools.pairwise(body):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(after, ast.Expr) \
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
            docs[stmt.target.id] = inspect.cleandoc(after.value.value)
    return docs


def _cell(text: str) -> str:
    """One table cell: one line, Sphinx roles as plain code, pipes escaped."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"``\1``", " ".join(text.split()))
    return text.replace("|", "\\|")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _section(name: str, cls: type, depth: int = 2) -> list[str]:
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    head = inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0]
    lines = [f"{'#' * depth} `{name}`", "", _cell(head), "", "| field | type | default | meaning |", "|---|---|---|---|"]
    nested = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            nested.append((f"{name}.{f.name}", hint))
            continue
        value = _default(f)
        kind = f.type if isinstance(f.type, str) else getattr(hint, "__name__", str(hint))
        lines.append(f"| `{f.name}` | `{_cell(kind)}` | `{_cell(repr(value))}` | {_cell(docs.get(f.name, ''))} |")
    lines.append("")
    for sub, hint in nested:
        lines += _section(sub, hint, depth + 1)
    return lines


def config_reference() -> str:
    from po4ao.config.schema import Config

    lines = []
    hints = typing.get_type_hints(Config)
    for f in dataclasses.fields(Config):
        if dataclasses.is_dataclass(hints[f.name]):
            lines += _section(f.name, hints[f.name])
    return "\n".join(lines)


def cli_reference() -> str:
    from po4ao.cli import build_parser

    os.environ["COLUMNS"] = "110"  # argparse wraps at the terminal's width: the same page everywhere
    parser = build_parser()
    parser.prog = "po4ao"
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    lines = ["## `po4ao`", "", "```text", parser.format_help().rstrip(), "```", ""]
    for name, sub in subs.choices.items():  # type: ignore[union-attr]
        sub.prog = f"po4ao {name}"
        lines += [f"## `po4ao {name}`", "", "```text", sub.format_help().rstrip(), "```", ""]
    return "\n".join(lines)


def results_index(docs: Path | None = None) -> str:
    """A list of the result reports in ``docs/results`` (each ``.md`` with its ``.json`` beside it), by title."""
    folder = (docs or Path(__file__).resolve().parent.parent / "docs") / "results"
    lines = []
    for md in sorted(folder.glob("*.md")):
        title = next((line.lstrip("# ").strip() for line in md.read_text().splitlines() if line.startswith("#")),
                     md.stem)
        data = md.with_suffix(".json")
        extra = f" ([json](results/{data.name}))" if data.exists() else ""
        lines.append(f"- [`{md.stem}`](results/{md.name}): {_cell(title)}{extra}")
    return "\n".join(lines)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """mkdocs hook: fill the references a page asks for."""
    for marker, make in (("config", config_reference), ("cli", cli_reference), ("results", results_index)):
        tag = f"<!-- generated: {marker} -->"
        if tag in markdown:
            markdown = markdown.replace(tag, make())
    return markdown


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in MARKERS:
        sys.exit(f"usage: python {sys.argv[0]} {'|'.join(MARKERS)}")
    print({"config": config_reference, "cli": cli_reference, "results": results_index}[sys.argv[1]]())
