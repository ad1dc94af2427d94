site_name: auvjax
site_description: A differentiable JAX simulator of autonomous underwater vehicles under a velocity-free region-reaching controller
strict: true
docs_dir: docs
exclude_docs: |
  hooks/
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
hooks:
  - docs/hooks/generate.py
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
            show_root_full_path: true
            members_order: source
            heading_level: 1
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Model and assumptions: model.md
  - The paper: paper.md
  - Configuration: configuration.md
  - Monte Carlo: montecarlo.md
  - Realistic conditions: realistic.md
  - Tuning gains: tuning.md
  - Adding a vehicle: vehicles.md
  - Notebooks: notebooks.md
  - Performance: performance.md
  - Scaling out: scaling.md
  - Design:
      - The fusion fence: design/fence.md
  - Architecture: architecture.md
  - Development: development.md
  - API:
      - auvjax: api/index.md
      - vehicle: api/vehicle.md
      - kinematics: api/kinematics.md
      - dynamics: api/dynamics.md
      - regions: api/regions.md
      - controller: api/controller.md
      - lyapunov: api/lyapunov.md
      - actuators: api/actuators.md
      - sensing: api/sensing.md
      - currents: api/currents.md
      - mismatch: api/mismatch.md
      - closed_loop: api/closed_loop.md
      - integrators: api/integrators.md
      - rollouts: api/rollouts.md
      - batch: api/batch.md
      - sharding: api/sharding.md
      - layout: api/layout.md
      - reference: api/reference.md
      - analysis.monitors: api/analysis/monitors.md
      - analysis.statistics: api/analysis/statistics.md
      - config.schema: api/config/schema.md
      - config.sections: api/config/sections.md
      - config.realism: api/config/realism.md
      - config.build: api/config/build.md
      - io.results: api/io/results.md
      - io.plots: api/io/plots.md
      - io.presets: api/io/presets.md
      - experiments.paper: api/experiments/paper.md
      - experiments.montecarlo: api/experiments/montecarlo.md
      - experiments.studies: api/experiments/studies.md
      - experiments.bench: api/experiments/bench.md
      - tuning.config: api/tuning/config.md
      - tuning.params: api/tuning/params.md
      - tuning.sampling: api/tuning/sampling.md
      - tuning.cost: api/tuning/cost.md
      - tuning.optimize: api/tuning/optimize.md
      - tuning.baseline: api/tuning/baseline.md
      - tuning.report: api/tuning/report.md
      - tuning.cli: api/tuning/cli.md
