"""A Griffe extension for the API reference: the docstrings' reStructuredText as Markdown.

The docstrings of ``wrappers`` are Google-style with a few reStructuredText habits, which
mkdocstrings (Markdown) would print literally. Before they are parsed, this extension turns

- roles such as ``:func:`compute_pome```, ``:class:`~wrappers.pome_core.Rollout``` or
  ``:meth:`provide_values``` into code that links to the object's entry where the site has
  one (an *optional* cross-reference: it stays plain code, without a warning, where the site
  has no entry, e.g. for ``pome_cli`` or for private names);
- simple tables (``=====  =====`` borders) into Markdown tables;
- indented doctest blocks (``>>>``) into fenced ``pycon`` code, without ``# doctest:``
  directives.

Loaded by ``mkdocs.yml`` (``plugins: mkdocstrings: ... options: extensions``). The source
files are not changed.
"""

from __future__ import annotations

import html
import re
import textwrap
from typing import Any

import griffe

_ROLE = re.compile(
    r":(?:py:)?(?P<role>func|class|meth|attr|mod|data|obj|exc|const):`(?P<body>[^`]+)`"
)
_BORDER = re.compile(r"^(?P<indent>[ \t]*)=+(?:[ \t]+=+)+[ \t]*$")
_DOCTEST_DIRECTIVE = re.compile(r"\s*#\s*doctest:.*$")


# ------------------------------------------------------------------------------ tables
def _columns(border: str) -> list[int]:
    """Start offsets of the columns of a simple table's border line."""
    return [m.start() for m in re.finditer(r"=+", border)]


def _cells(line: str, starts: list[int]) -> list[str]:
    bounds = [*starts[1:], None]
    return [line[a:b].strip() if len(line) > a else "" for a, b in zip(starts, bounds, strict=True)]


def _escape_pipes(text: str) -> str:
    """``|`` escaped outside code spans (Markdown tables leave pipes in code spans alone)."""
    parts = re.split(r"(`+[^`]*?`+)", text)
    return "".join(p if p.startswith("`") else p.replace("|", r"\|") for p in parts)


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(_escape_pipes(c) for c in cells) + " |"


def rst_tables_to_markdown(text: str) -> str:
    """Every reStructuredText simple table in ``text`` as a Markdown table.

    A simple table is a border (``===  ===``), a header row, a border, the body rows and a
    border. A body line whose first column is empty continues the row above it.
    """
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        match = _BORDER.match(lines[i])
        # A table: border, header line(s), border, rows, border.
        borders = [j for j in range(i, len(lines)) if _BORDER.match(lines[j])][:3] if match else []
        if len(borders) < 3 or borders[0] != i:
            out.append(lines[i])
            i += 1
            continue
        starts = _columns(lines[i])
        indent = match.group("indent")  # type: ignore[union-attr]
        header = [" ".join(parts).strip() for parts in zip(
            *[_cells(line, starts) for line in lines[borders[0] + 1 : borders[1]]], strict=True
        )] if borders[1] > borders[0] + 1 else [""] * len(starts)
        rows: list[list[str]] = []
        for line in lines[borders[1] + 1 : borders[2]]:
            if not line.strip():
                continue
            cells = _cells(line, starts)
            if rows and not cells[0]:
                rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], cells, strict=True)]
            else:
                rows.append(cells)
        if out and out[-1].strip():
            out.append("")
        out.append(indent + _markdown_row(header))
        out.append(indent + "|" + "|".join("---" for _ in starts) + "|")
        out.extend(indent + _markdown_row(row) for row in rows)
        out.append("")
        i = borders[2] + 1
    return "\n".join(out)


# ---------------------------------------------------------------------------- doctests
def doctests_to_fences(text: str) -> str:
    """Indented blocks that start with ``>>>`` as fenced ``pycon`` code blocks."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.lstrip()
        indent = len(line) - len(stripped)
        previous_blank = not out or not out[-1].strip()
        if stripped.startswith(">>>") and previous_blank:
            # The block: every following line indented at least as much, up to a blank line.
            block = []
            while i < len(lines) and lines[i].strip() and (
                len(lines[i]) - len(lines[i].lstrip()) >= indent
            ):
                block.append(_DOCTEST_DIRECTIVE.sub("", lines[i]))
                i += 1
            code = textwrap.dedent("\n".join(block))
            # The fence sits at the indentation of the text the block belongs to.
            outer = " " * max(0, indent - 4) if _indent_of_text(out) < indent else " " * indent
            out.append(outer + "```pycon")
            out.extend(outer + c for c in code.split("\n"))
            out.append(outer + "```")
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


def _indent_of_text(lines: list[str]) -> int:
    """The indentation of the last non-blank line before a block."""
    for line in reversed(lines):
        if line.strip():
            return len(line) - len(line.lstrip())
    return 0


# ------------------------------------------------------------------------------- roles
def _role_target(body: str) -> tuple[str, str]:
    """``(shown text, target)`` of a role's body: ``~a.b.c`` shows ``c``; ``t <a.b>`` shows
    ``t``."""
    explicit = re.fullmatch(r"(?P<title>.*?)\s*<(?P<target>[^>]+)>", body)
    if explicit:
        return explicit["title"], explicit["target"]
    target = body.lstrip("!")
    if target.startswith("~"):
        target = target[1:]
        return target.split(".")[-1], target
    return target, target


class RstToMarkdown(griffe.Extension):
    """Converts the docstrings of the loaded package (see the module's docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        objects = list(_walk(pkg))
        known = {obj.path for obj in objects}
        for obj in objects:
            if obj.docstring is None:
                continue
            value = rst_tables_to_markdown(obj.docstring.value)
            value = doctests_to_fences(value)
            value = _ROLE.sub(lambda m, o=obj: _reference(o, m, known), value)
            obj.docstring.value = value


def _walk(obj: griffe.Object) -> Any:
    yield obj
    for member in obj.members.values():
        if member.is_alias:
            continue
        yield from _walk(member)  # type: ignore[arg-type]


def _reference(obj: griffe.Object, match: re.Match[str], known: set[str]) -> str:
    shown, target = _role_target(match["body"])
    path = _resolve(obj, target, known)
    code = f"<code>{html.escape(shown)}</code>"
    return f'<autoref identifier="{html.escape(path)}" optional>{code}</autoref>'


def _resolve(obj: griffe.Object, target: str, known: set[str]) -> str:
    """The full path of ``target`` as seen from ``obj``'s docstring, as far as it can be
    found: in the object's own scope or its parents', else the one object of the package
    whose path ends with the target (``wrappers.PomeVectorWrapper``, which the package
    exports lazily, is ``wrappers.pome_wrapper.PomeVectorWrapper``)."""
    scope: griffe.Object | None = obj
    first, _, rest = target.partition(".")
    while scope is not None:
        try:
            base = scope.resolve(first)
        except (griffe.NameResolutionError, AttributeError, KeyError):
            base = None
        if base:
            path = f"{base}.{rest}" if rest else base
            if path in known or not path.startswith(obj.package.path + "."):
                return path
            break
        scope = scope.parent
    parts = target.split(".")
    for n in range(len(parts), 0, -1):
        suffix = ".".join(parts[-n:])
        candidates = [p for p in known if p == suffix or p.endswith("." + suffix)]
        if len(candidates) == 1:
            return candidates[0]
    return target
