site_name: sfm_jax
site_description: Differentiable structure from motion in JAX (Poelman & Kanade 1997, Hu & Ahuja 1994, Kanatani 1987)
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  assets/mathjax/README.md
  notebooks/.ipynb_checkpoints/

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true

extra_css:
  - stylesheets/extra.css

extra_javascript:                 # MathJax is shipped in docs/assets/mathjax (its README): no network needed
  - javascripts/mathjax.js
  - assets/mathjax/tex-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      execute: false          # notebooks are committed executed; the site shows their stored outputs
      include_source: true
      ignore_h1_titles: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # the docstrings give shapes in words; annotations are sparse
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2

# To add a page: one line under its section. New modules: one `::: sfm_jax.NAME` line in the API page of
# their group (docs/api/*.md), and the module name in MODULES of docs/hooks.py for the equation map.
nav:
  - Home: index.md
  - Tutorials:
      - Getting started: getting_started.md
      - Experiment design by gradient descent: notebooks/experiment_design.ipynb
      - "Fig. 5: the factorization methods": notebooks/factorization_methods.ipynb
      - "Fig. 6 and first-order noise": notebooks/noise_study.ipynb
      - Mirror pair and uniqueness: notebooks/mirror_and_uniqueness.ipynb
      - Planar flow (Kanatani): notebooks/kanatani_flow.ipynb
      - The CMU hotel sequence: notebooks/hotel.ipynb
  - Guides:
      - Bundle adjustment and BAL: bundle_adjustment.md
      - COLMAP models, camera models, uncertainty: colmap.md
      - Feature tracking, images to cameras: tracking.md
      - Images to cameras in one call: images_to_cameras.md
      - Missing data: missing_data.md
      - Failures and readable results: failures.md
      - Studies on many hosts: distributed.md
  - Reference:
      - API:
          - api/index.md
          - Core, cameras and rotations: api/core.md
          - Factorization: api/factorization.md
          - Refinement: api/refine.md
          - Uniqueness: api/uniqueness.md
          - Planar flow: api/flow.md
          - Synthetic scenes and metrics: api/synthetic.md
          - Sensitivity: api/sensitivity.md
          - Studies: api/studies.md
          - Files, data, plots, CLI: api/io.md
      - Command line: cli.md
      - Files and shipped data: files.md
      - Conventions and equations: conventions.md
      - Papers and the equation map: papers.md
  - Development:
      - Package layout: layout.md
      - Benchmarks: benchmarks.md
      - Test suite: testing.md
