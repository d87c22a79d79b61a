site_name: jaxfusion
site_description: Differentiable state estimation in JAX for flexible industrial robots
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo

nav:
  - Home: index.md
  - Write your own model: own-model.md
  - Square-root filters: square-root.md
  - Examples:
      - notebooks/01_robot_and_simulation.ipynb
      - notebooks/02_observers.ipynb
      - notebooks/03_particle_filter.ipynb
      - notebooks/04_covariance_tuning.ipynb
      - notebooks/05_calibration.ipynb
      - notebooks/06_identification.ipynb
      - notebooks/07_sigma_point_and_iterated.ipynb
  - Performance:
      - performance.md
      - Benchmark results:
          - benchmarks/results/filters.md
          - benchmarks/results/filters_all_cores.md
          - benchmarks/results/realtime.md
          - benchmarks/results/pf_vmap.md
          - benchmarks/results/simulate.md
          - benchmarks/results/tuning.md
          - benchmarks/results/tuning_all_cores.md
          - benchmarks/results/gradients.md
          - benchmarks/results/sigma_points.md
          - benchmarks/results/montecarlo.md
          - benchmarks/results/square_root.md
  - Command line: cli.md
  - File formats: formats.md
  - API reference:
      - jaxfusion: api/jaxfusion.md
      - jaxfusion.ssm: api/ssm.md
      - jaxfusion.filters: api/filters.md
      - jaxfusion.models: api/models.md
      - jaxfusion.robot: api/robot.md
      - jaxfusion.sim: api/sim.md
      - jaxfusion.tuning: api/tuning.md
      - jaxfusion.calibration: api/calibration.md
      - jaxfusion.studies: api/studies.md
      - jaxfusion.io: api/io.md

# The hooks and the griffe extension are build scripts, not pages.
exclude_docs: |
  _scripts/

hooks:
  # notebooks/*.ipynb and benchmarks/results/*.md as pages (one copy of each).
  - docs/_scripts/outside_pages.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.details

extra_javascript:
  - _static/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - autorefs:
      resolve_closest: true
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      # The notebooks are stored without outputs.  `make docs` runs them
      # (JAXFUSION_DOCS_EXECUTE=true, a YAML boolean); the test build does not.
      execute: !ENV [JAXFUSION_DOCS_EXECUTE, false]
      allow_errors: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # Shapes and types live in the signatures' jaxtyping annotations.
              warn_missing_types: false
            extensions:
              # `from ._ekf import ekf as ekf` in an __init__.py exports `ekf`.
              - griffe_public_redundant_aliases
              # Sphinx roles, reST math, tables and grouped `a, b:` arguments (see the file).
              - docs/_scripts/griffe_rst.py
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            show_source: false
            show_if_no_docstring: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            members_order: source
            summary:
              modules: false
              classes: true
              functions: true
              attributes: true
            heading_level: 1
            filters: ["!^_"]
            scoped_crossrefs: true
            relative_crossrefs: true
