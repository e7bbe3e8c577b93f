# The docs site: `mkdocs build --strict` (CI) or `mkdocs serve`. Pages are docs/*.md; the home page is
# README.md and the changelog CHANGELOG.md, added by docs/_hooks.py. Everything builds offline: no
# plugin fetches anything and the theme loads no web fonts.
site_name: bcmdp
site_description: Block contextual MDPs on Meta-World, with task metadata, and the CARE agent
docs_dir: docs
exclude_docs: |
  _hooks.py
# Committed run records and their generated reports: reached from results.md, not pages of their own.
not_in_nav: |
  results/**
hooks:
  - docs/_hooks.py
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_root_heading: true
            show_source: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_"]
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Environments:
      - environments.md
      - gallery.md
      - observations.md
      - contexts.md
      - splits.md
      - toy.md
  - Evaluation: evaluation.md
  - Agents:
      - agents.md
      - training.md
      - results.md
      - sweep.md
      - fidelity.md
      - sb3.md
  - Design decisions: design.md
  - API reference:
      - api/bcmdp.md
      - api/evaluation.md
      - api/agents.md
  - Changelog: changelog.md
