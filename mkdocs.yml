site_name: pwapv-jax
site_description: Path-following control of wheeled mobile robots by PWAPV synthesis, measured at scale in JAX
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
hooks:
  - docs/_hooks.py
exclude_docs: |
  _*.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            show_submodules: false
            filters: ["!^_"]
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - User guide:
      - Synthesis and checking: guide/synthesis.md
      - Simulation: guide/simulate.md
      - Sweeps and perturbations: guide/sweeps.md
      - Robustness studies: guide/robustness.md
      - Tuning: guide/tuning.md
      - Command-line conventions: guide/conventions.md
  - Reference:
      - Command line: cli.md
      - Configuration: configuration.md
      - Controller artifact: artifact.md
      - Sweep file: sweep-file.md
      - API: api.md
  - Findings:
      - Formulations: findings/formulations.md
      - Virtual target: findings/virtual-target.md
      - "θ₀ = ±π": theta-pi.md
      - Robustness: findings/robustness.md
      - The motor layer: motor-layer.md
      - Integral action: integral-action.md
      - Study reports:
          - Saturation and dead-zone: robustness/report.md
          - Plant mismatch, disturbance, slip: robustness-plant/report.md
          - Inertia, half-track, K_b, L_a: robustness-plant2/report.md
          - Torque limit: robustness-torque/report.md
          - Noise and digital control: robustness-digital/report.md
          - Speed profile: robustness-speed/report.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
