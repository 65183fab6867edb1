"""MkDocs hook: links from a page to repository files that are not site pages.

The pages (the results' READMEs above all) link to files of the repository outside the site:
``../../bench/throughput.py``, ``../presets/_atari.yaml``, ``../README.md``, or files under
``docs/`` that the site excludes (``exclude_docs`` in ``mkdocs.yml``: scripts, run trees).
Such a link would be a broken link to MkDocs, which ``--strict`` fails. This hook rewrites
each of them before the page is rendered:

- with ``repo_url`` set in ``mkdocs.yml``: a link to the file in the repository
  (``{repo_url}/blob/{extra.repo_branch or "main"}/{path}``, ``tree`` for a folder);
- without one (the project names none): the link's text followed by the path as code,
  or the path alone where the text is the path.

A target that exists neither in the site nor in the repository is left alone for MkDocs to
report: broken links, to pages or to repository files, still fail a strict build.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path
from urllib.parse import unquote

# A link or image (text may hold one level of brackets), or an inline code span to skip.
_LINK_OR_CODE = re.compile(
    r"(?P<link>(?P<bang>!?)\[(?P<text>(?:[^\[\]]|\[[^\]]*\])*)\]"
    r"\((?P<target>[^()\s]+)(?P<title>\s+\"[^\"]*\")?\))"
    r"|(?P<code>(?P<ticks>`+)[\s\S]*?(?P=ticks))"
)
_FENCE = re.compile(r"^\s*(```|~~~)")
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def on_page_markdown(markdown: str, page, config, files) -> str:
    root = Path(config["config_file_path"]).parent
    docs_dir = Path(config["docs_dir"])
    docs_rel = posixpath.normpath(docs_dir.resolve().relative_to(root.resolve()).as_posix())
    page_dir = posixpath.dirname(page.file.src_uri)

    def rewrite(match: re.Match[str]) -> str:
        if match["code"] is not None:
            return match[0]
        target = match["target"]
        if _SCHEME.match(target) or target.startswith(("#", "/")):
            return match[0]
        path, _, anchor = target.partition("#")
        in_docs = posixpath.normpath(posixpath.join(page_dir, unquote(path)))
        if not in_docs.startswith("../") and in_docs != "..":
            site_file = files.get_file_from_path(in_docs)
            if site_file is not None and not site_file.inclusion.is_excluded():
                return match[0]  # a page or a static file of the site: MkDocs checks it
            for index in ("README.md", "index.md"):
                # A folder with a README: its page.
                folder_page = files.get_file_from_path(posixpath.join(in_docs, index))
                if folder_page is not None and not folder_page.inclusion.is_excluded():
                    link = posixpath.relpath(folder_page.src_uri, page_dir or ".")
                    link += f"#{anchor}" if anchor else ""
                    title = match["title"] or ""
                    return f"{match['bang']}[{match['text']}]({link}{title})"
        repo_path = posixpath.normpath(posixpath.join(docs_rel, in_docs))
        if repo_path.startswith("../") or repo_path == "..":
            return match[0]  # outside the repository: leave it to MkDocs
        on_disk = root / repo_path
        if not on_disk.exists():
            return match[0]  # broken: MkDocs says so (a warning, an error under --strict)
        return _repo_link(match, repo_path, anchor, on_disk.is_dir(), config)

    out, fenced = [], False
    for line in markdown.split("\n"):
        if _FENCE.match(line):
            fenced = not fenced
            out.append(line)
        elif fenced:
            out.append(line)
        else:
            out.append(_LINK_OR_CODE.sub(rewrite, line))
    return "\n".join(out)


def _repo_link(match: re.Match[str], repo_path: str, anchor: str, is_dir: bool, config) -> str:
    text = match["text"]
    repo_url = (config.get("repo_url") or "").rstrip("/")
    if repo_url:
        branch = (config.get("extra") or {}).get("repo_branch", "main")
        kind = "tree" if is_dir else "blob"
        url = f"{repo_url}/{kind}/{branch}/{repo_path}" + (f"#{anchor}" if anchor else "")
        return f"[{text}]({url})"
    shown = repo_path + ("/" if is_dir else "")
    plain = text.strip("`").rstrip("/")
    if plain in (repo_path, shown.rstrip("/"), posixpath.basename(repo_path), match["target"]):
        return f"`{shown}`"
    return f"{text} (`{shown}`)"
