site_name: pacman_rl
site_description: GPU-parallel RL for a Unitree G1 humanoid that dodges thrown balls (MuJoCo-Warp + rsl-rl)
strict: true
docs_dir: docs
# Strict mode fails on every warning; these make a page left out of the nav, a broken link or anchor,
# and a link to a file outside docs/ warnings too (refer to repository files as code, not links).
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            # The project's docstrings are prose (double-backtick code, no Args:/Returns: sections):
            # render them as Markdown, unparsed.
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            separate_signature: true
            show_signature_annotations: false
            filters: ["!^_"]
            heading_level: 2
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Training: training.md
  - Learners: learners.md
  - Training recipe: recipe.md
  - Perception: perception.md
  - Barriers: barriers.md
  - Benchmark: benchmark.md
  - Trained policies: policies.md
  - Ball-state estimator: estimator.md
  - Deploy: deploy.md
  - Real depth camera: camera.md
  - Measured speed: performance.md
  - GPU leases: gpu.md
  - Source layout: layout.md
  - API reference:
      - api/index.md
      - pacman_rl.config: api/config.md
      - pacman_rl.contract: api/contract.md
      - pacman_rl.envs: api/envs.md
      - pacman_rl.rl: api/rl.md
      - pacman_rl.eval: api/eval.md
      - pacman_rl.deploy: api/deploy.md
      - pacman_rl.estimator: api/estimator.md
      - pacman_rl.switch: api/switch.md
