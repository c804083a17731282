site_name: rpsjax
site_description: Batched, differentiable kinematics of the 3-RPS parallel manipulator in JAX
docs_dir: docs
site_dir: site
# Pages as files (getting-started.html), so that the built site opens from a folder without a server.
use_directory_urls: false
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - offline
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3

hooks:
  - docs/hooks.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The command line: cli.md
  - How-to guides:
      - Tolerance a design: howto/tolerance.md
      - Run a Monte Carlo study: howto/montecarlo.md
      - Calibrate a manipulator: howto/calibrate.md
      - Plan a calibration: howto/plan-calibration.md
      - Command a calibrated machine: howto/compensate.md
      - Map the workspace: howto/workspace.md
      - Find every assembly mode: howto/assembly-modes.md
      - Reproduce the paper's study: howto/study.md
  - Concepts:
      - The model and its conventions: concepts/model.md
      - Status codes: concepts/status.md
      - How the solver works: concepts/solver.md
      - Identifiability: concepts/identifiability.md
  - API reference: reference.md
  - Benchmarks: benchmarks.md
  - Contributing: contributing.md
  - Changelog: changelog.md
