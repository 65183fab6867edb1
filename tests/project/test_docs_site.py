"""The documentation site (mkdocs.yml) builds in strict mode, and its generated pages are whole.

The configuration page is generated from the config schema (docs/hooks/config_reference.py)
and the API page from the docstrings (mkdocstrings, docs/hooks/griffe_rst.py); links to
repository files outside the site become code text (docs/hooks/repo_links.py), while broken
links still fail the build. The site serves its scripts itself (docs/hooks/browser_assets.py:
Mermaid and MathJax from packages of the ``docs`` extra), so that it draws its diagram and its
maths without a network; every page has a real title (docs/hooks/page_titles.py titles the
generated ones). The Markdown sources are checked for lines that render other than they read
(a paragraph's line that starts with ``>`` becomes a block quote), the navigation for
repeated and missing titles, and titles and headings for internal wording (issue numbers).
Needs the ``docs`` extra (part of ``dev``).
"""

from __future__ import annotations

import html
import importlib.util
import itertools
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.helpers import ROOT, generous

pytest.importorskip("mkdocs")
pytest.importorskip("material")
pytest.importorskip("mkdocstrings")

HOOKS = ROOT / "docs" / "hooks"


def _mkdocs_build(config: Path, site: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config),
         "--site-dir", str(site)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=generous(600),
    )


def _codes(page: Path) -> set[str]:
    """The text of every ``<code>`` element of a built page."""
    text = page.read_text(encoding="utf-8")
    found = re.findall(r"<code>(.*?)</code>", text)
    return {html.unescape(re.sub(r"<[^>]+>", "", c)) for c in found}


def _pages() -> list[Path]:
    """The Markdown pages of the site (run trees and hooks excluded) and the README."""
    docs = ROOT / "docs"
    pages = [p for p in sorted(docs.rglob("*.md"))
             if not {"runs", "hooks"} & set(p.relative_to(docs).parts)]
    return [ROOT / "README.md", *pages]


_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
_QUOTE = re.compile(r"^ {0,3}>")
_HEADING = re.compile(r"^#{1,6}(?:\s|$)")


def _prose(text: str) -> list[tuple[int, str]]:
    """``(line number, line)`` of every line, those of fenced code blocks (fences included)
    as blank lines: code is not Markdown, and a fence ends the paragraph before it."""
    out, fence = [], ""
    for number, line in enumerate(text.split("\n"), start=1):
        match = _FENCE.match(line)
        if fence:
            closing = match and match[1][0] == fence[0] and len(match[1]) >= len(fence)
            if closing and not line.strip()[len(match[1]):].strip():
                fence = ""
        elif match:
            fence = match[1]
        out.append((number, "" if fence or match else line))
    return out


def _mid_paragraph(lines: list[tuple[int, str]], pattern: re.Pattern[str]) -> list[int]:
    """Lines that match ``pattern`` right after a line of text: Markdown starts a new block
    there (a block quote, a heading) in the middle of a paragraph."""
    found = []
    for (_, before), (number, line) in itertools.pairwise(lines):
        if pattern.match(line) and before.strip() and not pattern.match(before):
            found.append(number)
    return found


def _quote_blocks(text: str) -> int:
    """The block quotes a page means to have: runs of ``>`` lines after a blank line."""
    lines = _prose(text)
    starts = [n for (_, before), (n, line) in itertools.pairwise([(0, ""), *lines])
              if _QUOTE.match(line) and not before.strip()]
    return len(starts)


def test_no_line_of_a_paragraph_renders_as_a_quote_or_a_heading():
    """A paragraph wrapped so that a line starts with ``>`` ("P(X\\n> PPO)") or ``#`` turns
    the rest into a block quote or a heading; a quote or a heading starts after a blank line."""
    bad = []
    for page in _pages():
        lines = _prose(page.read_text(encoding="utf-8"))
        rel = page.relative_to(ROOT)
        bad += [f"{rel}:{n}: starts a block quote" for n in _mid_paragraph(lines, _QUOTE)]
        bad += [f"{rel}:{n}: starts a heading" for n in _mid_paragraph(lines, _HEADING)]
    assert not bad, "\n".join(bad)


def test_the_check_finds_a_wrapped_comparison():
    text = "P(X\n> PPO) of every variant\n\n> a quote\n> on two lines\n\n```\nx\n> y\n```\n"
    lines = _prose(text)
    assert _mid_paragraph(lines, _QUOTE) == [2]
    assert _quote_blocks(text) == 1


_INTERNAL = re.compile(r"\b(?:issues?[ -]#?\d+|item \d+|PR #?\d+)", re.I)


def _nav_titles(nav) -> list[str]:
    titles = []
    for entry in nav:
        if isinstance(entry, dict):
            for title, value in entry.items():
                titles.append(title)
                if isinstance(value, list):
                    titles += _nav_titles(value)
    return titles


def _untitled(nav) -> list[str]:
    """The nav's entries without a title of their own (a bare ``page.md``), which MkDocs
    names after the page's heading: under a section, the section's name again."""
    found = []
    for entry in nav:
        if isinstance(entry, str):
            found.append(entry)
        elif isinstance(entry, dict):
            for value in entry.values():
                if isinstance(value, list):
                    found += _untitled(value)
    return found


def test_navigation_titles_are_distinct_and_say_what_the_page_holds():
    import yaml
    from mkdocs.utils.yaml import get_yaml_loader

    config = yaml.load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"),
                       Loader=get_yaml_loader())
    titles = _nav_titles(config["nav"])
    assert len(titles) > 10
    assert len(titles) == len(set(titles)), sorted(t for t in titles if titles.count(t) > 1)
    assert not [t for t in titles if _INTERNAL.search(t)]
    assert not _untitled(config["nav"])


def test_the_check_finds_an_untitled_nav_entry():
    nav = [{"Home": "index.md"}, {"Results": ["results.md", {"A study": "a/README.md"}]}]
    assert _untitled(nav) == ["results.md"]


def test_pages_name_no_issue_numbers():
    """The README and the site's own pages (``docs/*.md``) say what the code does now: no
    title, heading or sentence refers to an issue or a review item."""
    bad = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for number, line in _prose(page.read_text(encoding="utf-8")):
            if _INTERNAL.search(line):
                bad.append(f"{page.relative_to(ROOT)}:{number}: {line.strip()}")
    assert not bad, "\n".join(bad)


_SCRIPT_SRC = re.compile(r"<script\b[^>]*?\bsrc=\"([^\"]*)\"")
_REMOTE = re.compile(r"^(?:[a-zA-Z][a-zA-Z0-9+.-]*:|//)")


def _scripts(page: Path) -> list[str]:
    """The ``src`` of every ``<script>`` of a built page, in order."""
    return _SCRIPT_SRC.findall(page.read_text(encoding="utf-8"))


def _unserved_scripts(site: Path) -> list[str]:
    """``page: src`` for each script a built page loads from another host, or names in the
    site where the site has no such file (a path from the site's root, as the 404 page's,
    or from the page's folder)."""
    bad = []
    for page in sorted(site.rglob("*.html")):
        for src in _scripts(page):
            path = src.split("?", 1)[0].split("#", 1)[0]
            local = site / path.lstrip("/") if path.startswith("/") else page.parent / path
            if _REMOTE.match(path) or not local.resolve().is_file():
                bad.append(f"{page.relative_to(site)}: {src}")
    return bad


def test_the_check_finds_a_script_from_another_host_or_missing(tmp_path):
    (tmp_path / "a.js").write_text("")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "index.html").write_text(
        '<script src="../a.js"></script><script defer src="https://cdn.example/m.js"></script>'
        '<script src="//cdn.example/x.js"></script><script src="../gone.js"></script>'
        '<script src="/a.js"></script><script src="/sub/a.js"></script>'
        "<script>inline()</script>")
    assert _unserved_scripts(tmp_path) == [
        "sub/index.html: https://cdn.example/m.js", "sub/index.html: //cdn.example/x.js",
        "sub/index.html: ../gone.js", "sub/index.html: /sub/a.js"]


def _title(page: Path) -> str:
    """A built page's title, the site's name after it left out."""
    title = html.unescape(re.search(r"<title>(.*?)</title>", page.read_text(encoding="utf-8"))[1])
    return title.removesuffix(" - pome")


def _title_from_file_name(page: Path) -> str:
    """The title MkDocs makes from a page's file name where nothing else gives one."""
    title = page.stem.replace("-", " ").replace("_", " ")
    return title.capitalize() if title.lower() == title else title


_PATH_IN_TITLE = re.compile(r"\b(?:docs|sweeps|runs)/|\.md\b|^Sweep report")


def _built(site: Path, page: Path) -> Path:
    """The built HTML of a page of ``docs/`` (``use_directory_urls``)."""
    rel = page.relative_to(ROOT / "docs").with_suffix("")
    folder = rel.parent if rel.name in ("index", "README") else rel
    return site / folder / "index.html"


@pytest.mark.timeout(generous(600))
def test_site_builds_strict_with_generated_pages(tmp_path):
    from pome_cli.runs import config

    site = tmp_path / "site"
    # From another directory: the hooks and the griffe extension find their files themselves.
    result = _mkdocs_build(ROOT / "mkdocs.yml", site, cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr

    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    for name in ("compute_pome", "PomeVectorWrapper", "Rollout", "PomeResult",
                 "DynamicsModelTrainer", "build_dynamics_model", "PomeCallback",
                 "exploration_bonus", "discrepancy_median", "generalized_advantages"):
        assert re.search(rf'id="wrappers\.[\w.]*\b{name}"', api), name
    # The docstrings' reStructuredText was converted, not printed.
    assert ":func:`" not in api and ":class:`" not in api and "``" not in api
    assert "<table>" in api[api.index('id="wrappers.pome_math"'):]  # its equations table

    codes = _codes(site / "configuration" / "index.html")
    missing = [key for key in config.config_keys() if key not in codes]
    assert not missing, f"config keys missing from the configuration page: {missing}"
    assert not [p for p in config.preset_names() if p not in codes]
    # The README's diagram is on the home page, drawn by Material's mermaid support.
    home = (site / "index.html").read_text(encoding="utf-8")
    assert re.search(r'<pre class="mermaid"><code>flowchart TD', home)
    # The site serves its scripts itself (docs/hooks/browser_assets.py): Mermaid on the page
    # with the diagram, before Material's bundle (which then loads none of its own), MathJax
    # and the fonts it loads from beside itself; no page loads a script from another host.
    assert not _unserved_scripts(site), "\n".join(_unserved_scripts(site))
    scripts = _scripts(site / "index.html")
    mermaid = scripts.index("javascripts/vendor/mermaid.min.js")
    assert mermaid < next(i for i, src in enumerate(scripts) if "/bundle." in src)
    assert "../javascripts/vendor/mermaid.min.js" not in _scripts(site / "api" / "index.html")
    assert "../javascripts/vendor/mathjax/tex-mml-chtml.js" in _scripts(
        site / "algorithm" / "index.html")
    fonts = site / "javascripts" / "vendor" / "mathjax" / "output" / "chtml" / "fonts"
    assert (fonts / "woff-v2" / "MathJax_Main-Regular.woff").is_file()
    assert "globalThis" in (site / "javascripts" / "vendor" / "mermaid.min.js").read_text(
        encoding="utf-8")[-300:]  # the browser bundle, which sets the global ``mermaid``
    # A page has the block quotes its source means to have, and no others.
    for page in _pages()[1:]:
        built = _built(site, page)
        if built.exists():
            quotes = built.read_text(encoding="utf-8").count("<blockquote>")
            assert quotes == _quote_blocks(page.read_text(encoding="utf-8")), built
    titles = [re.search(r"<title>(.*?)</title>", p.read_text(encoding="utf-8"))[1]
              for p in site.rglob("index.html")]
    assert not [t for t in titles if _INTERNAL.search(t)]
    # Every page has a real title: none made from its file name ("Mujoco iteration") or
    # naming a path ("Sweep report: docs/results/…"); docs/hooks/page_titles.py gives the
    # generated pages theirs.
    named = {page: _title(_built(site, page)) for page in _pages()[1:]
             if _built(site, page).exists() and page.name != "index.md"}
    from_file_names = [f"{page.relative_to(ROOT)}: {title}" for page, title in named.items()
                       if title == _title_from_file_name(page)
                       and not re.search(rf"^# {re.escape(title)}$",
                                         page.read_text(encoding="utf-8"), re.M)]
    assert not from_file_names, "\n".join(from_file_names)
    with_paths = [f"{page.relative_to(ROOT)}: {title}" for page, title in named.items()
                  if _PATH_IN_TITLE.search(title)]
    assert not with_paths, "\n".join(with_paths)

    # Files that are not documentation stay out of the site.
    assert not (site / "results" / "collect_finished_runs.py").exists()
    assert not list(site.glob("results/*/runs"))
    assert not (site / "hooks").exists()


def _tiny_site(tmp_path: Path, page: str) -> Path:
    """A repository with a file outside its docs and a one-page site using the links hook."""
    (tmp_path / "tool.py").write_text("print('hi')\n")
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text(textwrap.dedent(page))
    (docs / "other.md").write_text("# Other\n")
    config = tmp_path / "mkdocs.yml"
    config.write_text(textwrap.dedent(f"""\
        site_name: tiny
        docs_dir: docs
        nav: [index.md, other.md]
        hooks: [{HOOKS / "repo_links.py"}]
        """))
    return config


def test_links_to_repository_files_become_code_and_broken_links_fail(tmp_path):
    config = _tiny_site(tmp_path, """\
        # Tiny
        [the tool](../tool.py), [`tool.py`](../tool.py), [a page](other.md),
        `[not a link](../tool.py)`
        """)
    result = _mkdocs_build(config, tmp_path / "site", cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    built = (tmp_path / "site" / "index.html").read_text(encoding="utf-8")
    assert "the tool (<code>tool.py</code>)" in built
    assert '<a href="other/">a page</a>' in built
    assert "<code>[not a link](../tool.py)</code>" in built  # code is left alone

    (tmp_path / "broken").mkdir()
    config = _tiny_site(tmp_path / "broken", "# Tiny\n[gone](../nothere.py), [no page](nope.md)\n")
    result = _mkdocs_build(config, tmp_path / "broken" / "site", cwd=tmp_path)
    assert result.returncode != 0
    assert "nothere.py" in result.stderr and "nope.md" in result.stderr


def _load_hook(name: str):
    spec = importlib.util.spec_from_file_location(f"_docs_hook_{name}", HOOKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def test_rst_simple_tables_and_doctests_become_markdown():
    rst = _load_hook("griffe_rst")
    table = textwrap.dedent("""\
        Intro.

        =========  ==================
        function   paper
        =========  ==================
        :func:`f`  ``|a − b|`` and
                   more | text
        :func:`g`  ``c``
        =========  ==================
        """)
    out = rst.rst_tables_to_markdown(table)
    assert "| function | paper |" in out
    assert r"| :func:`f` | ``|a − b|`` and more \| text |" in out
    assert "| :func:`g` | ``c`` |" in out

    doc = "Example:\n\n    >>> 1 + 1  # doctest: +SKIP\n    2\n\nAfter.\n"
    fenced = rst.doctests_to_fences(doc)
    assert "```pycon\n>>> 1 + 1\n2\n```" in fenced and "doctest" not in fenced
