"""The documentation site (mkdocs.yml) builds in strict mode, and its generated pages are whole.

The configuration page is generated from the config schema (docs/hooks/config_reference.py)
and the API page from the docstrings (mkdocstrings, docs/hooks/griffe_rst.py); links to
repository files outside the site become code text (docs/hooks/repo_links.py), while broken
links still fail the build. Needs the ``docs`` extra (part of ``dev``).
"""

from __future__ import annotations

import html
import importlib.util
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("mkdocs")
pytest.importorskip("material")
pytest.importorskip("mkdocstrings")

ROOT = Path(__file__).resolve().parent.parent
HOOKS = ROOT / "docs" / "hooks"


def _mkdocs_build(config: Path, site: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config),
         "--site-dir", str(site)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=600,
    )


def _codes(page: Path) -> set[str]:
    """The text of every ``<code>`` element of a built page."""
    text = page.read_text(encoding="utf-8")
    found = re.findall(r"<code>(.*?)</code>", text)
    return {html.unescape(re.sub(r"<[^>]+>", "", c)) for c in found}


@pytest.mark.timeout(600)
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
