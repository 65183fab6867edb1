# The documentation site: `pip install -e ".[docs]" && mkdocs serve` (http://127.0.0.1:8000).
# CI builds it with `mkdocs build --strict` (.ci/run); the build output never goes in the repo.
site_name: pome
site_description: >-
  POME (Policy Optimization with Model-based Explorations, Pan et al., AAAI 2019): a Gymnasium
  vector-env wrapper and a minimal PPO learner
docs_dir: docs
# No repo_url: the project names no repository ([project.urls] in pyproject.toml has none), so
# docs/hooks/repo_links.py renders links to files outside the site as code text with the path.
# Set repo_url (and optionally extra.repo_branch, default "main") and they become links to it.

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - navigation.indexes
    - toc.follow
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The pome command: command.md
  - Configuration: configuration.md
  - The algorithm: algorithm.md
  - Protocols: protocols.md
  - Reproducing the paper: reproducing.md
  - Results:
      - Results at a glance: results.md
      - Evidence II, α annealed: results/evidence2/README.md
      - The Atari baseline, 5 seeds: results/atari_baseline/README.md
      - MinAtar study: results/minatar_study/README.md
      - MuJoCo, 1M steps: results/mujoco/README.md
      - MinAtar, 3 seeds: results/minatar/README.md
      - MinAtar, the paper's model objective: results/minatar_after/README.md
      - FIRE after a lost life: results/fire/README.md
      - The model's gradient clip: results/model_clip/README.md
      - What the bonus measures: results/model_signal/README.md
      - What bf16 does to the values: results/precision/README.md
      - Profile: results/profile/README.md
      - Throughput, earlier figures: results/throughput/README.md
  - Performance: performance.md
  - Precision: precision.md
  - How the code is organised: code.md
  - Tests: tests.md
  - API reference: api.md

# Not documentation: scripts, the hooks of this site, and the run trees (CSV and YAML files
# of every committed run) under the results.
exclude_docs: |
  /hooks/
  /results/collect_finished_runs.py
  /results/*/runs/
  __pycache__/

# Pages reached from the results pages (reports, throughput and profile tables), not the nav.
not_in_nav: |
  /results/**/*.md

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - docs/hooks/config_reference.py
  - docs/hooks/repo_links.py
  - docs/hooks/browser_assets.py
  - docs/hooks/page_titles.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - footnotes
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences:
      # ```mermaid blocks as <pre class="mermaid">, which Material for MkDocs draws as diagrams.
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - pymdownx.arithmatex:
      # Math only as \( … \) and \[ … \] (the algorithm page): a `$` in a results page is
      # a shell variable.
      generic: true
      inline_syntax: [round]
      block_syntax: [square, begin]

# Served by the site itself, none from a CDN: docs/hooks/browser_assets.py copies MathJax and
# Mermaid from packages of the docs extra into javascripts/vendor/ (and adds Mermaid to the
# pages with a diagram, where Material for MkDocs uses it instead of loading its own).
# MathJax's configuration comes before MathJax.
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/vendor/mathjax/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_section_style: table
            merge_init_into_class: true
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            extensions:
              # RST roles (:func:`x`), simple tables and doctest blocks of the docstrings,
              # as Markdown. Relative to this file (docs/hooks/config_reference.py makes it
              # absolute, so that mkdocs may run from any directory).
              - docs/hooks/griffe_rst.py
