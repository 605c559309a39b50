# The docs site: python docs/gen_pages.py (the generated pages), then mkdocs build --strict.
site_name: ikml
site_description: Learned first guesses + batched Newton refinement for inverse kinematics
docs_dir: docs
# included by the hand-written pages (pymdownx.snippets), not pages of their own
exclude_docs: |
  generated/
  gen_pages.py
  benchmarks/
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Python API: api.md
  - API reference: reference.md
  - Methods and hybrids: methods.md
  - Stages: stages.md
  - Robots and URDFs: robots.md
  - Trust and safety: trust.md
  - Performance: performance.md
  - Architecture: architecture.md
  - Examples:
      - examples/index.md
      - examples/basic_ik.md
      - examples/learned_seeds.md
      - examples/closest.md
      - examples/path.md
      - examples/all_solutions.md
      - examples/batch_solve.md
      - examples/viewer.md
      - examples/collision.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings name grouped parameters ("world, self_collision, ...: ...") and
              # give types in the signature, not the docstring
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: false
            separate_signature: true
            merge_init_into_class: true
