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
  # the notebooks, executed by docs/hooks/generate.py while the site builds, rendered as pages
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      allow_errors: false
      include_source: true
      cache: false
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
  - Basin of attraction: basin.md
  - Violent transients: attitude.md
  - Realistic conditions: realistic.md
  - Realistic performance: realistic-performance.md
  - Unknown weight and buoyancy: compensation.md
  - Tuning gains: tuning.md
  - Gain schedules: schedules.md
  - The tuning race: tuning-race.md
  - Worst case: worst-case.md
  - Adding a vehicle: vehicles.md
  - Identify your vehicle: identify.md
  - Log format: log-format.md
  - Notebooks:
      - notebooks.md
      - 01 Paper reproduction: notebooks/01_paper_reproduction.ipynb
      - 02 Monte Carlo: notebooks/02_monte_carlo.ipynb
      - 03 Gain tuning: notebooks/03_gain_tuning.ipynb
      - 04 Sensing and disturbances: notebooks/04_sensing_and_disturbances.ipynb
      - 05 Gain explorer: notebooks/05_gain_explorer.ipynb
      - 06 Identify your vehicle: notebooks/06_identify_your_vehicle.ipynb
  - Performance: performance.md
  - Scaling out: scaling.md
  - Design:
      - The fusion fence: design/fence.md
  - Architecture: architecture.md
  - Development: development.md
  - API:
      - auvjax: api/index.md
      - Core:
          - auvjax.vehicle: api/vehicle.md
          - auvjax.kinematics: api/kinematics.md
          - auvjax.dynamics: api/dynamics.md
          - auvjax.regions: api/regions.md
          - auvjax.controller: api/controller.md
          - auvjax.lyapunov: api/lyapunov.md
          - auvjax.actuators: api/actuators.md
          - auvjax.sensing: api/sensing.md
          - auvjax.currents: api/currents.md
          - auvjax.disturbances: api/disturbances.md
          - auvjax.schedules: api/schedules.md
          - auvjax.mismatch: api/mismatch.md
          - auvjax.compensation: api/compensation.md
          - auvjax.closed_loop: api/closed_loop.md
          - auvjax.integrators: api/integrators.md
          - auvjax.rollouts: api/rollouts.md
          - auvjax.batch: api/batch.md
          - auvjax.sampling: api/sampling.md
          - auvjax.sharding: api/sharding.md
          - auvjax.processes: api/processes.md
          - auvjax.layout: api/layout.md
      - auvjax.analysis:
          - auvjax.analysis.intervals: api/analysis/intervals.md
          - auvjax.analysis.monitors: api/analysis/monitors.md
          - auvjax.analysis.rare: api/analysis/rare.md
          - auvjax.analysis.rays: api/analysis/rays.md
          - auvjax.analysis.statistics: api/analysis/statistics.md
          - auvjax.analysis.verification: api/analysis/verification.md
      - auvjax.config:
          - auvjax.config.schema: api/config/schema.md
          - auvjax.config.sections: api/config/sections.md
          - auvjax.config.realism: api/config/realism.md
          - auvjax.config.build: api/config/build.md
      - auvjax.io:
          - auvjax.io.results: api/io/results.md
          - auvjax.io.plots: api/io/plots.md
          - auvjax.io.presets: api/io/presets.md
          - auvjax.io.traced: api/io/traced.md
      - auvjax.experiments:
          - auvjax.experiments.paper: api/experiments/paper.md
          - auvjax.experiments.montecarlo: api/experiments/montecarlo.md
          - auvjax.experiments.basin: api/experiments/basin.md
          - auvjax.experiments.studies: api/experiments/studies.md
          - auvjax.experiments.bench: api/experiments/bench.md
          - auvjax.experiments.explorer: api/experiments/explorer.md
      - tuning:
          - tuning (the curated API): api/tuning/index.md
          - tuning.config: api/tuning/config.md
          - tuning.params: api/tuning/params.md
          - tuning.cost: api/tuning/cost.md
          - tuning.sampling: api/tuning/sampling.md
          - tuning.members: api/tuning/members.md
          - tuning.problem: api/tuning/problem.md
          - tuning.worst: api/tuning/worst.md
          - tuning.methods: api/tuning/methods.md
          - tuning.methods.base: api/tuning/methods_base.md
          - tuning.methods.gradient: api/tuning/methods_gradient.md
          - tuning.methods.solvers: api/tuning/methods_solvers.md
          - tuning.methods.search: api/tuning/methods_search.md
          - tuning.methods.minmax: api/tuning/methods_minmax.md
          - tuning.methods.worst: api/tuning/methods_worst.md
          - tuning.loop: api/tuning/loop.md
          - tuning.checkpoint: api/tuning/checkpoint.md
          - tuning.run: api/tuning/run.md
          - tuning.report: api/tuning/report.md
          - tuning.figures: api/tuning/figures.md
          - tuning.cli: api/tuning/cli.md
          - tuning.cli.tune: api/tuning/cli_tune.md
          - tuning.cli.worst: api/tuning/cli_worst.md