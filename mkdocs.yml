# The documentation site: `mkdocs serve` (local preview), `mkdocs build --strict` (what CI runs).
# Its pages are the Markdown files GitHub shows (docs/*.md, the README as the home page, the CHANGELOG),
# the notebooks as they were last executed, and an API reference built from the code's docstrings.
site_name: node-rl
site_description: Neural ODEs in PyTorch with pluggable solvers, and PPO with neural-ODE policies
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      primary: indigo
      toggle: {icon: material/brightness-4, name: Light mode}

nav:
  - Home: index.md
  - Solving ODEs: solvers.md
  - LatentODEBlock and adapters: adapters.md
  - RL guide: rl.md
  - PPO: ppo.md
  - Scaling out: scale-out.md
  - Results: results.md
  - Architecture: architecture.md
  - Notebooks:
      - Solver comparison: notebooks/solver_comparison.ipynb
      - Stiff solvers: notebooks/stiff_solvers.ipynb
      - NODE-PPO: notebooks/node_ppo.ipynb
  - API reference: api.md
  - Changelog: changelog.md

# docs/ also holds the scripts that made the results; the site publishes their outputs, not the scripts, and not
# the one-seed readings' Markdown, which docs/results.md copies (its plot links are relative to that page).
exclude_docs: |
  *.py
  *.sh
  /results/paper-budget/*.md
# Pages reached by a link from another page rather than from the menu: the tables compare wrote.
not_in_nav: |
  /results/**

hooks:
  - docs/site/hooks.py
# what mkdocs serve rebuilds on besides docs/: the home page, the changelog and the docstrings
watch:
  - README.md
  - CHANGELOG.md
  - node_rl
  - solvers
  - adapters
extra_css:
  - site/extra.css

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
      # GitHub's anchors ("Weights & Biases" -> weights--biases), so that one link works on GitHub and on the site
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.superfences
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocs-jupyter:
      # the test suite executes the notebooks (tests/test_notebooks.py); the site shows them as committed
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # node_rl as it installs, laid out by docs/site/hooks.py (pyproject.toml maps solvers/ and adapters/ into it)
          paths: [build/api-sources]
          options:
            docstring_style: google
            show_signature_annotations: true
            separate_signature: true
            # a class's entry shows how to build it: its __init__'s signature and parameters
            merge_init_into_class: true
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            # solve's overloads (one per value of return_stats) are for type checkers; its docstring says the same
            show_overloads: false
            members_order: source
            heading_level: 3
