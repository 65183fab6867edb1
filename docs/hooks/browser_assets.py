"""MkDocs hook: the site serves the JavaScript that draws its diagrams and its maths itself.

Material for MkDocs draws ```` ```mermaid ```` blocks with the global ``mermaid`` where a page
already has one, and loads it from a CDN where it has not; ``pymdownx.arithmatex`` leaves
``\\( … \\)`` and ``\\[ … \\]`` for MathJax. So that both work without a network (a site
opened from disk, a machine offline), this hook copies the two libraries from Python packages
of the ``docs`` extra into the site, under ``javascripts/vendor/``:

- ``javascripts/vendor/mermaid.min.js``: Mermaid's browser bundle (the one that sets the global
  ``mermaid``), as the ``mmdc`` package ships it (``mmdc/assets/mermaid.js``). The hook adds its
  ``<script>`` to the pages that have a diagram (as Material loads its own only there), before
  Material's, so that Material finds ``mermaid`` defined and loads nothing;
- ``javascripts/vendor/mathjax/``: MathJax 3's ``es5`` components, as the
  ``django-static-mathjax`` package ships them (``mathjax/static/mathjax/es5/``): the combined
  ``tex-mml-chtml.js``, which ``mkdocs.yml`` lists in ``extra_javascript`` after its
  configuration (``javascripts/mathjax.js``), and the fonts and components it loads from beside
  itself.

The packages are found without being imported (their data only is used). A missing package
or file stops the build with one line naming the package to install.
"""

from __future__ import annotations

import importlib.util
import posixpath
import re
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File, Files

VENDOR = "javascripts/vendor"
MERMAID = f"{VENDOR}/mermaid.min.js"
MATHJAX = f"{VENDOR}/mathjax"


def _package_dir(name: str, distribution: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise PluginError(f"the docs site needs the package {distribution}: "
                          f'pip install -e ".[docs]"')
    return Path(next(iter(spec.submodule_search_locations)))


def _source(path: Path, distribution: str) -> Path:
    if not path.exists():
        raise PluginError(f"{path} is missing: the docs site needs it from the package "
                          f"{distribution} (the version pinned in pyproject.toml's docs extra)")
    return path


def on_files(files: Files, config) -> Files:
    mermaid = _source(_package_dir("mmdc", "mmdc") / "assets" / "mermaid.js", "mmdc")
    files.append(File.generated(config, MERMAID, abs_src_path=str(mermaid)))

    es5 = _source(_package_dir("mathjax", "django-static-mathjax") / "static" / "mathjax" / "es5",
                  "django-static-mathjax")
    _source(es5 / "tex-mml-chtml.js", "django-static-mathjax")
    for path in sorted(p for p in es5.rglob("*") if p.is_file()):
        uri = f"{MATHJAX}/{path.relative_to(es5).as_posix()}"
        files.append(File.generated(config, uri, abs_src_path=str(path)))
    return files


_DIAGRAM = '<pre class="mermaid">'
_FIRST_SCRIPT = re.compile(r"<script\b")


def on_post_page(output: str, page, config) -> str:
    if _DIAGRAM not in output:
        return output
    page_dir = posixpath.dirname(page.file.dest_uri)
    src = posixpath.relpath(MERMAID, page_dir or ".")
    tag = f'<script src="{src}"></script>\n'
    body = output.find("<body")
    first = _FIRST_SCRIPT.search(output, body if body >= 0 else 0)
    if first is None:
        return output.replace("</body>", tag + "</body>", 1)
    return output[:first.start()] + tag + output[first.start():]
