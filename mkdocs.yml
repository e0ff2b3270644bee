# The docs site: `mkdocs build --strict` (CI does it; the site/ it writes is not committed).
# The reference pages' tables are generated at build time from the code (docs/hooks.py,
# docs/reference_gen.py); the API pages come from the docstrings (mkdocstrings); each notebook
# of docs/notebooks/ gets a page generated from its cells (docs/hooks.py, on_files).
site_name: marl-ems
site_description: >-
  CAVs and signals learning to clear a corridor for an emergency vehicle, in real SUMO
docs_dir: docs
# Links point at .html files, so the built site also reads from disk (file://) without a server.
use_directory_urls: false
exclude_docs: |
  hooks.py
  reference_gen.py
  __pycache__/
hooks:
  - docs/hooks.py

theme:
  name: material
  font: false  # no Google Fonts: the site builds and reads offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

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
            show_symbol_type_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: true  # the config dataclasses, parallel_env
            separate_signature: true
            show_signature_annotations: true
            heading_level: 2

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

# --strict turns every warning into an error: a broken link or anchor, a page missing from the
# nav, a nav entry without its page.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Concepts:
      - The scenario: concepts/scenario.md
      - The start state: concepts/start-state.md
      - How the code is laid out: concepts/architecture.md
      - Agents and slots: concepts/agents.md
      - The MDP: concepts/mdp.md
      - Controllers: concepts/controllers.md
      - Metrics: concepts/metrics.md
      - Policy bundles: concepts/bundles.md
  - Tutorials:
      - Reproduce the paper: tutorials/reproduce.md
      - Train and evaluate a policy: tutorials/train.md
      - Write a controller: tutorials/controller.md
      - Add a scenario: tutorials/scenario.md
      - A penetration study: tutorials/penetration.md
      - A search with marl-ems tune: tutorials/tune.md
      - Audit a reward before training: tutorials/audit.md
      - On a Ray cluster: tutorials/ray-cluster.md
      - Signal agents and preemption: tutorials/signals.md
      - "The Python API: Gymnasium, evaluate, figures": tutorials/python-api.md
      - "Notebook: quick start": notebooks/quickstart.md
  - Reference:
      - CLI: reference/cli.md
      - Scenario keys: reference/scenario-keys.md
      - Training keys: reference/training-keys.md
      - Result CSV columns: reference/csv-columns.md
      - Python API:
          - Overview: reference/api/index.md
          - ems_corridor_v0: reference/api/ems_corridor_v0.md
          - env.corridor: reference/api/env/corridor.md
          - env.gym: reference/api/env/gym.md
          - config: reference/api/config.md
          - start_state: reference/api/start_state.md
          - agents: reference/api/agents.md
          - agents.cav: reference/api/agents/cav.md
          - agents.signal: reference/api/agents/signal.md
          - observations: reference/api/observations.md
          - rewards: reference/api/rewards.md
          - plugins: reference/api/plugins.md
          - network: reference/api/network.md
          - sim: reference/api/sim.md
          - controllers: reference/api/controllers.md
          - rollout: reference/api/rollout.md
          - records: reference/api/records.md
          - metrics: reference/api/metrics.md
          - oracle: reference/api/oracle.md
          - api: reference/api/api.md
          - evaluate: reference/api/evaluate.md
          - episodes: reference/api/episodes.md
          - pool: reference/api/pool.md
          - evaluate_ray: reference/api/evaluate_ray.md
          - results: reference/api/results.md
          - summary: reference/api/summary.md
          - policy: reference/api/policy.md
          - trainers.config: reference/api/trainers/config.md
          - trainers.run: reference/api/trainers/run.md
          - trainers.selection: reference/api/trainers/selection.md
          - trainers.sb3: reference/api/trainers/sb3.md
          - trainers.rllib: reference/api/trainers/rllib.md
          - trainers.warm_start: reference/api/trainers/warm_start.md
          - trainers.frozen: reference/api/trainers/frozen.md
          - trainers.tune: reference/api/trainers/tune.md
          - audit: reference/api/audit.md
          - reproduce: reference/api/reproduce.md
          - cards: reference/api/cards.md
          - timespace: reference/api/timespace.md
          - signal_study: reference/api/signal_study.md
          - analysis.figures: reference/api/analysis/figures.md
          - analysis.penetration: reference/api/analysis/penetration.md
          - analysis.pareto: reference/api/analysis/pareto.md
          - analysis.signals: reference/api/analysis/signals.md
          - analysis.paper_claims: reference/api/analysis/paper_claims.md
          - analysis.objectives: reference/api/analysis/objectives.md
          - analysis.seeds: reference/api/analysis/seeds.md
          - analysis.model_card: reference/api/analysis/model_card.md
          - analysis.report: reference/api/analysis/report.md
          - errors: reference/api/errors.md
          - versions: reference/api/versions.md
          - resources: reference/api/resources.md
  - Lab notes:
      - About the lab notes: lab-notes/index.md
      - Speed: lab-notes/speed.md
      - Training: lab-notes/training.md
      - Results: lab-notes/results.md
      - Objectives and the audit: lab-notes/objectives.md
      - RLlib and Ray: lab-notes/ray.md
      - Signal agents: lab-notes/signals.md
